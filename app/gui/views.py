"""Views the pages share: the polarizer dial, a 2D image view and the 3D cloud view.

pyqtgraph in row-major order, images set in place with fixed levels (no autoscale per frame).
The 3D view (:class:`CloudView`) is a plain widget drawing what :mod:`app.gui.imaging` renders in
software (a numpy z-buffer), not an OpenGL one: a bench or CI machine without a GPU has only
Mesa's llvmpipe, on which 50 k GL points cannot turn at 30 fps (``bench_gui``), and a plain widget
works on every platform, ``offscreen`` included. While the camera turns the view draws a uniform
sample of a large cloud (``max_points_moving``) on the GUI thread; once still a worker renders
the whole cloud and the GUI thread only shows the image.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtGui, QtWidgets

from app.gui.imaging import Camera, Splat, clip_segments, pack_argb

log = logging.getLogger(__name__)
pg.setConfigOptions(imageAxisOrder="row-major", antialias=False)

SYNC_POINTS = 100_000  # point layers up to this size are made on the GUI thread (≤ ~3 ms)
MOVING_POINTS = 60_000  # drawn while the view turns, on the GUI thread (~2 ms of numpy)
STILL_POINTS = 2_000_000  # drawn once still, on the worker: a 25-frame session's cloud is 1.3 M
SAMPLE_POINTS = 100_000  # kept per layer in random order: the moving frames' source
STILL_AFTER_MS = 250
MAX_FPS = 40  # paints a turning view asks for: more would only take the GUI thread from others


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
    lo, hi = levels if levels is not None else value_levels(v)
    x = np.clip((v - lo) / max(float(hi - lo), 1e-9), 0, 1)
    lut = pg.colormap.get(cmap).getLookupTable(nPts=256, alpha=True).astype(np.float32) / 255
    out = lut[np.nan_to_num(x * 255, nan=0).astype(np.int32)]
    out[~np.isfinite(v)] = (0.5, 0.5, 0.5, 1.0)
    return out


def value_levels(values: np.ndarray) -> tuple[float, float]:
    """The 1st and 99th percentiles of the finite values (of ≤ 100 k evenly spread ones: as
    good for levels, and 10× cheaper on a 1.3 M-point cloud); (0, 1) when none is finite."""
    v = np.asarray(values)
    sample = v[:: max(1, len(v) // 100_000)]
    sample = sample[np.isfinite(sample)]
    if not len(sample):
        return 0.0, 1.0
    lo, hi = (float(x) for x in np.percentile(sample, [1, 99]))
    return lo, hi


@functools.cache
def _lut_argb(cmap: str) -> np.ndarray:
    """(257,) uint32 opaque ARGB: the colour map's 256 steps, then grey (for NaN)."""
    rgba = pg.colormap.get(cmap).getLookupTable(nPts=256, alpha=True)
    return np.concatenate([pack_argb(np.asarray(rgba, np.uint8)),
                           pack_argb(np.array([[128, 128, 128]], np.uint8))])


def _map_values(values: np.ndarray, lut: np.ndarray,
                levels: tuple[float, float] | None) -> np.ndarray:
    """(N,) uint32 ARGB of values through a :func:`_lut_argb` table; ``colours_by``'s rule."""
    v = np.asarray(values, np.float32)
    lo, hi = levels if levels is not None else value_levels(v)
    x = (v - np.float32(lo)) * np.float32(255.0 / max(float(hi - lo), 1e-9))
    np.clip(x, 0, 255, out=x)
    idx = np.nan_to_num(x, nan=256).astype(np.int32)
    return lut[idx]


