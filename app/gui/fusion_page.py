"""The Fusion page: ``polarfuse fuse`` on the session in use, in a job, its target read out and
its HTML report one click away. It calls the command's own ``fuse_session`` and
``write_outputs``, so the page writes exactly what the command would."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from app.gui.jobs import Job, JobDone
from app.gui.window import MainWindow

JOB = "fuse"


def run_fuse(session: Path, calib: Path, out: Path) -> dict[str, Any]:
    """Fuse ``session`` with ``calib`` into ``out`` (outputs replaced); returns the summary."""
    from app.cmd_fuse import fuse_session, write_outputs

    files, summary = fuse_session(session, calib)
    write_outputs(out, files, overwrite=True)
    summary["out"] = str(out)
    return summary


def describe(target: dict[str, Any] | None) -> str:
    """The target in words, as ``polarfuse fuse`` prints it."""
    if target is None:
        return "pane found, no target behind it"
    if target.get("case") == "contact":
        return f"target at {target['range_m']:.3f} ± {target['range_sigma_m']:.3f} m (contact)"
    near, far = target["range_interval_m"]
    return f"target between {near:.2f} and {far:.2f} m (bounds)"


class FusionPage(QtWidgets.QWidget):
    def __init__(self, window: MainWindow) -> None:
        super().__init__()
        self.window_ = window
        self.summary: dict[str, Any] | None = None
        self.error = ""
        self.session = QtWidgets.QLabel("no session in use (Sessions → Open, or a capture)")
        self.session.setObjectName("fusion_session")
        self.calib = QtWidgets.QLineEdit("")
        self.calib.setObjectName("fusion_calib")
        self.calib.setPlaceholderText("CALIB.json (default: SESSION/calibration.json)")
        self.fuse_btn = QtWidgets.QPushButton("Fuse")
        self.fuse_btn.setObjectName("fusion_run")
        self.report_btn = QtWidgets.QPushButton("Open report")
        self.report_btn.setObjectName("fusion_report")
        self.report_btn.setEnabled(False)
        self.target = QtWidgets.QLabel("")
        self.target.setObjectName("fusion_target")
        font = self.target.font()
        font.setPointSize(font.pointSize() + 4)
        self.target.setFont(font)
        self.details = QtWidgets.QPlainTextEdit()
        self.details.setReadOnly(True)
        form = QtWidgets.QFormLayout()
        form.addRow("Session", self.session)
        form.addRow("Calibration", self.calib)
        buttons = QtWidgets.QHBoxLayout()
        buttons.addWidget(self.fuse_btn)
        buttons.addWidget(self.report_btn)
        buttons.addStretch(1)
        col = QtWidgets.QVBoxLayout(self)
        col.addLayout(form)
        col.addLayout(buttons)
        col.addWidget(self.target)
        col.addWidget(self.details, 1)
        self.fuse_btn.clicked.connect(self.fuse)
        self.report_btn.clicked.connect(self.open_report)
        window.session_changed.connect(self._session)
        window.bridge.other.connect(self._done)

    @QtCore.Slot(object)
    def _session(self, path: Path | None) -> None:
        self.session.setText("no session in use" if path is None else str(path))

    @QtCore.Slot()
    def fuse(self) -> None:
        session = self.window_.session
        if session is None:
            self.target.setText("no session in use")
            return
        calib = Path(self.calib.text()) if self.calib.text() else session / "calibration.json"
        self.summary, self.error = None, ""
        self.fuse_btn.setEnabled(False)
        self.target.setText(f"fusing {session.name} …")
        Job(JOB, run_fuse, session, calib, session / "fusion",
            emit=self.window_.bridge.post).start()

    @QtCore.Slot(object)
    def _done(self, ev: object) -> None:
        if not (isinstance(ev, JobDone) and ev.name == JOB):
            return
        self.fuse_btn.setEnabled(True)
        if not ev.ok:
            self.error = ev.error
            self.target.setText(f"fuse failed: {ev.error}")
            return
        self.summary = ev.result
        self.target.setText(describe(ev.result.get("target")))
        self.details.setPlainText("\n".join(f"{k}: {v}" for k, v in ev.result.items()))
        self.report_btn.setEnabled(True)

    def report_path(self) -> Path | None:
        return None if self.summary is None else Path(self.summary["out"]) / "report.html"

    @QtCore.Slot()
    def open_report(self) -> None:
        path = self.report_path()
        if path is not None:
            QtGui.QDesktopServices.openUrl(QtCore.QUrl.fromLocalFile(str(path)))
