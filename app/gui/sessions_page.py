"""The Sessions page: a folder of sessions listed, verified in a worker, one opened for use."""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path

from PySide6 import QtCore, QtWidgets

from app.gui import sessions
from app.gui.jobs import Job, JobDone
from app.gui.simbench import BenchEnded
from app.gui.window import MainWindow

COLUMNS = ("Session", "Created", "Scene", "Devices", "Complete")


def replay_available() -> bool:
    """Whether this build has ``sim replay`` (sim/replay.py)."""
    return importlib.util.find_spec("sim.replay") is not None


class SessionsPage(QtWidgets.QWidget):
    """Lists ``sessions.scan(folder)``; Verify runs ``sessions.check`` on a job thread."""

    def __init__(self, window: MainWindow, *, folder: Path | None = None) -> None:
        super().__init__()
        self.window_ = window
        self.bridge = window.bridge
        self.rows: list[sessions.SessionInfo] = []
        self.folder = QtWidgets.QLineEdit(str(folder or Path.cwd()))
        self.folder.setObjectName("sessions_folder")
        browse = QtWidgets.QPushButton("Browse…")
        browse.clicked.connect(self._browse)
        refresh = QtWidgets.QPushButton("Refresh")
        refresh.setObjectName("sessions_refresh")
        refresh.clicked.connect(self.refresh)
        self.table = QtWidgets.QTableWidget(0, len(COLUMNS))
        self.table.setObjectName("sessions_table")
        self.table.setHorizontalHeaderLabels(COLUMNS)
        self.table.setSelectionBehavior(QtWidgets.QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QtWidgets.QAbstractItemView.SelectionMode.SingleSelection)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.horizontalHeader().setStretchLastSection(True)
        self.verify_btn = QtWidgets.QPushButton("Verify")
        self.verify_btn.setObjectName("sessions_verify")
        self.open_btn = QtWidgets.QPushButton("Open for fusion")
        self.open_btn.setObjectName("sessions_open")
        self.replay_btn = QtWidgets.QPushButton("Replay")
        self.replay_btn.setObjectName("sessions_replay")
        self.replay_btn.setEnabled(replay_available())
        if not replay_available():
            self.replay_btn.setToolTip("needs `polarfuse sim replay`, not in this build")
        self.result = QtWidgets.QLabel("")
        self.result.setObjectName("sessions_result")
        self.result.setWordWrap(True)
        top = QtWidgets.QHBoxLayout()
        top.addWidget(QtWidgets.QLabel("Folder"))
        top.addWidget(self.folder, 1)
        top.addWidget(browse)
        top.addWidget(refresh)
        buttons = QtWidgets.QHBoxLayout()
        for b in (self.verify_btn, self.open_btn, self.replay_btn):
            buttons.addWidget(b)
        buttons.addStretch(1)
        col = QtWidgets.QVBoxLayout(self)
        col.addLayout(top)
        col.addWidget(self.table, 1)
        col.addLayout(buttons)
        col.addWidget(self.result)
        self.replay: Callable[[Path], object] | None = None
        self.replay_btn.clicked.connect(self.replay_selected)
        self.verify_btn.clicked.connect(self.verify_selected)
        self.open_btn.clicked.connect(self.open_selected)
        self.bridge.other.connect(self._job_done)
        self.refresh()

    def _browse(self) -> None:
        d = QtWidgets.QFileDialog.getExistingDirectory(self, "Sessions folder", self.folder.text())
        if d:
            self.folder.setText(d)
            self.refresh()

    @QtCore.Slot()
    def refresh(self) -> None:
        try:
            self.rows = sessions.scan(self.folder.text())
        except OSError as exc:
            self.rows = []
            self.result.setText(str(exc))
        self.table.setRowCount(len(self.rows))
        for i, r in enumerate(self.rows):
            done = "error: " + r.error if r.error else (
                "yes" if r.complete else "no — lacks " + ", ".join(r.lacks))
            devs = ", ".join(r.devices) + (" (simulated)" if r.simulated else "")
            for j, text in enumerate((r.path.name, r.created, r.scene, devs, done)):
                self.table.setItem(i, j, QtWidgets.QTableWidgetItem(text))
        self.table.resizeColumnsToContents()
        if self.rows:
            self.table.selectRow(0)

    def selected(self) -> sessions.SessionInfo | None:
        i = self.table.currentRow()
        return self.rows[i] if 0 <= i < len(self.rows) else None

    @QtCore.Slot()
    def verify_selected(self) -> None:
        row = self.selected()
        if row is None:
            self.result.setText("no session selected")
            return
        self.result.setText(f"verifying {row.path.name} …")
        self.verify_btn.setEnabled(False)
        Job(f"verify {row.path}", sessions.check, row.path, emit=self.bridge.post).start()

    @QtCore.Slot(object)
    def _job_done(self, ev: object) -> None:
        if isinstance(ev, BenchEnded) and ev.name.startswith("replay "):
            name = Path(ev.name[len("replay "):]).name
            self.result.setText(f"{name}: replay ended, the recording is over (Replay again "
                                "to repeat it)")
            return
        if isinstance(ev, JobDone) and ev.name.startswith("replay "):
            name = Path(ev.name[len("replay "):]).name
            self.result.setText(f"{name}: replaying on every page" if ev.ok else
                                f"{name}: cannot replay: {ev.error}")
            return
        if not (isinstance(ev, JobDone) and ev.name.startswith("verify ")):
            return
        self.verify_btn.setEnabled(True)
        name = Path(ev.name[len("verify "):]).name
        if not ev.ok:
            self.result.setText(f"{name}: cannot verify: {ev.error}")
        elif ev.result:
            self.result.setText(f"{name}: {len(ev.result)} problems: " + "; ".join(ev.result))
        else:
            self.result.setText(f"{name}: every file matches its manifest sha256")

    @QtCore.Slot()
    def replay_selected(self) -> None:
        row = self.selected()
        if row is None or row.error or self.replay is None:
            self.result.setText("no readable session selected")
            return
        self.result.setText(f"replaying {row.path.name} through sim replay …")
        self.replay(row.path)

    @QtCore.Slot()
    def open_selected(self) -> None:
        row = self.selected()
        if row is None or row.error:
            self.result.setText("no readable session selected")
            return
        self.window_.set_session(row.path)
        self.result.setText(f"{row.path.name} opened")
