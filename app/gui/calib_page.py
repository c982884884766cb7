"""The Calibration page: board sessions in, CALIB.json and its exports out.

Load lists a folder's sessions and finds the board in each (a job); the poses list shows each
with its pairs and its errors, a tick leaves a pose in or out. The pose shown has its S0 with the
detected corners (green) and, once solved, where the calibration puts them (red crosses), its
LiDAR cloud with the board's corners (3D view) and its reflectivity panorama with them. The bars
are the paper's Fig. 25: each pair's error on the fit, held-out errors as crosses, τ dashed;
click a bar to select its pair, Drop pair leaves it out. Add pair takes a pixel clicked on S0
and a slot clicked on the panorama. Every change re-solves in a job (:mod:`app.gui.calib_model`).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

from app.gui import calib_model as cm
from app.gui import sessions
from app.gui.imaging import Camera as ViewCamera
from app.gui.jobs import Job, JobDone
from app.gui.views import CloudView, ImagePanel
from app.gui.window import MainWindow
from fusion.camera import Camera

LOAD, SOLVE, SAVE = "calibration load", "calibration solve", "calibration save"
CORNER_RGBA = (1.0, 0.1, 0.1, 1.0)  # the board's corners in the cloud
CORNER_MARK_PX = 4.0  # a corner apart from the next once the board fills BOARD_VIEW_SHARE
BOARD_VIEW_SHARE = 0.25  # of the 3D view's width the board's corners span when a pose is shown
POSE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf")


class PoseLoaded:
    """One board session read (posted by the load job as it goes; ``generation`` ties it to
    the Load click that asked for it)."""

    def __init__(self, generation: int, index: int, view: cm.PoseView) -> None:
        self.generation, self.index, self.view = generation, index, view


def _marks(panel: ImagePanel, *, symbol: str, colour: str, size: int) -> pg.ScatterPlotItem:
    item = pg.ScatterPlotItem(symbol=symbol, size=size, pen=pg.mkPen(colour, width=1.5),
                              brush=pg.mkBrush(None))
    panel.view.addItem(item)
    return item


def _at_centres(uv_px: np.ndarray) -> np.ndarray:
    """Pixel (u, v), (0, 0) the centre of the top-left pixel, as item coordinates."""
    return np.asarray(uv_px, np.float64).reshape(-1, 2) + 0.5


def framing(camera: ViewCamera, xyz_m: np.ndarray, share: float = BOARD_VIEW_SHARE
            ) -> ViewCamera:
    """``camera`` centred on the points (N, 3) metres, as far from them as makes their widest
    extent ``share`` of the view's width; its direction kept."""
    span_m = max(float(np.ptp(xyz_m, axis=0).max()), 0.05)
    distance_m = span_m / share / (2 * math.tan(math.radians(camera.fov_deg) / 2))
    x, y, z = (float(c) for c in np.mean(xyz_m, axis=0))
    return dataclasses.replace(camera, center_m=(x, y, z), distance_m=distance_m)


