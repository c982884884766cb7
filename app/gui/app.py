"""Assembly: the bridge, the controllers, the window and its pages, and a clean exit.

``build(endpoints)`` makes everything without starting the event loop (the tests drive it with
``qtbot``); ``run(endpoints)`` is what ``polarfuse gui`` calls.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2  # noqa: F401 - loaded here, see below
from PySide6 import QtCore, QtWidgets

from app.gui.bridge import BridgeLogHandler, EventBridge, attach_log_handler, detach_log_handler
from app.gui.calib_page import CalibrationPage
from app.gui.capture_page import CapturePage
from app.gui.controllers import DeviceSet
from app.gui.devices_page import DevicesPage
from app.gui.fusion_page import FusionPage
from app.gui.heap import freeze_startup, thaw
from app.gui.jobs import WARM, Job
from app.gui.sessions_page import SessionsPage
from app.gui.simbench import BenchEnded, BenchKeeper, Endpoints, SimBench
from app.gui.window import MainWindow
from app.warmup import warm_kernels

log = logging.getLogger(__name__)

# OpenCV is imported with the window, not where it is first used (a capture's first frame, on
# the session writer's thread): loading its library takes ~80 ms with the interpreter lock held
# throughout, and the event loop stalled that long at the start of every first capture.

# sim replay's polarizer answers the recorded capture's conversation line by line: the live
# controller's own HELLO/STREAM would depart from it, so only a capture opens it.
REPLAY_POLARIZER = ("replay: the polarizer answers only the recorded capture's commands; "
                    "Capture on the Capture page replays them (not opened live)")


def _warm() -> None:
    """Compile the kernels, then freeze what the compile left alive (``app.gui.heap``)."""
    warm_kernels()
    freeze_startup(collect=False)


@dataclass
class Gui:
    """What ``build`` made; ``close()`` stops the controllers and detaches the log handler."""

    window: MainWindow
    bridge: EventBridge
    devices: DeviceSet
    log_handler: BridgeLogHandler
    keeper: BenchKeeper
    capture: CapturePage | None = None

    def replay(self, session: Path) -> None:
        """Replay ``session`` through ``polarfuse sim replay`` and point every page at it (the
        child takes seconds to start: the keeper's thread starts it, see :class:`BenchKeeper`);
        the session becomes the one in use. A ``JobDone("replay SESSION")`` follows."""
        table = session / "streams" / "lidar.cal"

        def retarget(endpoints: Endpoints) -> str:
            self.devices.retarget(endpoints, cal=str(table) if table.is_file() else None,
                                  leave={"polarizer": REPLAY_POLARIZER})
            return str(session)

        self.window.set_session(session)
        self.keeper.start(f"replay {session}", SimBench.replay(session), retarget)

    def bench_ended(self, ev: object) -> None:
        """A replay played to its end: its devices are disconnected (grey, not red: nothing
        failed) and the log says so."""
        if isinstance(ev, BenchEnded):
            log.info("%s: the recording has ended (sim replay exited %s); devices disconnected",
                     ev.name, ev.returncode)
            for name in self.devices.NAMES:
                self.devices.disconnect(name)

    def close(self) -> None:
        # The devices first, for good: a capture cancelled below connects them again at its
        # end, and that must now do nothing (the bench would be talking to a closed app).
        self.devices.end()
        if self.capture is not None:
            self.capture.end()
        self.keeper.close()
        self.bridge.drain()
        self.bridge.stop()
        detach_log_handler(self.log_handler)
        thaw()


def build(endpoints: Endpoints, *, cal: str | None = None, sessions_dir: Path | None = None,
          session: Path | None = None, connect: bool = True, calib: Path | None = None,
          k_json: Path | None = None) -> Gui:
    """The window with every page, its controllers made from ``endpoints`` (started when
    ``connect``); ``calib`` and ``k_json`` (the bench file's) prefill the Fusion page's
    CALIB.json and the Calibration page's K.json. A QApplication must exist."""
    bridge = EventBridge()
    handler = attach_log_handler(bridge)
    devices = DeviceSet(endpoints, emit=bridge.post, cal=cal)
    window = MainWindow(bridge)
    window.add_page(DevicesPage(devices, bridge), "Devices")
    capture = CapturePage(window, devices, folder=sessions_dir or Path.cwd(), cal=cal)
    window.add_page(capture, "Capture")
    window.add_page(CalibrationPage(window, folder=sessions_dir, k_json=k_json), "Calibration")
    window.add_page(FusionPage(window, calib=calib), "Fusion")
    sessions_page = SessionsPage(window, folder=sessions_dir)
    window.add_page(sessions_page, "Sessions")
    gui = Gui(window, bridge, devices, handler, BenchKeeper(emit=bridge.post), capture)
    sessions_page.replay = gui.replay
    bridge.other.connect(gui.bench_ended)
    if session is not None:
        window.set_session(session)
    freeze_startup(collect=True)  # before any device streams: the loop's work starts here
    # The first capture must not compile; started once every page listens for its end (the
    # Capture page's Start waits for it).
    Job(WARM, _warm, emit=bridge.post).start()
    if connect:
        devices.connect_all()
    return gui


def run(endpoints: Endpoints, *, quit_after_s: float | None = None, replay: Path | None = None,
        **options: object) -> int:
    """Show the window and run the event loop until it closes (or ``quit_after_s`` passes);
    with ``replay``, start by replaying that session (:meth:`Gui.replay`, as the Sessions
    page's Replay does). Returns the exit code."""
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(sys.argv[:1])
    app.setApplicationName("polarfuse")
    gui = build(endpoints, **options)  # type: ignore[arg-type]
    gui.window.show()
    if replay is not None:
        gui.replay(replay)
    if quit_after_s is not None:
        QtCore.QTimer.singleShot(round(quit_after_s * 1000), gui.window.close)
    try:
        return int(app.exec())
    finally:
        gui.close()
