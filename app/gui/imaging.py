"""What the live views draw, computed off the GUI thread: frame averages, a low-light contrast
stretch, the LiDAR's frame as a panorama, and the 3D view's point clouds rendered in software.
Pure numpy, no Qt.

At 10⁻³ lx the camera's 8-bit frames sit a few DN above the black level with shot noise of the
same size, so a fixed 0–255 display is black. :func:`stretch_u8` maps a low and a high percentile
of the (averaged) frame to 0 and 255 with a gamma below 1, which lifts the shadows where the
scene is; averaging N frames divides the noise by √N before the stretch amplifies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from app.cmd_panorama import slot_pixels


class FrameAverager:
    """Running mean of the last ``n`` frames: one add and one subtract per frame.

    Parameters
    ----------
    n : frames averaged, 1..256.
    """

    MAX_N = 256

    def __init__(self, n: int = 1) -> None:
        self._frames: list[np.ndarray] = []
        self._sum: np.ndarray | None = None
        self.n = 1
        self.set_n(n)

    def set_n(self, n: int) -> None:
        if not 1 <= int(n) <= self.MAX_N:
            raise ValueError(f"n: {n!r} frames; must be 1..{self.MAX_N}")
        self.n = int(n)
        while len(self._frames) > self.n:
            old = self._frames.pop(0)
            assert self._sum is not None
            self._sum -= old

    def push(self, image: np.ndarray) -> np.ndarray:
        """Add one frame ((H, W) uint8); returns the mean of the last n, (H, W) float32, DN.

        A frame of another shape restarts the average.
        """
        if self._sum is None or self._sum.shape != image.shape:
            self._frames.clear()
            self._sum = np.zeros(image.shape, np.float32)
        self._frames.append(image)
        self._sum += image
        if len(self._frames) > self.n:
            self._sum -= self._frames.pop(0)
        return self._sum / np.float32(len(self._frames))

    @property
    def count(self) -> int:
        """Frames in the current mean."""
        return len(self._frames)


def stretch_u8(image: np.ndarray, *, lo_pct: float = 0.5, hi_pct: float = 99.8,
               gamma: float = 0.5, step: int = 4) -> np.ndarray:
    """Map percentiles ``lo_pct``..``hi_pct`` of ``image`` to 0..255 with ``gamma``.

    Parameters
    ----------
    image : ndarray of shape (H, W), any real dtype, DN.
    lo_pct, hi_pct : percentiles (0..100, lo < hi) that become 0 and 255.
    gamma : exponent applied to the normalised value (< 1 lifts the shadows), > 0.
    step : the percentiles are taken on every ``step``-th pixel each way (speed; ≥ 1).

    Returns
    -------
    ndarray of shape (H, W), uint8. A flat image maps to 0.
    """
    if not 0 <= lo_pct < hi_pct <= 100:
        raise ValueError(f"lo_pct, hi_pct: {lo_pct!r}, {hi_pct!r}; need 0 <= lo < hi <= 100")
    if not gamma > 0:
        raise ValueError(f"gamma: {gamma!r}; must be > 0")
    if step < 1:
        raise ValueError(f"step: {step!r}; must be >= 1")
    sample = np.asarray(image[::step, ::step], np.float32)
    lo, hi = np.percentile(sample, [lo_pct, hi_pct])
    if not hi > lo:
        return np.zeros(image.shape, np.uint8)
    x = (np.asarray(image, np.float32) - np.float32(lo)) * np.float32(1.0 / (hi - lo))
    np.clip(x, 0.0, 1.0, out=x)
    if gamma != 1.0:
        np.power(x, np.float32(gamma), out=x)
    return (x * np.float32(255.0) + np.float32(0.5)).astype(np.uint8)


def panorama(azimuth_rad: np.ndarray, elevation_rad: np.ndarray, values: np.ndarray,
             valid: np.ndarray, *, shape: tuple[int, int] = (150, 320),
             extent_deg: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """A frame's slots binned by direction into an image: azimuth across, elevation up.

    The pixel of each slot is ``lidar panorama``'s rule (:func:`app.cmd_panorama.slot_pixels`)
    at the scale that fits ``extent_deg`` into ``shape``; for read-only direction arrays (the
    angle table's) it is worked out once and kept, so a frame costs one scatter.

    Parameters
    ----------
    azimuth_rad, elevation_rad : (N,) float, radians, each slot's direction (the angle table's,
        ``Calibration.angles_rad``), LiDAR frame: azimuth from +Y toward +X, elevation up.
    values : (N,) what to draw (reflectivity, range_m, ...). valid : (N,) bool, slots with a
        return.
    shape : (rows, cols) of the image.
    extent_deg : (az_min, az_max, el_min, el_max) the image's edges; None: the slots' own.

    Returns
    -------
    ndarray of shape ``shape``, float32: row 0 is the highest elevation, column 0 the leftmost
    azimuth (as the device sees the scene); NaN where no valid slot falls. Where several fall
    in one pixel the nearest-to-last in packet order wins.
    """
    rows, cols = shape
    if rows < 1 or cols < 1:
        raise ValueError(f"shape: {shape!r}; must be positive")
    sel, pix = _panorama_map(azimuth_rad, elevation_rad, (rows, cols), extent_deg)
    keep = np.asarray(valid, bool)[sel]
    out = np.full(rows * cols, np.nan, np.float32)
    out[pix[keep]] = np.asarray(values)[sel][keep]
    return out.reshape(rows, cols)


_PANORAMA_MAPS: dict[tuple[object, ...], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}


def _panorama_map(azimuth_rad: np.ndarray, elevation_rad: np.ndarray, shape: tuple[int, int],
                  extent_deg: tuple[float, float, float, float] | None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(slots inside the image, their flat pixel index), kept per read-only direction table."""
    az_rad, el_rad = np.asarray(azimuth_rad), np.asarray(elevation_rad)
    key = (id(az_rad), id(el_rad), shape, extent_deg)
    hit = _PANORAMA_MAPS.get(key)
    if hit is not None and hit[0] is az_rad and hit[1] is el_rad:
        return hit[2], hit[3]
    az, el = np.degrees(az_rad.astype(np.float64)), np.degrees(el_rad.astype(np.float64))
    if extent_deg is None:
        extent_deg = (float(np.nanmin(az)), float(np.nanmax(az)), float(np.nanmin(el)),
                      float(np.nanmax(el)))
    az0, az1, el0, el1 = extent_deg
    if not (az1 > az0 and el1 > el0):
        raise ValueError(f"extent_deg: {extent_deg!r}; need min < max on both axes")
    rows, cols = shape
    ppd = (cols / (az1 - az0), rows / (el1 - el0))
    u, v = slot_pixels(az, el, origin_deg=(az0 + 0.5 / ppd[0], el1 - 0.5 / ppd[1]),
                       px_per_deg=ppd)
    sel = np.flatnonzero((u >= 0) & (u < cols) & (v >= 0) & (v < rows))
    pix = v[sel] * cols + u[sel]
    if not (az_rad.flags.writeable or el_rad.flags.writeable):  # a table that cannot change
        if len(_PANORAMA_MAPS) > 8:
            _PANORAMA_MAPS.clear()
        _PANORAMA_MAPS[key] = (az_rad, el_rad, sel, pix)
    return sel, pix