class ResidualBars(pg.PlotWidget):
    """Fig. 25: one bar per pair (fit error, px, coloured by pose), held-out errors as red
    crosses, τ dashed; ``pair_clicked(int)`` gives the index of the bar clicked."""

    pair_clicked = QtCore.Signal(int)

    def __init__(self) -> None:
        super().__init__(background="w")
        self.setObjectName("calib_bars")
        self.setMinimumHeight(170)
        self.showGrid(y=True, alpha=0.3)
        self.setLabel("left", "error", units="px")
        self.setLabel("bottom", "pair, grouped by pose (one colour per pose)")
        self.setTitle("bars: error on the fit · ×: held out (its pose left out of the fit) · "
                      "dashed: τ", size="9pt")
        self.setMenuEnabled(False)
        self.bars: pg.BarGraphItem | None = None
        self.held = pg.ScatterPlotItem(symbol="x", size=7, pen=pg.mkPen("#d62728"))
        self.addItem(self.held)
        self.tau = pg.InfiniteLine(angle=0, pen=pg.mkPen("k", style=QtCore.Qt.PenStyle.DashLine))
        self.addItem(self.tau)
        self.chosen = pg.ScatterPlotItem(symbol="t", size=12, brush=pg.mkBrush("#000"))
        self.addItem(self.chosen)
        self.fit_px = np.zeros(0)
        self.scene().sigMouseClicked.connect(self._clicked)

    def show_errors(self, fit_px: np.ndarray, heldout_px: np.ndarray, group: np.ndarray,
                    *, tau_px: float) -> None:
        if self.bars is not None:
            self.removeItem(self.bars)
        self.fit_px = np.nan_to_num(fit_px)
        x = np.arange(len(fit_px))
        brushes = [pg.mkBrush(POSE_COLOURS[int(g) % len(POSE_COLOURS)]) for g in group]
        self.bars = pg.BarGraphItem(x=x, height=self.fit_px, width=0.8, brushes=brushes,
                                    pen=pg.mkPen(None))
        self.addItem(self.bars)
        ok = np.isfinite(heldout_px)
        self.held.setData(x[ok], heldout_px[ok])
        self.tau.setPos(tau_px)
        self.chosen.setData([], [])

    def mark(self, i: int | None) -> None:
        if i is None or not 0 <= i < len(self.fit_px):
            self.chosen.setData([], [])
        else:
            self.chosen.setData([i], [self.fit_px[i]])

    def _clicked(self, ev: object) -> None:
        pos = self.plotItem.vb.mapSceneToView(ev.scenePos())  # type: ignore[attr-defined]
        i = round(pos.x())
        if 0 <= i < len(self.fit_px):
            self.pair_clicked.emit(i)


