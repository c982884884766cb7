"""LiDAR points coloured by the camera, with occlusion: a point hidden by a nearer surface gets
none.

Camera model (OpenCV): x_cam = R · x_lidar + t (metres); x' = x/z, y' = y/z; with r² = x'² + y'²,
the Brown–Conrady distortion dist = (k1, k2, p1, p2, k3) moves (x', y') to (x'', y''), and
u = fx·x'' + cx, v = fy·y'' + cy (pixels).

Occlusion (z-buffer at the image's resolution). Every opaque LiDAR point writes its camera depth z
into its pixel (the nearest wins). A surface between two beams is not sampled, yet hides what is
behind it: its edge lies within one beam spacing of its last beam. So each depth is spread over
a square of half-width ``splat_px`` ≈ beam spacing × fx (a min filter): every surface covers the
whole image area its beams may stand for. A point is seen when its own depth is within
``tol_abs_m + tol_rel·z`` of that buffer; anything nearer by more hides it. Points the caller
marks ``transparent`` (the pane) neither hide anything nor are coloured: the camera sees past
them. The rule errs toward "hidden" by up to one beam spacing at a depth edge, never toward
colour bleeding through a surface (the paper's failure).

Pseudo-colour (the paper's figures): AoP as hue, DoP as saturation, S0 as value; Canny edges of
S0 with their gradient strength.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Projection:
    """Each LiDAR point seen from the camera.

    uv_px : (N, 2) float64 pixel coordinates (NaN behind the camera).
    depth_m : (N,) float64 camera z, metres.
    in_image : (N,) bool, in front of the camera and inside the image.
    visible : (N,) bool, in the image and not hidden by a nearer surface (nor transparent).
    s0, dop, aop_deg, edge : (N,) float64 image values at the point, NaN where not visible.
    zbuffer_m : (H, W) float64, the spread depth buffer (inf where no surface).
    """

    uv_px: np.ndarray
    depth_m: np.ndarray
    in_image: np.ndarray
    visible: np.ndarray
    s0: np.ndarray
    dop: np.ndarray
    aop_deg: np.ndarray
    edge: np.ndarray
    zbuffer_m: np.ndarray


def project_points(xyz_lidar_m: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray,
                   t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and camera depths (N,) of LiDAR-frame points (NaN pixels behind the
    camera or far outside the field of view, where the distortion polynomial folds back)."""
    import cv2

    xyz = np.asarray(xyz_lidar_m, float).reshape(-1, 3)
    cam = xyz @ np.asarray(R, float).T + np.asarray(t, float)
    z = cam[:, 2]
    front = z > 1e-3
    uv = np.full((xyz.shape[0], 2), np.nan)
    if front.any():
        xn = cam[front, :2] / z[front, None]
        # Beyond ~60° off axis a radial polynomial need not be monotonic: leave those out.
        ok = np.einsum("ij,ij->i", xn, xn) < math.tan(math.radians(60)) ** 2
        idx = np.flatnonzero(front)[ok]
        if idx.size:
            p, _ = cv2.projectPoints(cam[idx], np.zeros(3), np.zeros(3), np.asarray(K, float),
                                     np.asarray(dist, float).ravel())
            uv[idx] = p.reshape(-1, 2)
    return uv, z


def colour_points(xyz_lidar_m: np.ndarray, *, K: np.ndarray, dist: np.ndarray, R: np.ndarray,
                  t: np.ndarray, size: tuple[int, int], maps: dict[str, np.ndarray],
                  splat_px: int, transparent: np.ndarray | None = None,
                  tol_abs_m: float = 0.05, tol_rel: float = 0.03) -> Projection:
    """Project points into the image with occlusion and read the image maps there.

    Parameters
    ----------
    xyz_lidar_m : (N, 3) points, LiDAR frame, metres.
    K, dist, R, t : the camera (module docstring); size : (width, height) pixels.
    maps : ``s0``, ``dop``, ``aop_deg``, ``edge``, each (H, W).
    splat_px : half-width of each point's square in the depth buffer, pixels (≥ 0).
    transparent : (N,) bool, points the camera sees through (the pane's).
    tol_abs_m, tol_rel : depth tolerance, metres and fraction of depth.
    """
    import cv2

    w, h = size
    for name in ("s0", "dop", "aop_deg", "edge"):
        if name not in maps:
            raise ValueError(f"maps: missing {name!r}")
        if maps[name].shape != (h, w):
            raise ValueError(f"maps[{name!r}]: shape {maps[name].shape}, the calibration's "
                             f"image is {h} × {w}")
    if splat_px < 0:
        raise ValueError(f"splat_px: must be >= 0, got {splat_px}")
    n = np.asarray(xyz_lidar_m).reshape(-1, 3).shape[0]
    clear = np.zeros(n, bool) if transparent is None else np.asarray(transparent, bool)
    uv, z = project_points(xyz_lidar_m, K, dist, R, t)
    ui = np.floor(uv[:, 0] + 0.5)
    vi = np.floor(uv[:, 1] + 0.5)
    inside = np.isfinite(ui) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & (z > 0)
    ui = np.where(inside, ui, 0).astype(np.int64)
    vi = np.where(inside, vi, 0).astype(np.int64)
    zbuf = np.full((h, w), np.inf)
    occ = inside & ~clear
    np.minimum.at(zbuf, (vi[occ], ui[occ]), z[occ])
    if splat_px > 0:
        kern = np.ones((2 * splat_px + 1, 2 * splat_px + 1), np.uint8)
        # float32 erosion: cv2 has no float64 morphology; inf survives the cast.
        zbuf = cv2.erode(zbuf.astype(np.float32), kern, borderType=cv2.BORDER_CONSTANT,
                         borderValue=float("inf")).astype(np.float64)
    zb = zbuf[vi, ui]
    visible = inside & ~clear & (z <= zb + tol_abs_m + tol_rel * z)
    vals = {}
    for name in ("s0", "dop", "aop_deg", "edge"):
        v = np.full(n, np.nan)
        v[visible] = np.asarray(maps[name], float)[vi[visible], ui[visible]]
        vals[name] = v
    return Projection(uv, z, inside, visible, vals["s0"], vals["dop"], vals["aop_deg"],
                      vals["edge"], zbuf)


