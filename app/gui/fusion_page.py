"""The Fusion page: ``polarfuse fuse`` on the session in use, in a job, its target read out and
its HTML report one click away. It calls the command's own ``fuse_session`` and
``write_outputs``, so the page writes exactly what the command would; then it reads those files
back (a second job, :mod:`app.gui.fusion_view`) for the 3D view's layers — the LiDAR cloud
coloured by intensity, DoP, AoP or edges, the image-derived fill, the glass polygon and the
target's box with its range ± σ, each on a checkbox — and the 2D overlay of the LiDAR points on
S0."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from app.gui import fusion_view as fv
from app.gui.jobs import Job, JobDone
from app.gui.views import CloudView, ImagePanel
from app.gui.window import MainWindow

JOB, LAYERS = "fuse", "fusion layers"
GLASS_RGBA = (0.3, 0.8, 1.0, 1.0)
TARGET_RGBA = (1.0, 0.2, 0.2, 1.0)
LABEL_RGBA = (1.0, 0.95, 0.3, 1.0)  # yellow reads over the cloud and the pane, red did not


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
    def __init__(self, window: MainWindow, *, calib: Path | None = None) -> None:
        super().__init__()
        self.window_ = window
        self.summary: dict[str, Any] | None = None
        self.error = ""
        self.session = QtWidgets.QLabel("no session in use (Sessions → Open, or a capture)")
        self.session.setObjectName("fusion_session")
        self.calib = QtWidgets.QLineEdit("" if calib is None else str(calib))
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
        self.details.setMaximumHeight(110)
        self.scene: fv.FusedScene | None = None
        self.channel = QtWidgets.QComboBox()
        self.channel.setObjectName("fusion_channel")
        self.channel.addItems(fv.CHANNELS)
        self.layers = {name: QtWidgets.QCheckBox(text) for name, text in (
            ("lidar", "LiDAR cloud"), ("fill", "image fill"), ("glass", "glass"),
            ("target", "target box"))}
        for name, box in self.layers.items():
            box.setObjectName(f"fusion_layer_{name}")
            box.setChecked(True)
            box.toggled.connect(self.redraw)
        self.channel.currentTextChanged.connect(self.redraw)
        self.cloud = CloudView()  # software-rendered: draws on every platform, offscreen too
        self.overlay = ImagePanel()
        self.overlay.setObjectName("fusion_overlay")
        self.drawn_points = 0
        form = QtWidgets.QFormLayout()
        form.addRow("Session", self.session)
        form.addRow("Calibration", self.calib)
        buttons = QtWidgets.QHBoxLayout()
        buttons.addWidget(self.fuse_btn)
        buttons.addWidget(self.report_btn)
        buttons.addStretch(1)
        layer_row = QtWidgets.QHBoxLayout()
        layer_row.addWidget(QtWidgets.QLabel("colour by"))
        layer_row.addWidget(self.channel)
        for box in self.layers.values():
            layer_row.addWidget(box)
        layer_row.addStretch(1)
        views = QtWidgets.QHBoxLayout()
        views.addWidget(self.cloud, 1)
        views.addWidget(self.overlay, 1)
        col = QtWidgets.QVBoxLayout(self)
        col.addLayout(form)
        col.addLayout(buttons)
        col.addWidget(self.target)
        col.addLayout(layer_row)
        col.addLayout(views, 1)
        col.addWidget(self.details)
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
        self.summary, self.error, self.scene = None, "", None
        self._calib = calib
        self.fuse_btn.setEnabled(False)
        self.target.setText(f"fusing {session.name} …")
        Job(JOB, run_fuse, session, calib, session / "fusion",
            emit=self.window_.bridge.post).start()

    @QtCore.Slot(object)
    def _done(self, ev: object) -> None:
        if isinstance(ev, JobDone) and ev.name == LAYERS:
            self._layers_done(ev)
            return
        if not (isinstance(ev, JobDone) and ev.name == JOB):
            return
        self.fuse_btn.setEnabled(True)
        if not ev.ok:
            self.error = ev.error
            self.target.setText(f"fuse failed: {ev.error}")
            return
        self.summary = ev.result
        self.target.setText(describe(ev.result.get("target")))
        self.details.setPlainText(fv.summary_text(ev.result))
        self.report_btn.setEnabled(True)
        out, session = Path(ev.result["out"]), Path(ev.result["session"])
        Job(LAYERS, fv.load_layers, out, session, self._calib,
            emit=self.window_.bridge.post).start()

    def _layers_done(self, ev: JobDone) -> None:
        if not ev.ok:
            self.details.appendPlainText(f"layers: {ev.error}")
            return
        self.scene, rgb = ev.result
        self.overlay.show_image(rgb, levels=(0, 255))
        self.redraw()

    @QtCore.Slot()
    def redraw(self) -> None:
        """The 3D view's layers as the checkboxes say (the arrays are ready: no wait)."""
        scene = self.scene
        if scene is None:
            return
        xyz, rgba = fv.layer_points(scene, channel=self.channel.currentText(),
                                    lidar=self.layers["lidar"].isChecked(),
                                    fill=self.layers["fill"].isChecked())
        self.drawn_points = len(xyz)
        if isinstance(self.cloud, CloudView):
            self._draw_layers(scene, xyz, rgba)

    def _draw_layers(self, scene: fv.FusedScene, xyz: np.ndarray, rgba: np.ndarray) -> None:
        assert isinstance(self.cloud, CloudView)
        view = self.cloud
        view.set_cloud(xyz, rgba)
        shown = set(view.layer_names())
        if len(scene.glass_corners_m) >= 3:
            view.set_polygon("glass", scene.glass_corners_m, colour=GLASS_RGBA, fill_alpha=0.2)
            view.show_layer("glass", self.layers["glass"].isChecked())
        elif "glass" in shown:
            view.remove_layer("glass")
        centre, size = fv.target_box(scene.target)
        drawn = []
        if centre is not None:
            if size is not None:
                view.set_lines("target", fv.box_segments(centre, size), colour=TARGET_RGBA)
                drawn.append("target")
            top = centre + np.array([0.0, 0.0, (0.0 if size is None else size[2] / 2) + 0.1])
            view.set_label("target_range", top, fv.target_label(scene.target),
                           colour=LABEL_RGBA)  # just above the box
            drawn.append("target_range")
        for name in ("target", "target_range"):
            if name in drawn:
                view.show_layer(name, self.layers["target"].isChecked())
            elif name in shown:
                view.remove_layer(name)

    def report_path(self) -> Path | None:
        return None if self.summary is None else Path(self.summary["out"]) / "report.html"

    @QtCore.Slot()
    def open_report(self) -> None:
        path = self.report_path()
        if path is not None:
            QtGui.QDesktopServices.openUrl(QtCore.QUrl.fromLocalFile(str(path)))
