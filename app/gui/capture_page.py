"""The Capture page: settings, Start/Cancel, progress per angle and overall, each angle's
average as it lands, then S0/DoP/AoP in pseudo-colour. The capture is ``app.acquire``'s."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

from PySide6 import QtCore, QtWidgets

from app.acquire import NOMINAL_ANGLES_DEG, CaptureEvent, CaptureSettings
from app.gui.capture import CaptureRun, ExposureMean, PolarImages, load_session_images
from app.gui.controllers import DeviceSet
from app.gui.jobs import WARM, Job, JobDone
from app.gui.views import ImagePanel
from app.gui.window import MainWindow

JOB = "capture"
CANCEL_WAIT_S = 30.0  # a cancelled capture stops within a frame or a move; slack for a loaded box


class CapturePage(QtWidgets.QWidget):
    # Over 80 lines by design: the page's widget tree in reading order, a few lines of layout per
    # block; split up, each piece would only hand the same dozen widgets back and forth.
    def __init__(self, window: MainWindow, devices: DeviceSet, *, folder: Path,
                 cal: str | None) -> None:
        super().__init__()
        self.window_ = window
        self.devices = devices
        self.cal = Path(cal) if cal else None
        self.run: CaptureRun | None = None
        self.job: Job | None = None
        self.last_event: CaptureEvent | None = None
        self.result: JobDone | None = None
        self.polar: PolarImages | None = None
        self.out = QtWidgets.QLineEdit(str(folder / _dt.datetime.now().strftime(
            "capture-%Y%m%d-%H%M%S")))
        self.out.setObjectName("capture_out")
        self.frames = QtWidgets.QSpinBox()
        self.frames.setObjectName("capture_frames")
        self.frames.setRange(1, 500)
        self.frames.setValue(4)
        self.settle = QtWidgets.QDoubleSpinBox()
        self.settle.setRange(0.0, 2000.0)
        self.settle.setValue(60.0)
        self.settle.setSuffix(" ms")
        self.overwrite = QtWidgets.QCheckBox("overwrite")
        self.start_btn = QtWidgets.QPushButton("Start")
        self.start_btn.setObjectName("capture_start")
        # Until the start-up job has loaded the kernels: a capture that compiled them itself
        # would hold the interpreter lock, and the window, for seconds on a machine's first run.
        self.start_btn.setEnabled(False)
        self.start_btn.setToolTip("waiting for the compiled kernels to load")
        self.cancel_btn = QtWidgets.QPushButton("Cancel")
        self.cancel_btn.setObjectName("capture_cancel")
        self.cancel_btn.setEnabled(False)
        self.status = QtWidgets.QLabel("idle")
        self.status.setObjectName("capture_status")
        self.status.setWordWrap(True)
        # Room for three lines from the start: a message that wraps does not move the column.
        self.status.setMinimumHeight(3 * self.status.fontMetrics().lineSpacing())
        self.status.setAlignment(QtCore.Qt.AlignmentFlag.AlignLeft
                                 | QtCore.Qt.AlignmentFlag.AlignTop)
        form = QtWidgets.QFormLayout()
        form.addRow("Session folder", self.out)
        form.addRow("Frames per angle", self.frames)
        form.addRow("Settle after a move", self.settle)
        form.addRow("", self.overwrite)
        buttons = QtWidgets.QHBoxLayout()
        buttons.addWidget(self.start_btn)
        buttons.addWidget(self.cancel_btn)
        buttons.addStretch(1)
        self.overall = QtWidgets.QProgressBar()
        self.overall.setObjectName("capture_overall")
        self.overall.setValue(0)
        self.per_angle: dict[float, QtWidgets.QProgressBar] = {}
        self.means: dict[float, ImagePanel] = {}
        grid = QtWidgets.QGridLayout()
        for j, a in enumerate(NOMINAL_ANGLES_DEG):
            bar = QtWidgets.QProgressBar()
            bar.setObjectName(f"capture_angle_{a:g}")
            bar.setFormat(f"{a:g}°: %v / %m")
            bar.setRange(0, self.frames.value())
            bar.setValue(0)
            self.per_angle[a] = bar
            panel = ImagePanel()
            panel.setObjectName(f"capture_mean_{a:g}")
            self.means[a] = panel
            grid.addWidget(bar, 0, j)
            grid.addWidget(panel, 1, j)
        # AoP wraps at 180°: a cyclic map, so 179° and 1° look alike.
        self.s0, self.dop, self.aop = (ImagePanel(cmap=c) for c in ("inferno", "viridis",
                                                                     "CET-C6"))
        for j, (name, panel) in enumerate((("S0", self.s0), ("DoP", self.dop),
                                            ("AoP", self.aop))):
            panel.setObjectName(f"capture_{name.lower()}")
            grid.addWidget(QtWidgets.QLabel(name), 2, j)
            grid.addWidget(panel, 3, j)
        left = QtWidgets.QVBoxLayout()
        left.addLayout(form)
        left.addLayout(buttons)
        left.addWidget(QtWidgets.QLabel("Overall"))
        left.addWidget(self.overall)
        left.addWidget(self.status)
        left.addStretch(1)
        row = QtWidgets.QHBoxLayout(self)
        box = QtWidgets.QWidget()
        box.setLayout(left)
        box.setMaximumWidth(330)
        row.addWidget(box)
        row.addLayout(grid, 1)
        self.start_btn.clicked.connect(self.start)
        self.cancel_btn.clicked.connect(self.cancel)
        window.bridge.other.connect(self._event)
        window.session_changed.connect(self.show_session)

    @QtCore.Slot(object)
    def show_session(self, path: Path | None) -> None:
        """A session opened elsewhere (Sessions page): show its means and S0/DoP/AoP."""
        if path is None or (self.run is not None and self.result is None):
            return  # nothing to show, or our own capture is running into it
        self.polar = None
        Job(f"load {path}", load_session_images, path, self.window_.bridge.post,
            emit=self.window_.bridge.post).start()

    def settings(self) -> CaptureSettings:
        return CaptureSettings(frames_per_angle=self.frames.value(),
                               settle_s=self.settle.value() / 1000.0)

    @QtCore.Slot()
    def start(self) -> None:
        try:
            settings = self.settings()
        except ValueError as exc:
            self.status.setText(str(exc))
            return
        out = Path(self.out.text())
        self.result = None
        self.polar = None
        for bar in self.per_angle.values():
            bar.setRange(0, settings.frames_per_angle)
            bar.setValue(0)
        self.overall.setValue(0)
        self.run = CaptureRun(out, self.devices, settings=settings, cal=self.cal,
                              emit=self.window_.bridge.post, overwrite=self.overwrite.isChecked())
        self.job = Job(JOB, self.run, emit=self.window_.bridge.post).start()
        self.start_btn.setEnabled(False)
        self.cancel_btn.setEnabled(True)
        self.status.setText(f"capturing into {out} …")
        self.window_.set_session(out)

    @QtCore.Slot()
    def cancel(self) -> None:
        if self.run is not None:
            self.run.cancel()
            self.status.setText("cancelling …")

    def end(self, timeout_s: float = CANCEL_WAIT_S) -> None:
        """The app is closing: cancel a capture still running and wait up to ``timeout_s``
        for it to close the devices it opened (the session is left readable, as Cancel
        leaves it)."""
        self.cancel()
        if self.job is not None:
            self.job.join(timeout_s)

    @QtCore.Slot(object)
    def _event(self, ev: object) -> None:
        if isinstance(ev, CaptureEvent):
            self._progress(ev)
        elif isinstance(ev, ExposureMean):
            panel = self.means.get(ev.angle_deg)
            if panel is not None:
                panel.show_image(ev.display, levels=(0, 255))
        elif isinstance(ev, PolarImages):
            self.polar = ev
            self.s0.show_image(ev.s0_display, levels=(0, 255))
            self.dop.show_image(ev.dop, levels=ev.dop_levels)
            self.aop.show_image(ev.aop_deg, levels=(0.0, 180.0))
        elif isinstance(ev, JobDone) and ev.name == WARM:
            self.start_btn.setToolTip("")
            if not ev.ok:
                self.status.setText(f"the kernels did not load ({ev.error}): the first "
                                    "capture compiles them")
            self.start_btn.setEnabled(self.job is None or self.result is not None)
        elif isinstance(ev, JobDone) and ev.name == JOB:
            self.result = ev
            self.start_btn.setEnabled(True)
            self.cancel_btn.setEnabled(False)
            if not ev.ok:
                self.status.setText(f"capture failed: {ev.error}")
            elif ev.result.get("aborted"):
                self.status.setText(f"cancelled: {ev.result.get('session')} is readable and "
                                    "marked incomplete")
            else:
                cycle = ev.result.get("cycle_s")
                took = (f", {len(self.per_angle)} angles in {cycle:.2f} s"
                        if isinstance(cycle, float) else "")
                self.status.setText(f"done: {ev.result.get('session')}{took}")
                self.overall.setValue(100)

    def _progress(self, ev: CaptureEvent) -> None:
        self.last_event = ev
        self.overall.setValue(round(100 * ev.progress))
        if ev.kind == "frame" and ev.angle_deg in self.per_angle and ev.needed:
            self.per_angle[ev.angle_deg].setValue(ev.kept)
        if ev.kind in ("homing", "homed", "angle_reached", "fault", "recovered", "identified"):
            self.status.setText(f"{ev.kind.replace('_', ' ')}"
                                f"{'' if ev.angle_deg is None else f' at {ev.angle_deg:g}°'}"
                                f"{': ' + ev.message if ev.message else ''}")