class _Points:
    """A point layer: the whole set with packed colours, and (over ``MOVING_POINTS``) a
    random-order sample whose every prefix is a uniform sample (what a turning view draws).
    Immutable once made."""

    def __init__(self, xyz_m: np.ndarray, argb: np.ndarray, *, size_px: int, seed: int) -> None:
        self.xyz, self.argb, self.size_px = xyz_m, argb, size_px
        n = len(xyz_m)
        if n <= MOVING_POINTS:  # a live frame: drawn whole, or strided when layers add up
            self.sample_xyz, self.sample_argb = xyz_m, argb
            return
        rng = np.random.default_rng(seed)
        idx = rng.choice(n, min(n, SAMPLE_POINTS), replace=False)
        self.sample_xyz, self.sample_argb = xyz_m[idx], argb[idx]

    def __len__(self) -> int:
        return len(self.xyz)

    def sample(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """About ``k`` points spread uniformly over the set (all when ``k`` ≥ its size)."""
        if k >= len(self):
            return self.xyz, self.argb
        if self.sample_xyz is self.xyz:  # not shuffled: every step-th, a view, no copy
            step = -(-len(self) // k)
            return self.xyz[::step], self.argb[::step]
        return self.sample_xyz[:k], self.sample_argb[:k]

    def full(self, limit: int) -> tuple[np.ndarray, np.ndarray]:
        """At most ``limit`` points spread evenly over the set, with colours."""
        if len(self) <= limit:
            return self.xyz, self.argb
        idx = np.arange(limit, dtype=np.int64) * len(self) // limit
        return self.xyz[idx], self.argb[idx]


@dataclass(frozen=True)
class _PointsIn:
    """What ``set_points`` was given, checked; made into :class:`_Points` (on the worker when
    large: colouring and sampling 1.3 M points take ~50 ms of CPU)."""

    xyz_m: np.ndarray
    rgba: np.ndarray | None
    values: np.ndarray | None
    lut: np.ndarray | None  # (256,) uint32 ARGB of the colour map
    levels: tuple[float, float] | None
    size_px: int
    seed: int

    def make(self) -> _Points:
        if self.values is not None:
            assert self.lut is not None
            argb = _map_values(self.values, self.lut, self.levels)
        else:
            assert self.rgba is not None
            argb = pack_argb(self.rgba) if len(self.rgba) else np.zeros(0, np.uint32)
        return _Points(self.xyz_m, argb, size_px=self.size_px, seed=self.seed)


@dataclass(frozen=True)
class _Lines:
    seg_m: np.ndarray  # (M, 2, 3) float64
    pen: QtGui.QPen
    behind: bool  # drawn under the points (the grid) rather than over them


@dataclass(frozen=True)
class _Polygon:
    xyz_m: np.ndarray  # (K, 3) float64
    pen: QtGui.QPen
    brush: QtGui.QBrush


@dataclass(frozen=True)
class _Markers:
    xyz_m: np.ndarray  # (N, 3) float64, a few (picked pairs, corners): drawn one by one
    pen: QtGui.QPen


@dataclass(frozen=True)
class _Label:
    xyz_m: np.ndarray  # (3,) float64
    text: str
    colour: QtGui.QColor


class _Worker:
    """One thread for the view's heavy work: jobs by key, a newer job replacing one of the same
    key not yet started, run oldest first; ``deliver((key, token, result))`` gets each result (a
    Qt signal's emit: queued to the GUI thread). numpy releases the GIL in the projection, the
    z-buffer and the gathers, so the GUI and the LiDAR receiver keep running meanwhile."""

    def __init__(self, deliver: Callable[[object], None]) -> None:
        self._deliver = deliver
        self._cv = threading.Condition()
        self._jobs: dict[str, tuple[int, Callable[[], object]]] = {}
        self._closed = False
        self._thread: threading.Thread | None = None

    def submit(self, key: str, token: int, fn: Callable[[], object]) -> None:
        with self._cv:
            self._jobs.pop(key, None)
            self._jobs[key] = (token, fn)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="gui 3d view",
                                                daemon=True)
                self._thread.start()
            self._cv.notify()

    def cancel(self, key: str) -> None:
        with self._cv:
            self._jobs.pop(key, None)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._jobs.clear()
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._jobs and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                key = next(iter(self._jobs))
                token, fn = self._jobs.pop(key)
            try:
                result = fn()
            except Exception:  # a bad layer must not end the view's thread
                log.exception("3D view: %s failed", key)
                continue
            try:
                self._deliver((key, token, result))
            except RuntimeError:  # the view is gone
                return


def _render(camera: Camera, width_px: int, height_px: int,
            sets: list[tuple[_Points, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, int]:
    """The image of the point sets [(layer, xyz, argb)] for a view ``width_px`` × ``height_px``
    and the points sent. Points of 2 px are pixels of an image half the size, shown doubled: a
    quarter of the z-buffer to clear, and no pass to grow the points."""
    scale = max((pts.size_px for pts, _, _ in sets), default=1)
    splat = Splat(width_px=max(1, width_px // scale), height_px=max(1, height_px // scale))
    for _, xyz, argb in sets:
        splat.add(camera, xyz, argb)
    return splat.image(), sum(len(xyz) for _, xyz, _ in sets)


class CloudView(QtWidgets.QWidget):
    """A 3D view of point clouds with line, polygon and label layers, rendered in software.

    ``set_cloud(xyz_m, rgba)`` replaces the cloud: xyz (N, 3) float32 metres in the frame the
    caller chose (the LiDAR's: +Y forward, +Z up), rgba (N, 4) float32 in [0, 1] (or uint8).
    More layers by name: :meth:`set_points`, :meth:`set_lines`, :meth:`set_polygon`,
    :meth:`set_label`; :meth:`show_layer`, :meth:`hide_layer`, :meth:`remove_layer`. The cloud
    is the layer ``"cloud"``, the ground grid ``"grid"``.

    While the camera turns (mouse: left drag orbits, right or middle drag pans, the wheel
    zooms; :meth:`orbit`) each paint draws a uniform sample of at most ``max_points_moving``
    points on the GUI thread; ``STILL_AFTER_MS`` after the last move a worker renders up to
    ``max_points_still`` of them and the paint only shows that image. Lines, polygons and labels
    are drawn over the points by QPainter.
    """

    rendered = QtCore.Signal(object)

    def __init__(self, parent: QtWidgets.QWidget | None = None, *,
                 max_points_moving: int = MOVING_POINTS,
                 max_points_still: int = STILL_POINTS) -> None:
        super().__init__(parent)
        self.setObjectName("cloud_view")
        self.setMinimumSize(160, 120)
        self.setAttribute(QtCore.Qt.WidgetAttribute.WA_OpaquePaintEvent)
        self.setFocusPolicy(QtCore.Qt.FocusPolicy.StrongFocus)
        if not 1 <= max_points_moving <= SAMPLE_POINTS:
            raise ValueError(f"max_points_moving: {max_points_moving!r}; 1..{SAMPLE_POINTS}")
        if max_points_still < 1:
            raise ValueError(f"max_points_still: {max_points_still!r}; must be ≥ 1")
        self.max_points_moving = max_points_moving
        self.max_points_still = max_points_still
        self.camera = Camera()
        self.background = QtGui.QColor("black")
        self._seed = 0
        self._version: dict[str, int] = {}  # set_points calls per layer, to drop stale work
        self._layers: dict[str, _Points | _Lines | _Polygon | _Markers | _Label] = {}
        self._items = 0  # layers made by add_item
        self._hidden: set[str] = set()
        self._gen = 0
        self._still_img: tuple[int, np.ndarray, int] | None = None  # (gen, image, drawn)
        self._submitted = -1
        self.drawn_points = 0
        self.last_paint_s = 0.0
        self.last_still_s = 0.0
        self.paints = 0
        self._idle = QtCore.QTimer(self)
        self._idle.setSingleShot(True)
        self._idle.setInterval(STILL_AFTER_MS)
        self._idle.timeout.connect(self._went_still)
        self._pace = QtCore.QTimer(self)
        self._pace.setSingleShot(True)
        self._pace.timeout.connect(self.update)
        self._last_paint_t = 0.0
        self._worker = _Worker(self.rendered.emit)
        self.rendered.connect(self._take)
        self._drag: tuple[QtCore.QPointF, QtCore.Qt.MouseButton] | None = None
        self.set_lines("grid", grid_segments(half_m=10.0, spacing_m=1.0),
                       colour=(0.45, 0.45, 0.45, 1.0), width_px=1, behind=True)
        self.set_cloud(np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32))

    # ---------------------------------------------------------------- layers
    def set_cloud(self, xyz_m: np.ndarray, rgba: np.ndarray | None = None, *,
                  values: np.ndarray | None = None, cmap: str = "viridis",
                  levels: tuple[float, float] | None = None) -> None:
        """Replace the cloud (the ``"cloud"`` layer, points of 2 px); see :meth:`set_points`."""
        self.set_points("cloud", xyz_m, rgba, values=values, cmap=cmap, levels=levels)

    def set_points(self, name: str, xyz_m: np.ndarray, rgba: np.ndarray | None = None, *,
                   values: np.ndarray | None = None, cmap: str = "viridis",
                   levels: tuple[float, float] | None = None, size_px: int = 2) -> None:
        """A point layer: xyz (N, 3) metres, coloured by ``rgba`` ((N, 4) or (N, 3), float in
        [0, 1] or uint8) or by ``values`` (N,) through ``cmap`` between ``levels`` (None: the
        1st and 99th percentiles; NaN grey), as :func:`colours_by` would. ``size_px`` 1 or 2
        (the largest of the visible point layers applies to all).

        A layer over ``SYNC_POINTS`` points is coloured and sampled on the view's worker: the
        layer of that name shown before stays until it is ready (~0.1 s for 1.3 M points).
        """
        xyz = np.ascontiguousarray(xyz_m, np.float32)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"xyz_m: shape {xyz.shape}; need (N, 3)")
        if (rgba is None) == (values is None):
            raise ValueError("set_points: give rgba or values, not both or neither")
        given = np.asarray(rgba if rgba is not None else values)
        if len(given) != len(xyz):
            raise ValueError(f"{'rgba' if rgba is not None else 'values'}: {len(given)} for "
                             f"{len(xyz)} points")
        if size_px not in (1, 2):
            raise ValueError(f"size_px: {size_px!r}; 1 or 2")
        if values is not None and levels is not None and not levels[1] > levels[0]:
            raise ValueError(f"levels: {levels!r}; need low < high")
        spec = _PointsIn(xyz, given if rgba is not None else None,
                         given if values is not None else None,
                         _lut_argb(cmap) if values is not None else None, levels, size_px,
                         self._seed)
        self._seed += 1
        self._version[name] = version = self._version.get(name, 0) + 1
        if len(xyz) <= SYNC_POINTS:
            self._worker.cancel(f"layer {name}")
            self._set(name, spec.make())
        else:
            self._worker.submit(f"layer {name}", version, spec.make)

    def set_lines(self, name: str, segments_m: np.ndarray, *,
                  colour: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0),
                  width_px: float = 2.0, behind: bool = False) -> None:
        """A line layer: (M, 2, 3) segments in metres (a polyline ``p``: ``polyline(p)``),
        drawn over the points (``behind``: under them, as the grid)."""
        seg = np.asarray(segments_m, np.float64)
        if seg.size and (seg.ndim != 3 or seg.shape[1:] != (2, 3)):
            raise ValueError(f"segments_m: shape {seg.shape}; need (M, 2, 3)")
        pen = QtGui.QPen(_qcolour(colour), width_px)
        pen.setCosmetic(True)
        self._set(name, _Lines(seg.reshape(-1, 2, 3), pen, behind))

    def set_polygon(self, name: str, vertices_m: np.ndarray, *,
                    colour: tuple[float, float, float, float] = (0.3, 0.7, 1.0, 1.0),
                    fill_alpha: float = 0.25, width_px: float = 2.0) -> None:
        """A planar polygon (K, 3) metres, outlined in ``colour`` and filled with it at
        ``fill_alpha`` (the glass pane, a target's face)."""
        xyz = np.asarray(vertices_m, np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) < 3:
            raise ValueError(f"vertices_m: shape {xyz.shape}; need (K ≥ 3, 3)")
        if not 0.0 <= fill_alpha <= 1.0:
            raise ValueError(f"fill_alpha: {fill_alpha!r}; must be in [0, 1]")
        fill = _qcolour(colour)
        fill.setAlphaF(fill_alpha)
        pen = QtGui.QPen(_qcolour(colour), width_px)
        pen.setCosmetic(True)
        self._set(name, _Polygon(xyz, pen, QtGui.QBrush(fill)))

    def set_markers(self, name: str, xyz_m: np.ndarray, *,
                    colour: tuple[float, float, float, float] = (1.0, 0.1, 0.1, 1.0),
                    size_px: float = 8.0) -> None:
        """Round markers of ``size_px`` over the points at (N, 3) metres (a few thousand at
        most: picked pairs, board corners)."""
        xyz = np.asarray(xyz_m, np.float64).reshape(-1, 3)
        if not size_px > 0:
            raise ValueError(f"size_px: {size_px!r}; must be > 0")
        pen = QtGui.QPen(_qcolour(colour), size_px)
        pen.setCapStyle(QtCore.Qt.PenCapStyle.RoundCap)
        self._set(name, _Markers(xyz, pen))

    def set_label(self, name: str, xyz_m: np.ndarray, text: str, *,
                  colour: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)) -> None:
        """Text anchored at a 3D point (a target's range ± σ)."""
        xyz = np.asarray(xyz_m, np.float64).reshape(-1)
        if xyz.shape != (3,):
            raise ValueError(f"xyz_m: shape {xyz.shape}; need (3,)")
        self._set(name, _Label(xyz, str(text), _qcolour(colour)))

    def show_layer(self, name: str, visible: bool = True) -> None:
        self._layer(name)
        if visible == (name in self._hidden):
            (self._hidden.discard if visible else self._hidden.add)(name)
            self._changed()

    def hide_layer(self, name: str) -> None:
        self.show_layer(name, False)

    def remove_layer(self, name: str) -> None:
        self._layer(name)
        del self._layers[name]
        self._version[name] = self._version.get(name, 0) + 1  # drop work still under way
        self._worker.cancel(f"layer {name}")
        self._hidden.discard(name)
        self._changed()

    def points_in(self, name: str) -> int:
        """Points of the layer ``name`` as shown now, markers included (0: none, or still
        being made)."""
        layer = self._layers.get(name)
        if isinstance(layer, _Markers):
            return len(layer.xyz_m)
        return len(layer) if isinstance(layer, _Points) else 0

    def layer_names(self) -> list[str]:
        return list(self._layers)

    def is_shown(self, name: str) -> bool:
        self._layer(name)
        return name not in self._hidden

    def _layer(self, name: str) -> object:
        if name not in self._layers:
            raise ValueError(f"layer: {name!r}; have {', '.join(self._layers) or 'none'}")
        return self._layers[name]

    def add_item(self, item: object) -> str:
        """A pyqtgraph.opengl ``GLLinePlotItem``, ``GLScatterPlotItem`` or ``GLTextItem`` as a
        layer of its own (the name returned; :meth:`clear_items` removes them all). The named
        ``set_*`` layers are the way forward; this reads the item's data once."""
        name = f"item {self._items}"
        self._items += 1
        kind = type(item).__name__
        pos = np.asarray(getattr(item, "pos", None), np.float64)
        if kind == "GLLinePlotItem":
            pos = pos.reshape(-1, 3)
            seg = pos.reshape(-1, 2, 3) if getattr(item, "mode", "") == "lines" \
                else polyline(pos)
            self.set_lines(name, seg, colour=_item_colour(getattr(item, "color", None)),
                           width_px=float(getattr(item, "width", 1.0)))
        elif kind == "GLScatterPlotItem":
            size = np.asarray(getattr(item, "size", 2.0), float)
            self.set_markers(name, pos, colour=_item_colour(getattr(item, "color", None)),
                             size_px=float(size.max()) if size.size else 2.0)
        elif kind == "GLTextItem":
            self.set_label(name, pos, str(getattr(item, "text", "")),
                           colour=_item_colour(getattr(item, "color", None)))
        else:
            raise ValueError(f"item: a {kind}; the 3D view takes GLLinePlotItem, "
                             "GLScatterPlotItem and GLTextItem (or its set_* layers)")
        return name

    def clear_items(self) -> None:
        """Remove every layer :meth:`add_item` made."""
        for name in [k for k in self._layers if k.startswith("item ")]:
            self.remove_layer(name)

    def _set(self, name: str, layer: _Points | _Lines | _Polygon | _Markers | _Label) -> None:
        self._layers[name] = layer
        self._changed()

    def _points(self) -> list[_Points]:
        return [v for k, v in self._layers.items()
                if isinstance(v, _Points) and k not in self._hidden and len(v)]

    # ---------------------------------------------------------------- camera
    def set_camera(self, camera: Camera) -> None:
        self.camera = camera
        self.moving()

    def orbit(self, azim_deg: float, elev_deg: float) -> None:
        """Turn the camera (degrees, as ``GLViewWidget.orbit``); draws decimated until still."""
        self.set_camera(self.camera.orbit(azim_deg, elev_deg))

    def moving(self) -> None:
        """The camera moved: sample until ``STILL_AFTER_MS`` without a move."""
        self._idle.start()
        self._changed()

    def is_moving(self) -> bool:
        return self._idle.isActive()

    def _changed(self) -> None:
        self._gen += 1
        self._worker.cancel("still")
        if not self._idle.isActive():
            self._went_still()
        wait_s = self._last_paint_t + 1.0 / MAX_FPS - time.perf_counter()
        if wait_s <= 0:
            self.update()
        elif not self._pace.isActive():
            self._pace.start(math.ceil(1000 * wait_s))

    def _went_still(self) -> None:
        """Still: have the worker render every point if a paint's sample leaves some out."""
        pts = self._points()
        total = sum(len(p) for p in pts)
        if total <= self.max_points_moving or self._submitted == self._gen:
            return
        self._submitted = self._gen
        limits = tuple(len(p) if total <= self.max_points_still else
                       max(1, self.max_points_still * len(p) // total) for p in pts)
        camera, w, h = self.camera, max(1, self.width()), max(1, self.height())

        def render() -> tuple[np.ndarray, int, float]:
            t0 = time.perf_counter()
            sets = [(p, *p.full(k)) for p, k in zip(pts, limits, strict=True)]
            img, drawn = _render(camera, w, h, sets)
            return img, drawn, time.perf_counter() - t0

        self._worker.submit("still", self._gen, render)

    @QtCore.Slot(object)
    def _take(self, result: tuple[str, int, object]) -> None:
        """A worker's result, on the GUI thread: a layer made, or the still image."""
        key, token, value = result
        if key == "still":
            img, drawn, seconds = cast(tuple[np.ndarray, int, float], value)
            self.last_still_s = seconds
            if token == self._gen:
                self._still_img = (token, img, drawn)
                self.update()
            return
        name = key.removeprefix("layer ")
        if self._version.get(name) == token:
            assert isinstance(value, _Points)
            self._set(name, value)

    # ---------------------------------------------------------------- painting
    def _frame(self) -> np.ndarray:
        """The points' image for now: the worker's if it is of this state, else a sample."""
        if self._still_img is not None and self._still_img[0] == self._gen:
            self.drawn_points = self._still_img[2]
            return self._still_img[1]
        pts = self._points()
        total = sum(len(p) for p in pts)
        budget = min(total, self.max_points_moving)
        sets = [(p, *p.sample(len(p) if total <= budget else max(1, budget * len(p) // total)))
                for p in pts]
        img, self.drawn_points = _render(self.camera, max(1, self.width()),
                                         max(1, self.height()), sets)
        return img

    def paintEvent(self, event: QtGui.QPaintEvent) -> None:  # noqa: N802 (Qt's name)
        t0 = self._last_paint_t = time.perf_counter()
        self.paints += 1
        img = self._frame()
        h, w = img.shape
        p = QtGui.QPainter(self)
        p.fillRect(self.rect(), self.background)
        overlays = [(k, v) for k, v in self._layers.items()
                    if k not in self._hidden and not isinstance(v, _Points)]
        for _, layer in overlays:
            if isinstance(layer, _Lines) and layer.behind:
                self._draw_lines(p, layer)
        p.drawImage(QtCore.QRectF(0, 0, self.width(), self.height()),  # nearest, when doubled
                    QtGui.QImage(img.data, w, h, 4 * w,
                                 QtGui.QImage.Format.Format_ARGB32_Premultiplied))
        p.setRenderHint(QtGui.QPainter.RenderHint.Antialiasing)
        for _, layer in overlays:
            if isinstance(layer, _Lines) and not layer.behind:
                self._draw_lines(p, layer)
            elif isinstance(layer, _Polygon):
                self._draw_polygon(p, layer)
            elif isinstance(layer, _Markers):
                self._draw_markers(p, layer)
            elif isinstance(layer, _Label):
                self._draw_label(p, layer)
        p.end()
        self.last_paint_s = time.perf_counter() - t0

    def _to_px(self, xyz_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, v, depth = self.camera.project(xyz_m, width_px=self.width(), height_px=self.height())
        return np.column_stack([u, v]).astype(np.float64), depth > self.camera.near_m

    def _draw_lines(self, p: QtGui.QPainter, layer: _Lines) -> None:
        seg = clip_segments(self.camera, layer.seg_m)
        if not len(seg):
            return
        uv, _ = self._to_px(seg.reshape(-1, 3))
        uv = uv.reshape(-1, 4)
        p.setPen(layer.pen)
        p.drawLines([QtCore.QLineF(*row) for row in uv.tolist()])

    def _draw_polygon(self, p: QtGui.QPainter, layer: _Polygon) -> None:
        uv, front = self._to_px(layer.xyz_m)
        if not front.all():  # a pane reaching behind the eye: outline what is in front
            closed = np.stack([layer.xyz_m, np.roll(layer.xyz_m, -1, axis=0)], axis=1)
            self._draw_lines(p, _Lines(closed, layer.pen, False))
            return
        p.setPen(layer.pen)
        p.setBrush(layer.brush)
        p.drawPolygon(QtGui.QPolygonF([QtCore.QPointF(*row) for row in uv.tolist()]))
        p.setBrush(QtCore.Qt.BrushStyle.NoBrush)

    def _draw_markers(self, p: QtGui.QPainter, layer: _Markers) -> None:
        uv, front = self._to_px(layer.xyz_m)
        p.setPen(layer.pen)
        p.drawPoints(QtGui.QPolygonF([QtCore.QPointF(*row) for row in uv[front].tolist()]))

    def _draw_label(self, p: QtGui.QPainter, layer: _Label) -> None:
        uv, front = self._to_px(layer.xyz_m[None])
        if front[0]:
            p.setPen(layer.colour)
            p.drawText(QtCore.QPointF(uv[0, 0] + 6, uv[0, 1] - 6), layer.text)

    # ---------------------------------------------------------------- mouse
    def mousePressEvent(self, ev: QtGui.QMouseEvent) -> None:  # noqa: N802
        self._drag = (ev.position(), ev.button())

    def mouseReleaseEvent(self, ev: QtGui.QMouseEvent) -> None:  # noqa: N802
        self._drag = None

    def mouseMoveEvent(self, ev: QtGui.QMouseEvent) -> None:  # noqa: N802
        if self._drag is None:
            return
        last, button = self._drag
        d = ev.position() - last
        self._drag = (ev.position(), button)
        if button == QtCore.Qt.MouseButton.LeftButton:
            self.set_camera(self.camera.orbit(-d.x(), d.y()))
        else:
            self.set_camera(self.camera.panned(d.x(), d.y(), width_px=max(1, self.width())))

    def wheelEvent(self, ev: QtGui.QWheelEvent) -> None:  # noqa: N802
        self.set_camera(self.camera.zoomed(0.999 ** ev.angleDelta().y()))

    def resizeEvent(self, ev: QtGui.QResizeEvent) -> None:  # noqa: N802
        self._changed()

    def closeEvent(self, ev: QtGui.QCloseEvent) -> None:  # noqa: N802
        self._worker.close()
        super().closeEvent(ev)


def grid_segments(*, half_m: float, spacing_m: float) -> np.ndarray:
    """(M, 2, 3) segments of a square grid on the XY plane, ±``half_m`` metres."""
    ticks = np.arange(-half_m, half_m + spacing_m / 2, spacing_m)
    a = np.array([[[-half_m, t, 0.0], [half_m, t, 0.0]] for t in ticks])
    b = a[:, :, [1, 0, 2]]
    return np.concatenate([a, b])


def polyline(xyz_m: np.ndarray, *, closed: bool = False) -> np.ndarray:
    """(M, 2, 3) segments joining consecutive (K, 3) points (and the last to the first)."""
    p = np.asarray(xyz_m, np.float64)
    q = np.roll(p, -1, axis=0)
    seg = np.stack([p, q], axis=1)
    return seg if closed else seg[:-1]


def _item_colour(colour: object) -> tuple[float, float, float, float]:
    """A pyqtgraph item's colour as RGBA floats: a float tuple, an (N, 4) array (its first),
    0–255 ints, a QColor or a Qt global colour."""
    if colour is None:
        return (1.0, 1.0, 1.0, 1.0)
    if isinstance(colour, QtGui.QColor | QtCore.Qt.GlobalColor):
        q = QtGui.QColor(colour)
        return (q.redF(), q.greenF(), q.blueF(), q.alphaF())
    c = np.asarray(colour, float).reshape(-1, np.asarray(colour).shape[-1])[0]
    if c.max() > 1.0:
        c = c / 255.0
    c = np.clip(np.append(c, [1.0] * (4 - len(c)))[:4], 0.0, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]), float(c[3]))


def _qcolour(rgba: tuple[float, ...]) -> QtGui.QColor:
    if len(rgba) not in (3, 4) or not all(0.0 <= c <= 1.0 for c in rgba):
        raise ValueError(f"colour: {rgba!r}; need 3 or 4 floats in [0, 1]")
    return QtGui.QColor.fromRgbF(*(float(c) for c in rgba))


def make_cloud_view(parent: QtWidgets.QWidget | None = None) -> QtWidgets.QWidget:
    """A :class:`CloudView` on a display, a label on the ``offscreen`` platform (as when the
    view needed OpenGL; :class:`CloudView` itself needs none and works there too)."""
    if gl_available():
        return CloudView(parent)
    label = QtWidgets.QLabel("3D view: not drawn on the offscreen platform")
    label.setObjectName("cloud_placeholder")
    label.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
    label.setWordWrap(True)
    return label
