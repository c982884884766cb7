"""The one adapter between the controllers' threads and Qt: events in, typed signals out.

Controllers call :meth:`EventBridge.post` from any thread (it only puts on a queue). A timer on
the GUI thread drains the queue at display rate and emits one signal per kind, keeping only the
newest camera image, LiDAR frame and device state per device of each tick: a display that is
slower than the devices skips frames, and no signal is ever emitted per packet or per frame.
Log records of the app's loggers come in the same way and leave as text lines.
"""

from __future__ import annotations

import logging
import queue
import time

from PySide6 import QtCore

from app.gui.controllers import CameraImage, CommandDone, LidarScan
from app.gui.health import DeviceState

log = logging.getLogger(__name__)

DISPLAY_HZ = 30
LOGGERS = ("drivers", "sim", "fusion", "app")  # whose lines the log pane shows


class EventBridge(QtCore.QObject):
    """Drains the controllers' events on the GUI thread.

    Signals
    -------
    state(DeviceState) : a device's light changed or was re-reported.
    camera(CameraImage) : the newest camera image of the tick.
    lidar(LidarScan) : the newest LiDAR frame of the tick.
    command(CommandDone) : a device command ended.
    log_line(str) : one formatted log record.
    other(object) : any other event (capture progress, results of workers).
    """

    state = QtCore.Signal(object)
    camera = QtCore.Signal(object)
    lidar = QtCore.Signal(object)
    command = QtCore.Signal(object)
    log_line = QtCore.Signal(str)
    other = QtCore.Signal(object)

    def __init__(self, parent: QtCore.QObject | None = None, *, hz: float = DISPLAY_HZ) -> None:
        super().__init__(parent)
        self._q: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._timer = QtCore.QTimer(self)
        self._timer.setInterval(round(1000 / hz))
        self._timer.timeout.connect(self.drain)
        self._timer.start()
        self.counts = {"camera_in": 0, "camera_out": 0, "lidar_in": 0, "lidar_out": 0}

    def post(self, event: object) -> None:
        """Thread-safe and never blocks: what controllers call with each event."""
        self._q.put(event)

    def drain(self) -> None:
        """Emit what arrived since the last tick (GUI thread)."""
        states: dict[str, DeviceState] = {}
        cam: CameraImage | None = None
        scan: LidarScan | None = None
        rest: list[object] = []
        deadline = time.monotonic() + 0.5 / DISPLAY_HZ  # never hold the loop on a flood
        while time.monotonic() < deadline:
            try:
                ev = self._q.get_nowait()
            except queue.Empty:
                break
            if isinstance(ev, DeviceState):
                states[ev.device] = ev
            elif isinstance(ev, CameraImage):
                cam = ev
                if ev.taken is not None:  # its controller may stretch the next one now
                    ev.taken()
                self.counts["camera_in"] += 1
            elif isinstance(ev, LidarScan):
                scan = ev
                self.counts["lidar_in"] += 1
            else:
                rest.append(ev)
        for st in states.values():
            self.state.emit(st)
        if cam is not None:
            self.counts["camera_out"] += 1
            self.camera.emit(cam)
        if scan is not None:
            self.counts["lidar_out"] += 1
            self.lidar.emit(scan)
        for ev in rest:
            if isinstance(ev, str):
                self.log_line.emit(ev)
            elif isinstance(ev, CommandDone):
                self.command.emit(ev)
            else:
                self.other.emit(ev)

    def stop(self) -> None:
        self._timer.stop()


class BridgeLogHandler(logging.Handler):
    """Sends formatted log records to the bridge (as ``str`` events) from any thread."""

    def __init__(self, bridge: EventBridge, level: int = logging.INFO) -> None:
        super().__init__(level)
        self.bridge = bridge
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s",
                                            "%H:%M:%S"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.bridge.post(self.format(record))
        except Exception:
            self.handleError(record)


def attach_log_handler(bridge: EventBridge, *, level: int = logging.INFO) -> BridgeLogHandler:
    """Route the app's loggers (``LOGGERS``) at ``level`` and above into the log pane."""
    handler = BridgeLogHandler(bridge, level)
    for name in LOGGERS:
        lg = logging.getLogger(name)
        lg.addHandler(handler)
        if lg.getEffectiveLevel() > level:
            lg.setLevel(level)
    return handler


def detach_log_handler(handler: BridgeLogHandler) -> None:
    for name in LOGGERS:
        logging.getLogger(name).removeHandler(handler)