class CalibrationPage(QtWidgets.QWidget):
    """See the module docstring. State: ``poses`` (loaded), ``selection`` (what the user chose),
    ``solved`` (the last solve, None before one or after a change not yet solved)."""

    def __init__(self, window: MainWindow, *, folder: Path | None = None,
                 k_json: Path | None = None) -> None:
        super().__init__()
        self.window_ = window
        self.bridge = window.bridge
        self.poses: list[cm.PoseView | None] = []
        self.selection = cm.Selection()
        self.solved: cm.Solved | None = None
        self.chosen_pair: int | None = None  # index into solved.refs
        self.pending_pixel: tuple[float, float] | None = None
        self.error = ""
        self._generation = 0
        self._solving = False
        self._dirty = False
        self._build(folder)
        if k_json is not None:
            self.k_json.setText(str(k_json))
        self.bridge.other.connect(self._event)

    # ------------------------------------------------------------------ layout
    def _build(self, folder: Path | None) -> None:
        self.folder = QtWidgets.QLineEdit(str(folder or Path.cwd()))
        self.folder.setObjectName("calib_folder")
        browse = QtWidgets.QPushButton("Browse…")
        browse.clicked.connect(self._browse)
        self.load_btn = QtWidgets.QPushButton("Load boards")
        self.load_btn.setObjectName("calib_load")
        self.k_json = QtWidgets.QLineEdit("")
        self.k_json.setObjectName("calib_k")
        self.k_json.setPlaceholderText("K.json (optional: intrinsics from chessboard views)")
        self.pose_list = QtWidgets.QListWidget()
        self.pose_list.setObjectName("calib_poses")
        self.pose_list.setMinimumWidth(300)
        self.pose_list.setWordWrap(True)  # a row too long for the list wraps, never cuts off
        self.pose_list.setHorizontalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.drop_btn = QtWidgets.QPushButton("Drop pair")
        self.drop_btn.setObjectName("calib_drop_pair")
        self.restore_btn = QtWidgets.QPushButton("Restore pairs")
        self.restore_btn.setObjectName("calib_restore")
        self.add_btn = QtWidgets.QPushButton("Add pair…")
        self.add_btn.setObjectName("calib_add_pair")
        self.add_btn.setCheckable(True)
        self.add_btn.setToolTip("click a pixel on S0, then the same point on the panorama")
        self.out = QtWidgets.QLineEdit("")
        self.out.setObjectName("calib_out")
        self.out.setPlaceholderText("CALIB.json to write (with .png and the exports beside it)")
        self.replace = QtWidgets.QCheckBox("Replace existing")
        self.replace.setObjectName("calib_replace")
        self.save_btn = QtWidgets.QPushButton("Save")
        self.save_btn.setObjectName("calib_save")
        self.status = QtWidgets.QLabel("pick a folder of board sessions and Load")
        self.status.setObjectName("calib_status")
        self.status.setWordWrap(True)
        self.image = ImagePanel()
        self.image.setObjectName("calib_image")
        self.image_corners = _marks(self.image, symbol="o", colour="#00d000", size=9)
        self.image_projected = _marks(self.image, symbol="x", colour="#ff2020", size=9)
        self.image_pick = _marks(self.image, symbol="+", colour="#ffff00", size=16)
        self.pano = ImagePanel(cmap="viridis")
        self.pano.setObjectName("calib_panorama")
        self.pano_corners = _marks(self.pano, symbol="o", colour="#ff2020", size=4)
        self.cloud = CloudView()  # software-rendered: draws on every platform, offscreen too
        self.bars = ResidualBars()
        self._arrange(browse)
        self.load_btn.clicked.connect(self.load)
        self.pose_list.itemChanged.connect(self._pose_ticked)
        self.pose_list.currentRowChanged.connect(self.show_pose)
        self.drop_btn.clicked.connect(self.drop_chosen_pair)
        self.restore_btn.clicked.connect(self.restore_pairs)
        self.save_btn.clicked.connect(self.save)
        self.bars.pair_clicked.connect(self.choose_pair)
        self.image.scene().sigMouseClicked.connect(self._image_clicked)
        self.pano.scene().sigMouseClicked.connect(self._pano_clicked)
        self._enable()

    def _arrange(self, browse: QtWidgets.QPushButton) -> None:
        top = QtWidgets.QHBoxLayout()
        top.addWidget(QtWidgets.QLabel("Board sessions"))
        top.addWidget(self.folder, 2)
        top.addWidget(browse)
        top.addWidget(self.k_json, 1)
        top.addWidget(self.load_btn)
        left = QtWidgets.QVBoxLayout()
        left.addWidget(QtWidgets.QLabel("Poses (untick to leave one out)"))
        left.addWidget(self.pose_list, 1)
        for b in (self.drop_btn, self.restore_btn, self.add_btn):
            left.addWidget(b)
        views = QtWidgets.QGridLayout()
        views.addWidget(self.image, 0, 0)
        views.addWidget(self.cloud, 0, 1)
        views.addWidget(self.pano, 1, 0, 1, 2)
        views.setRowStretch(0, 3)
        views.setRowStretch(1, 1)
        views.setColumnStretch(0, 3)
        views.setColumnStretch(1, 2)
        middle = QtWidgets.QHBoxLayout()
        middle.addLayout(left, 1)
        middle.addLayout(views, 4)
        save = QtWidgets.QHBoxLayout()
        save.addWidget(self.out, 1)
        save.addWidget(self.replace)
        save.addWidget(self.save_btn)
        col = QtWidgets.QVBoxLayout(self)
        col.addLayout(top)
        col.addLayout(middle, 3)
        col.addWidget(self.bars, 2)
        col.addWidget(self.status)
        col.addLayout(save)

    def _enable(self) -> None:
        solved = self.solved is not None
        self.drop_btn.setEnabled(solved and self.chosen_pair is not None)
        self.restore_btn.setEnabled(bool(self.selection.dropped_pairs or self.selection.manual))
        self.save_btn.setEnabled(solved and not self._dirty)
        self.add_btn.setEnabled(any(p is not None and p.ok for p in self.poses))

    def _browse(self) -> None:
        d = QtWidgets.QFileDialog.getExistingDirectory(self, "Board sessions", self.folder.text())
        if d:
            self.folder.setText(d)

    # ------------------------------------------------------------------ loading
    def camera(self) -> Camera | None:
        """The K.json given, read (``ValueError`` naming it when bad), or None."""
        from app.io_calib import read_camera_json

        text = self.k_json.text().strip()
        return read_camera_json(text) if text else None

    @QtCore.Slot()
    def load(self) -> None:
        """List the folder's sessions and find the board in each, on a job thread."""
        try:
            rows = [r for r in sessions.scan(self.folder.text()) if not r.error]
            camera = self.camera()
        except (OSError, ValueError) as exc:
            self.status.setText(str(exc))
            return
        if not rows:
            self.status.setText(f"{self.folder.text()}: no session folders")
            return
        self._generation += 1
        gen = self._generation
        self.poses = [None] * len(rows)
        self.selection = cm.Selection()
        self.solved, self.chosen_pair, self._dirty = None, None, False
        self.pose_list.blockSignals(True)
        self.pose_list.clear()
        for r in sorted(rows, key=lambda r: r.path.name):
            item = QtWidgets.QListWidgetItem(f"{r.path.name}: reading …")
            item.setData(QtCore.Qt.ItemDataRole.UserRole, str(r.path))
            item.setFlags(item.flags() | QtCore.Qt.ItemFlag.ItemIsUserCheckable)
            item.setCheckState(QtCore.Qt.CheckState.Checked)
            self.pose_list.addItem(item)
        self.pose_list.blockSignals(False)
        paths = [Path(self.pose_list.item(i).data(QtCore.Qt.ItemDataRole.UserRole))
                 for i in range(self.pose_list.count())]
        self.status.setText(f"finding the board in {len(paths)} sessions …")
        self.load_btn.setEnabled(False)
        post = self.bridge.post

        def read_all() -> int:
            for i, p in enumerate(paths):
                if gen != self._generation:
                    break  # a newer Load took over
                post(PoseLoaded(gen, i, cm.load_pose(p, camera=camera)))
            return gen

        Job(LOAD, read_all, emit=post).start()
        self._enable()

    def _pose_loaded(self, ev: PoseLoaded) -> None:
        if ev.generation != self._generation:
            return
        self.poses[ev.index] = ev.view
        self._label_pose(ev.index)
        if self.pose_list.currentRow() < 0 and ev.view.ok:
            self.pose_list.setCurrentRow(ev.index)

    def _label_pose(self, i: int) -> None:
        view = self.poses[i]
        item = self.pose_list.item(i)
        if view is None or item is None:
            return
        name = view.session.name
        if isinstance(view.found, cm.BoardMiss):
            item.setText(f"{name}: no board in the {view.found.sensor} ({view.found.why})")
            item.setFlags(item.flags() & ~QtCore.Qt.ItemFlag.ItemIsUserCheckable)
            return
        text = f"{name} · {len(view.found.pairs)} pairs"
        if self.solved is not None and i in self.solved.pose_index:
            e = cm.per_pose_errors(self.solved)[self.solved.pose_index.index(i)]
            # The errors on a line of their own: one line was wider than the list.
            text += (f"\nfit {e['fit_e_avg_px']:.2f} px · held out {e['heldout_e_avg_px']:.2f} px "
                     f"(max {e['heldout_e_max_px']:.2f})")
        elif i in self.selection.dropped_poses:
            text += ", left out"
        item.setText(text)
        item.setToolTip(text)

    # ------------------------------------------------------------------ solving
    def request_solve(self) -> None:
        """Solve the current choice on a job thread; a change while one runs solves again
        when it ends (never two at once, never a wait here)."""
        self._dirty = True
        self._enable()
        self._next_solve()

    def _next_solve(self) -> None:
        if self._solving or not self._dirty or not self.poses or None in self.poses:
            return  # one at a time; and only once every pose has loaded
        try:
            camera = self.camera()
        except ValueError as exc:
            self.status.setText(str(exc))
            return
        views = [p for p in self.poses if p is not None]
        sel = cm.Selection(set(self.selection.dropped_poses), set(self.selection.dropped_pairs),
                           list(self.selection.manual))
        self._solving, self._dirty = True, False
        self.status.setText("solving …")
        Job(SOLVE, lambda: (sel, cm.solve(views, sel, camera=camera)),
            emit=self.bridge.post).start()

    def _solve_done(self, ev: JobDone) -> None:
        self._solving = False
        if not ev.ok:
            self.solved, self.error = None, ev.error
            self.status.setText(f"not solved: {ev.error}")
        else:
            sel, solved = ev.result
            if sel == self.selection:
                self.solved, self.error = solved, ""
                self._describe_solve()
        for i in range(len(self.poses)):
            self._label_pose(i)
        self._next_solve()
        self.show_pose(self.pose_list.currentRow())
        self._enable()

    def _describe_solve(self) -> None:
        assert self.solved is not None
        br = self.solved.run
        m, h = br.run.metrics, br.run.heldout
        assert h is not None
        self.bars.show_errors(br.fit_px, br.heldout_px, np.asarray(self.solved.pose_index)[
            br.group], tau_px=m.tau_px)
        n_manual = sum(r.manual for r in self.solved.refs)
        self.status.setText(
            f"{len(br.poses)} poses, {len(br.group)} pairs ({n_manual} manual), "
            f"method {br.run.calibration.method} — fit: E_avg {m.e_avg_px:.2f} px, E_max "
            f"{m.e_max_px:.2f} px, matching {m.matching_rate:.0%} at {m.tau_px:g} px; held out "
            f"(one pose out): E_avg {h.e_avg_px:.2f} px, E_max {h.e_max_px:.2f} px")

    @QtCore.Slot(object)
    def _event(self, ev: object) -> None:
        if isinstance(ev, PoseLoaded):
            self._pose_loaded(ev)
        elif isinstance(ev, JobDone) and ev.name == LOAD:
            self.load_btn.setEnabled(True)
            if not ev.ok:
                self.status.setText(f"cannot load: {ev.error}")
            elif ev.result == self._generation:
                self.request_solve()
        elif isinstance(ev, JobDone) and ev.name == SOLVE:
            self._solve_done(ev)
        elif isinstance(ev, JobDone) and ev.name == SAVE:
            self.save_btn.setEnabled(True)
            self.status.setText("saved " + ", ".join(str(p) for p in ev.result) if ev.ok
                                else f"not saved: {ev.error}")

    # ------------------------------------------------------------------ choices
    @QtCore.Slot(QtWidgets.QListWidgetItem)
    def _pose_ticked(self, item: QtWidgets.QListWidgetItem) -> None:
        i = self.pose_list.row(item)
        was = i in self.selection.dropped_poses
        out = item.checkState() != QtCore.Qt.CheckState.Checked
        if out != was:
            (self.selection.dropped_poses.add if out else self.selection.dropped_poses.discard)(i)
            self._label_pose(i)
            self.request_solve()

    def set_pose_used(self, i: int, used: bool) -> None:
        self.pose_list.item(i).setCheckState(QtCore.Qt.CheckState.Checked if used
                                             else QtCore.Qt.CheckState.Unchecked)

    @QtCore.Slot(int)
    def choose_pair(self, k: int) -> None:
        """Select pair ``k`` of the last solve: show its pose, mark it."""
        if self.solved is None or not 0 <= k < len(self.solved.refs):
            return
        self.chosen_pair = k
        ref = self.solved.refs[k]
        if self.pose_list.currentRow() != ref.pose:
            self.pose_list.setCurrentRow(ref.pose)
        self.bars.mark(k)
        self.show_pose(ref.pose)
        self._enable()

    @QtCore.Slot()
    def drop_chosen_pair(self) -> None:
        if self.solved is None or self.chosen_pair is None:
            return
        ref = self.solved.refs[self.chosen_pair]
        if ref.manual:
            del self.selection.manual[ref.index]
        else:
            self.selection.dropped_pairs.add((ref.pose, ref.index))
        self.chosen_pair = None
        self.request_solve()

    @QtCore.Slot()
    def restore_pairs(self) -> None:
        self.selection.dropped_pairs.clear()
        self.selection.manual.clear()
        self.chosen_pair = None
        self.request_solve()

    # ------------------------------------------------------------------ manual pairs
    def _image_clicked(self, ev: object) -> None:
        if self.add_btn.isChecked():
            p = self.image.image.mapFromScene(ev.scenePos())  # type: ignore[attr-defined]
            self.pick_pixel(p.x() - 0.5, p.y() - 0.5)

    def _pano_clicked(self, ev: object) -> None:
        if self.add_btn.isChecked():
            p = self.pano.image.mapFromScene(ev.scenePos())  # type: ignore[attr-defined]
            self.pick_panorama(p.x() - 0.5, p.y() - 0.5)

    def pick_pixel(self, u_px: float, v_px: float) -> None:
        """The image half of a manual pair, on the pose shown."""
        self.pending_pixel = (float(u_px), float(v_px))
        self.image_pick.setData(*_at_centres(np.array([self.pending_pixel])).T)
        self.status.setText(f"pixel ({u_px:.1f}, {v_px:.1f}) picked: now click the same point "
                            "on the panorama")

    def pick_panorama(self, u_px: float, v_px: float) -> None:
        """The LiDAR half: the slot drawn nearest (u, v) on the panorama of the pose shown."""
        i = self.pose_list.currentRow()
        view = self.poses[i] if 0 <= i < len(self.poses) else None
        if self.pending_pixel is None or view is None or not view.ok:
            self.status.setText("click a pixel on S0 first")
            return
        slot = view.slot_at(u_px, v_px)
        pair = None if slot is None else cm.manual_pair(view, i, self.pending_pixel, slot)
        if pair is None:
            self.status.setText(f"no LiDAR return at panorama ({u_px:.0f}, {v_px:.0f}): "
                                "pick a lit pixel")
            return
        self.selection.manual.append(pair)
        self.pending_pixel = None
        self.image_pick.setData([], [])
        self.add_btn.setChecked(False)
        self.request_solve()

    # ------------------------------------------------------------------ display
    @QtCore.Slot(int)
    def show_pose(self, i: int) -> None:
        view = self.poses[i] if 0 <= i < len(self.poses) else None
        if view is None:
            return
        self.image.show_image(view.s0, levels=view.s0_levels)
        self.pano.show_image(view.panorama, levels=(0, 255))
        uv = view.found.pairs.uv_px if isinstance(view.found, cm.PosePairs) else np.zeros((0, 2))
        self.image_corners.setData(*_at_centres(uv).T)
        pano_uv = view.pano_corners_px
        self.pano_corners.setData(*_at_centres(pano_uv[np.isfinite(pano_uv).all(1)]).T)
        self.image_projected.setData(*_at_centres(self.projected(i)).T)
        if isinstance(self.cloud, CloudView):
            self._show_cloud(view)

    def projected(self, i: int) -> np.ndarray:
        """(N, 2) pixels where the last solve puts pose ``i``'s LiDAR corners (empty: none)."""
        view = self.poses[i] if 0 <= i < len(self.poses) else None
        if self.solved is None or view is None or not isinstance(view.found, cm.PosePairs):
            return np.zeros((0, 2))
        return np.asarray(self.solved.run.run.calibration.project(view.found.pairs.xyz_m))

    def _show_cloud(self, view: cm.PoseView) -> None:
        assert isinstance(self.cloud, CloudView)
        self.cloud.set_cloud(view.cloud.xyz_m, values=view.cloud.intensity, cmap="viridis")
        corners = (view.found.pairs.xyz_m if isinstance(view.found, cm.PosePairs)
                   else np.zeros((0, 3)))
        # Markers, not a point layer: a point layer draws at the cloud's 1-2 px, lost among
        # the board's own returns; and the view turns to the board, where they stand apart.
        self.cloud.set_markers("corners", corners, colour=CORNER_RGBA, size_px=CORNER_MARK_PX)
        if len(corners):
            self.cloud.set_camera(framing(self.cloud.camera, corners))

    # ------------------------------------------------------------------ saving
    @QtCore.Slot()
    def save(self) -> None:
        """CALIB.json, its figure and the exports, written by a job (refused when one exists
        and Replace is not ticked)."""
        if self.solved is None:
            self.status.setText("nothing solved yet")
            return
        text = self.out.text().strip()
        if not text:
            self.status.setText("give the CALIB.json to write")
            return
        first = next(p for p in self.poses if p is not None)
        h, w = first.s0.shape
        try:
            camera = self.camera()
        except ValueError as exc:
            self.status.setText(str(exc))
            return
        self.save_btn.setEnabled(False)
        self.status.setText(f"saving {text} …")
        solved, overwrite = self.solved, self.replace.isChecked()
        Job(SAVE, lambda: cm.save(solved, Path(text), size=(w, h), camera=camera,
                                  overwrite=overwrite), emit=self.bridge.post).start()