def splat_for(beam_spacing_rad: float, K: np.ndarray) -> int:
    """The depth-buffer half-width (pixels) for beams ``beam_spacing_rad`` apart: one spacing
    at the larger focal length, plus a pixel."""
    f = float(max(K[0][0], K[1][1]))
    return math.ceil(beam_spacing_rad * f) + 1


# -- pseudo-colour --------------------------------------------------------------------------------
def normalise(img: np.ndarray, *, lo_pct: float = 1.0, hi_pct: float = 99.0) -> np.ndarray:
    """(H, W) → 0–1 float between two percentiles of its finite values."""
    a = np.asarray(img, float)
    fin = a[np.isfinite(a)]
    if fin.size == 0:
        return np.zeros_like(a)
    lo, hi = np.percentile(fin, [lo_pct, hi_pct])
    return np.clip((np.nan_to_num(a, nan=lo) - lo) / max(hi - lo, 1e-12), 0, 1)


def polar_rgb(s0: np.ndarray | None, dop: np.ndarray | None, aop_deg: np.ndarray, *,
              dop_max: float = 0.2) -> np.ndarray:
    """(H, W, 3) uint8 RGB: hue = AoP (0–180° around the colour circle), saturation =
    DoP / ``dop_max`` (clipped; full where ``dop`` is None), value = S0 between its 1st and 99th
    percentiles (full where ``s0`` is None)."""
    import cv2

    hue = (np.nan_to_num(aop_deg) % 180.0).astype(np.float32)  # OpenCV's 8-bit hue is 0–179
    sat = np.full(hue.shape, 255.0) if dop is None else np.clip(
        np.nan_to_num(dop) / dop_max, 0, 1) * 255
    val = np.full(hue.shape, 255.0) if s0 is None else normalise(s0) * 255
    hsv = np.stack([hue, sat, val], axis=-1).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def edge_strength(s0: np.ndarray, *, sigma_px: float = 2.0, low: float = 0.1,
                  high: float = 0.25) -> np.ndarray:
    """(H, W) float: S0's gradient magnitude (0–1 of its maximum) on its Canny edges, 0 off
    them. The image is smoothed with a Gaussian of ``sigma_px`` first (night images are mostly
    noise); ``low``/``high`` are Canny's hysteresis thresholds as fractions of the largest
    gradient."""
    import cv2

    img = normalise(s0).astype(np.float32)
    k = 2 * math.ceil(3 * sigma_px) + 1
    sm = cv2.GaussianBlur(img, (k, k), sigma_px)
    gx = cv2.Sobel(sm, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(sm, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)
    top = float(mag.max()) or 1.0
    g8 = np.clip(sm * 255, 0, 255).astype(np.uint8)
    # Canny's thresholds are on its own 3 × 3 Sobel of the 8-bit image: 255 × this one's.
    edges = cv2.Canny(g8, low * top * 255, high * top * 255, L2gradient=True) > 0
    return np.where(edges, mag / top, 0.0)


def colour_map_rgb(values: np.ndarray, *, lo: float | None = None, hi: float | None = None
                   ) -> np.ndarray:
    """(H, W) scalars → (H, W, 3) uint8 RGB through OpenCV's TURBO map (NaN → black)."""
    import cv2

    a = np.asarray(values, float)
    fin = np.isfinite(a)
    lo_v = float(np.nanmin(a)) if lo is None and fin.any() else (lo or 0.0)
    hi_v = float(np.nanmax(a)) if hi is None and fin.any() else (hi if hi is not None else 1.0)
    u8 = (np.clip((np.nan_to_num(a, nan=lo_v) - lo_v) / max(hi_v - lo_v, 1e-12), 0, 1)
          * 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~fin] = 0
    return rgb
