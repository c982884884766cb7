"""Views the pages share: the polarizer dial, a 2D image view and the 3D cloud view.

pyqtgraph in row-major order, images set in place with fixed levels (no autoscale per frame).
The 3D view is pyqtgraph.opengl's ``GLScatterPlotItem`` (one VBO, one ``glDrawArrays``); it needs
an OpenGL context, which the ``offscreen`` platform cannot give (host-stack.md §5.1), so there
:func:`make_cloud_view` returns a placeholder saying so. While the camera turns, the view draws a
decimated copy of a large cloud (``max_points_moving``) and the whole cloud once it is still, so
rotating stays fluid on a software renderer.
"""

from __future__ import annotations

import math

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtGui, QtWidgets

pg.setConfigOptions(imageAxisOrder="row-major", antialias=False)

MOVING_POINTS = 60_000  # drawn while the view turns (≥ 50 k at ≥ 30 fps on llvmpipe, bench_gui)
STILL_POINTS = 500_000  # drawn once still: one llvmpipe paint ~0.2–0.3 s (host-stack.md §5.2)
STILL_AFTER_MS = 250


class AngleDial(QtWidgets.QWidget):
    """A dial with the target angle (dashed) and the reported angle (solid), degrees, 0° up,
    clockwise as the polarizer's mechanical angle grows."""

    def __init__(self, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.setObjectName("angle_dial")
        self.setMinimumSize(140, 140)
        self.reported_deg: float | None = None
        self.target_deg: float | None = None
        self.moving = False

    def set_angles(self, *, reported_deg: float | None, target_deg: float | None,
                   moving: bool) -> None:
        self.reported_deg, self.target_deg, self.moving = reported_deg, target_deg, moving
        self.update()

    def paintEvent(self, event: QtGui.QPaintEvent) -> None:  # noqa: N802 (Qt's name)
        p = QtGui.QPainter(self)
        p.setRenderHint(QtGui.QPainter.RenderHint.Antialiasing)
        side = min(self.width(), self.height()) - 12
        c = QtCore.QPointF(self.width() / 2, self.height() / 2)
        r = side / 2
        p.setPen(QtGui.QPen(QtGui.QColor("#555"), 2))
        p.drawEllipse(c, r, r)
        for k in range(0, 360, 45):
            a = math.radians(k)
            p.drawLine(c + QtCore.QPointF(0.88 * r * math.sin(a), -0.88 * r * math.cos(a)),
                       c + QtCore.QPointF(r * math.sin(a), -r * math.cos(a)))
        for deg, pen in ((self.target_deg, QtGui.QPen(QtGui.QColor("#e0a000"), 3,
                                                      QtCore.Qt.PenStyle.DashLine)),
                         (self.reported_deg, QtGui.QPen(QtGui.QColor("#2060d0"), 4))):
            if deg is None or not math.isfinite(deg):
                continue
            a = math.radians(deg)
            p.setPen(pen)
            p.drawLine(c, c + QtCore.QPointF(0.8 * r * math.sin(a), -0.8 * r * math.cos(a)))
        p.setPen(QtGui.QColor("#222"))
        text = "—" if self.reported_deg is None or not math.isfinite(self.reported_deg) \
            else f"{self.reported_deg:.2f}°"
        p.drawText(self.rect().adjusted(0, int(r * 0.5), 0, 0),
                   QtCore.Qt.AlignmentFlag.AlignCenter, text)
        p.end()


class ImagePanel(pg.GraphicsLayoutWidget):
    """One image, aspect locked, row 0 at the top; ``show`` updates it in place."""

    def __init__(self, parent: QtWidgets.QWidget | None = None, *, cmap: str | None = None):
        super().__init__(parent)
        self.view = self.addViewBox(lockAspect=True, invertY=True)
        self.view.setMenuEnabled(False)
        self.image = pg.ImageItem()
        if cmap is not None:
            self.image.setColorMap(pg.colormap.get(cmap))
        self.view.addItem(self.image)
        self.shown = 0

    def show_image(self, image: np.ndarray, *, levels: tuple[float, float]) -> None:
        self.image.setImage(image, autoLevels=False, levels=levels)
        self.shown += 1


def gl_available() -> bool:
    """Whether the running platform can create OpenGL widgets (xcb/wayland, not offscreen)."""
    app = QtGui.QGuiApplication.instance()
    name = app.platformName() if isinstance(app, QtGui.QGuiApplication) else ""
    return name not in ("offscreen", "minimal", "")


def colours_by(values: np.ndarray, *, cmap: str = "viridis",
               levels: tuple[float, float] | None = None) -> np.ndarray:
    """(N, 4) float32 RGBA in [0, 1] of ``values`` through a colour map (NaN: grey)."""
    v = np.asarray(values, np.float32)
    finite = np.isfinite(v)
    if levels is None:
        lo, hi = (np.percentile(v[finite], [1, 99]) if finite.any() else (0.0, 1.0))
    else:
        lo, hi = levels
    x = np.clip((v - lo) / max(float(hi - lo), 1e-9), 0, 1)
    lut = pg.colormap.get(cmap).getLookupTable(nPts=256, alpha=True).astype(np.float32) / 255
    out = lut[np.nan_to_num(x * 255, nan=0).astype(np.int32)]
    out[~finite] = (0.5, 0.5, 0.5, 1.0)
    return out


class CloudView(QtWidgets.QWidget):
    """A 3D point cloud (pyqtgraph.opengl), decimated while the camera turns.

    ``set_cloud(xyz_m, rgba)`` replaces the cloud: xyz (N, 3) float32 metres in the frame the
    caller chose (the LiDAR's: +Y forward, +Z up), rgba (N, 4) float32 in [0, 1].
    """

    def __init__(self, parent: QtWidgets.QWidget | None = None, *,
                 max_points_moving: int = MOVING_POINTS,
                 max_points_still: int = STILL_POINTS) -> None:
        super().__init__(parent)
        import pyqtgraph.opengl as gl

        self.gl = gl.GLViewWidget()
        self.gl.setObjectName("cloud_gl")
        self.gl.setCameraPosition(distance=12.0, elevation=20.0, azimuth=-90.0)
        self.gl.opts["center"] = pg.Vector(0.0, 6.0, 0.0)
        self.grid = gl.GLGridItem()
        self.grid.setSize(20, 20)
        self.grid.setSpacing(1, 1)
        self.gl.addItem(self.grid)
        self.scatter = gl.GLScatterPlotItem(pos=np.zeros((1, 3), np.float32), size=2.0,
                                            pxMode=True)
        self.scatter.setGLOptions("opaque")  # 'additive' saturates dense clouds to white
        self.gl.addItem(self.scatter)
        self.extra: list[object] = []
        self.max_points_moving = max_points_moving
        self.max_points_still = max_points_still
        self._xyz = np.zeros((0, 3), np.float32)
        self._rgba = np.zeros((0, 4), np.float32)
        self.drawn_points = 0
        self._still = QtCore.QTimer(self)
        self._still.setSingleShot(True)
        self._still.setInterval(STILL_AFTER_MS)
        self._still.timeout.connect(lambda: self._draw(self.max_points_still))
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.gl)
        self.gl.installEventFilter(self)

    def set_cloud(self, xyz_m: np.ndarray, rgba: np.ndarray) -> None:
        self._xyz = np.ascontiguousarray(xyz_m, np.float32)
        self._rgba = np.ascontiguousarray(rgba, np.float32)
        self._draw(self.max_points_still)

    def _draw(self, limit: int) -> None:
        n = len(self._xyz)
        if n > limit:  # evenly spread, exactly ``limit`` of them (a stride would give fewer)
            idx = np.arange(limit, dtype=np.int64) * n // limit
            xyz, rgba = self._xyz[idx], self._rgba[idx]
        else:
            xyz, rgba = self._xyz, self._rgba
        self.scatter.setData(pos=xyz if len(xyz) else np.zeros((1, 3), np.float32),
                             color=rgba if len(rgba) else (0, 0, 0, 0))
        self.drawn_points = len(xyz)

    def moving(self) -> None:
        """The camera is turning: draw the decimated cloud until still again."""
        if len(self._xyz) > self.max_points_moving and self.drawn_points > self.max_points_moving:
            self._draw(self.max_points_moving)
        self._still.start()

    def orbit(self, azim_deg: float, elev_deg: float) -> None:
        self.moving()
        self.gl.orbit(azim_deg, elev_deg)

    def eventFilter(self, obj: QtCore.QObject, ev: QtCore.QEvent) -> bool:  # noqa: N802
        if ev.type() in (QtCore.QEvent.Type.MouseMove, QtCore.QEvent.Type.Wheel):
            self.moving()
        return False

    def add_item(self, item: object) -> None:
        self.gl.addItem(item)
        self.extra.append(item)

    def clear_items(self) -> None:
        for item in self.extra:
            self.gl.removeItem(item)
        self.extra.clear()


def make_cloud_view(parent: QtWidgets.QWidget | None = None) -> QtWidgets.QWidget:
    """A :class:`CloudView`, or a label saying why there is none (no OpenGL on this platform)."""
    if gl_available():
        return CloudView(parent)
    label = QtWidgets.QLabel("3D view: this display has no OpenGL "
                             "(offscreen platform); run on X11/Wayland or under Xvfb")
    label.setObjectName("cloud_placeholder")
    label.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
    label.setWordWrap(True)
    return label