LEVELS_SAMPLE = 65_536  # values the display levels are taken on (their 99th percentile to ~1 %)


def colour_levels(image: np.ndarray) -> tuple[float, float]:
    """(low, high) display levels of an image (or of 1-D values) with NaN holes: its 1st and
    99th percentiles, taken on a regular sample of about :data:`LEVELS_SAMPLE` values (every
    k-th pixel each way), or on all when that sample holds too few finite ones. Display
    levels need no more, and the percentiles of a whole 720×576 image held the interpreter lock
    for 7 ms (the GUI thread waits on it)."""
    a = np.asarray(image)
    if a.ndim == 2:
        k = max(1, math.isqrt(a.size // LEVELS_SAMPLE))
        sample = a[::k, ::k]
    else:
        sample = a.reshape(-1)[:: max(1, a.size // LEVELS_SAMPLE)]
    finite = sample[np.isfinite(sample)]
    if finite.size < min(a.size, LEVELS_SAMPLE) // 16:
        finite = a[np.isfinite(a)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(finite, [1, 99]))
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def fps_of(t_ns: list[int]) -> float:
    """Frames per second from the arrival times of consecutive frames (0 with fewer than 2)."""
    if len(t_ns) < 2 or t_ns[-1] <= t_ns[0]:
        return 0.0
    return (len(t_ns) - 1) / ((t_ns[-1] - t_ns[0]) / 1e9)


def is_finite_number(x: float | None) -> bool:
    return x is not None and math.isfinite(x)


# ---------------------------------------------------------------------------------------------
# The 3D view's renderer. A software z-buffer splat in numpy, not OpenGL: on a software GL
# (llvmpipe, the only GL of a headless bench or CI machine) every GL_POINTS vertex costs about
# 0.35 µs of CPU and every frame of a QOpenGLWidget about 15 ms more to compose the window, so
# 50 k points could not turn at 30 fps; projecting and splatting the same 50 k here takes ~2 ms,
# and numpy releases the GIL for most of it, so the whole cloud renders on a worker thread.

@dataclass(frozen=True)
class Camera:
    """An orbit camera, the convention of pyqtgraph's ``GLViewWidget``.

    The eye sits ``distance_m`` from ``center_m``, looking at it; ``azimuth_deg`` turns it about
    +Z, ``elevation_deg`` lifts it above the XY plane (±90°). ``fov_deg`` is the horizontal
    field of view. World frame as the caller's (the LiDAR's: +Y forward, +Z up).
    """

    center_m: tuple[float, float, float] = (0.0, 6.0, 0.0)
    distance_m: float = 12.0
    azimuth_deg: float = -90.0
    elevation_deg: float = 20.0
    fov_deg: float = 60.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.distance_m) and self.distance_m > 0):
            raise ValueError(f"distance_m: {self.distance_m!r}; must be > 0")
        if not 0 < self.fov_deg < 180:
            raise ValueError(f"fov_deg: {self.fov_deg!r}; must be in (0, 180)")

    def orbit(self, d_azimuth_deg: float, d_elevation_deg: float) -> Camera:
        """Turned about the centre; the elevation stops at ±90°."""
        el = min(90.0, max(-90.0, self.elevation_deg + d_elevation_deg))
        return replace(self, azimuth_deg=self.azimuth_deg + d_azimuth_deg, elevation_deg=el)

    def zoomed(self, factor: float) -> Camera:
        """``distance_m`` times ``factor`` (> 0)."""
        if not factor > 0:
            raise ValueError(f"factor: {factor!r}; must be > 0")
        return replace(self, distance_m=self.distance_m * factor)

    def panned(self, dx_px: float, dy_px: float, *, width_px: int) -> Camera:
        """The centre moved with the mouse: ``dx_px`` right and ``dy_px`` down on a view
        ``width_px`` wide, at the centre's depth."""
        r = self.rotation()
        m_per_px = 2 * self.distance_m * math.tan(math.radians(self.fov_deg) / 2) / width_px
        shift = (-dx_px * r[0] + dy_px * r[1]) * m_per_px  # camera right and up, in the world
        x, y, z = (float(c) for c in np.add(self.center_m, shift))
        return replace(self, center_m=(x, y, z))

    def rotation(self) -> np.ndarray:
        """(3, 3) float64, world to camera (x right, y up, z toward the eye)."""
        a = math.radians(self.azimuth_deg + 90.0)
        e = math.radians(self.elevation_deg - 90.0)
        rz = np.array([[math.cos(a), math.sin(a), 0.0], [-math.sin(a), math.cos(a), 0.0],
                       [0.0, 0.0, 1.0]])
        rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(e), -math.sin(e)],
                       [0.0, math.sin(e), math.cos(e)]])
        return rx @ rz

    def focal_px(self, width_px: int) -> float:
        return width_px / 2 / math.tan(math.radians(self.fov_deg) / 2)

    def to_camera(self, xyz_m: np.ndarray) -> np.ndarray:
        """(N, 3) float32 world points in the camera frame, metres; depth is ``-z``."""
        r = self.rotation()
        t = -r @ np.asarray(self.center_m, np.float64) - [0.0, 0.0, self.distance_m]
        out: np.ndarray = np.asarray(xyz_m, np.float32) @ r.T.astype(np.float32)
        out += t.astype(np.float32)
        return out

    def project(self, xyz_m: np.ndarray, *, width_px: int, height_px: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates and depth of world points.

        Returns
        -------
        u_px, v_px : (N,) float32, column and row (0, 0 the top-left pixel's corner).
        depth_m : (N,) float32 along the view axis; ≤ ``near_m`` for points behind the eye.
        """
        p = self.to_camera(xyz_m)
        depth = -p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.float32(self.focal_px(width_px)) / depth
        u = p[:, 0] * inv + np.float32(width_px / 2)
        v = np.float32(height_px / 2) - p[:, 1] * inv
        return u, v, depth

    @property
    def near_m(self) -> float:
        return 1e-3 * self.distance_m


def pack_argb(rgba: np.ndarray) -> np.ndarray:
    """(N,) uint32 opaque 0xAARRGGBB of (N, 4) or (N, 3) RGBA, float in [0, 1] or uint8."""
    c = np.asarray(rgba)
    if c.ndim != 2 or c.shape[1] not in (3, 4):
        raise ValueError(f"rgba: shape {c.shape}; need (N, 3) or (N, 4)")
    if c.dtype != np.uint8:
        c = (np.clip(np.nan_to_num(c[:, :3], nan=0.5), 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
    out = np.full(len(c), 0xFF000000, np.uint32)
    out |= c[:, 0].astype(np.uint32) << 16
    out |= c[:, 1].astype(np.uint32) << 8
    out |= c[:, 2]
    return out


class Splat:
    """A z-buffer the size of the view: point sets go in with :meth:`add`, the image comes out
    of :meth:`image`; the nearest point of each pixel wins, whatever the order.

    Parameters
    ----------
    width_px, height_px : the image, ≥ 1.
    """

    def __init__(self, *, width_px: int, height_px: int) -> None:
        if width_px < 1 or height_px < 1:
            raise ValueError(f"width_px, height_px: {width_px!r}, {height_px!r}; must be ≥ 1")
        self.width_px, self.height_px = int(width_px), int(height_px)
        self.depth = np.full(self.width_px * self.height_px, np.inf, np.float32)
        self._sets: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.drawn = 0

    def add(self, camera: Camera, xyz_m: np.ndarray, argb: np.ndarray) -> int:
        """Splat (N, 3) float32 points with (N,) uint32 colours; returns how many land in view."""
        w, h = self.width_px, self.height_px
        u, v, depth = camera.project(xyz_m, width_px=w, height_px=h)
        ok = (depth > camera.near_m) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        pix = v[ok].astype(np.int32) * np.int32(w) + u[ok].astype(np.int32)
        z = depth[ok]
        np.minimum.at(self.depth, pix, z)
        self._sets.append((pix, z, argb[ok]))
        self.drawn += len(z)
        return len(z)

    def image(self) -> np.ndarray:
        """(H, W) uint32 premultiplied ARGB: the points opaque, the rest 0 (transparent)."""
        colour = np.zeros(self.depth.shape, np.uint32)
        for pix, z, argb in self._sets:
            win = self.depth[pix] == z
            colour[pix[win]] = argb[win]
        return colour.reshape(self.height_px, self.width_px)


def clip_segments(camera: Camera, seg_m: np.ndarray) -> np.ndarray:
    """(M, 2, 3) world segments cut at the camera's near plane; those wholly behind dropped."""
    seg = np.asarray(seg_m, np.float64).reshape(-1, 2, 3)
    if not len(seg):
        return seg
    near = camera.near_m
    d = -camera.to_camera(seg.reshape(-1, 3)).astype(np.float64)[:, 2].reshape(-1, 2)
    keep = (d > near).any(axis=1)
    seg, d = seg[keep].copy(), d[keep]
    for a, b in ((0, 1), (1, 0)):  # move the end behind the plane onto it
        behind = d[:, a] <= near
        f = ((near - d[behind, a]) / (d[behind, b] - d[behind, a]))[:, None]
        seg[behind, a] = seg[behind, a] + f * (seg[behind, b] - seg[behind, a])
    return seg
