"""Division-of-focal-plane polarization mosaics (Sony IMX250MZR) into four full-size exposures.

The sensor carries a polarizer over every pixel, repeating in 2 × 2 cells (physics.md §6.2; as
polanalyser decodes ``pa.COLOR_PolarMono``)::

    (row 0, col 0) = 90°   (0, 1) = 45°
    (1, 0)         = 135°  (1, 1) = 0°

Each angle is thus sampled on one quarter of the pixels, and :func:`demosaic` fills in the rest:

``bilinear``
    Each missing pixel is the mean of its nearest samples of that angle — two (left/right or
    up/down) or four (the diagonals): the sparse plane convolved with [1 2 1]ᵀ[1 2 1]/4.
``edge-aware``
    Intensity-guided ratio interpolation. First a sharp intensity guide G: each angle filled by
    edge-directed interpolation with Hamilton and Adams' correction (the pixels beside a sample
    get the mean of their two samples plus a quarter of the curvature of the pixel's own angle
    at distance 2 — an intensity edge bends every angle's image alike, so the neighbouring
    angles say where the edge lies between this angle's samples; the pixels diagonal to the
    samples then take that estimate along the direction of the smaller gradient, the one along
    the edge), and G the mean of the four. Then each angle is G times the bilinear
    interpolation of its samples' ratio to G. The ratio is ½·(1 + DoP·cos 2(AoP − θ)), smooth
    where the polarization is, whatever the intensity does; so bilinear's false polarization
    at intensity edges (each angle blurred over a different footprint) mostly goes, and G's own
    errors are common to the four angles and cancel in DoP and AoP.

Borders are mirrored about the edge pixel (numpy's ``reflect``, OpenCV's ``BORDER_REFLECT_101``),
which keeps every sample on its own lattice.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

METHODS = ("bilinear", "edge-aware")
MethodName = Literal["bilinear", "edge-aware"]
ANGLES_DEG = (0.0, 45.0, 90.0, 135.0)
# (row, col) of each angle of ANGLES_DEG in the 2 × 2 cell of the IMX250MZR.
IMX250MZR_OFFSETS = ((1, 1), (0, 1), (0, 0), (1, 0))


def split(raw: np.ndarray) -> np.ndarray:
    """The four sub-lattices of a mosaic without interpolation, (4, H/2, W/2), angles
    :data:`ANGLES_DEG` (0°, 45°, 90°, 135°), the input's dtype."""
    r = _checked(raw)
    return np.stack([r[i::2, j::2] for i, j in IMX250MZR_OFFSETS])


def demosaic(raw: np.ndarray, *, method: MethodName = "edge-aware") -> np.ndarray:
    """Four full-size exposures from one IMX250MZR mosaic (module docstring).

    Parameters
    ----------
    raw : ndarray (H, W), any real dtype, H and W even and ≥ 4 — the sensor's raw values (DN).
    method : "bilinear" or "edge-aware".

    Returns
    -------
    ndarray (4, H, W), float32 — intensity behind the 0°, 45°, 90° and 135° polarizers
    (:data:`ANGLES_DEG`), DN. Each sample is kept as it was; only the missing pixels are new.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    r = _checked(raw).astype(np.float32)
    if method == "bilinear":
        return np.stack([_bilinear(r, i, j) for i, j in IMX250MZR_OFFSETS])
    guide = np.mean([_directional_fill(r, i, j) for i, j in IMX250MZR_OFFSETS], axis=0)
    # A floor for the guide: a thousandth of the mean level, so dark or noisy pixels (where
    # the directional estimate can dip to 0 or below) do not blow the ratio up.
    floor = np.float32(max(float(np.mean(np.abs(r))) * 1e-3, 1e-30))
    guide = np.maximum(guide.astype(np.float32), floor)
    ratio = r / guide
    return np.stack([guide * _bilinear(ratio, i, j) for i, j in IMX250MZR_OFFSETS])


def footprint_px(method: MethodName) -> int:
    """How far (pixels, Chebyshev) a raw sample reaches into the demosaiced images: a
    saturated sample spoils every pixel within this distance."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    return 1 if method == "bilinear" else 4


def _checked(raw: np.ndarray) -> np.ndarray:
    r = np.asarray(raw)
    if r.ndim != 2:
        raise ValueError(f"raw must be one single-channel mosaic (H, W), got shape {r.shape}")
    h, w = r.shape
    if h % 2 or w % 2 or h < 4 or w < 4:
        raise ValueError(f"raw: a 2x2 polarizer mosaic needs an even size of at least 4x4, "
                         f"got {w}x{h}")
    return r


def _bilinear(raw: np.ndarray, i: int, j: int) -> np.ndarray:
    import cv2

    sparse = np.zeros_like(raw)
    sparse[i::2, j::2] = raw[i::2, j::2]
    k = np.array([0.5, 1.0, 0.5], np.float32)
    return np.asarray(cv2.sepFilter2D(sparse, -1, k, k, borderType=cv2.BORDER_REFLECT_101))


def _directional(c: np.ndarray, raw: np.ndarray) -> tuple[np.ndarray, ...]:
    """Horizontal and vertical estimates of plane ``c`` at every pixel, and their gradients.

    Estimate: the mean of the two neighbours at distance 1, plus a quarter of the local
    curvature of the pixel's own samples at distance 2 in ``raw`` (Hamilton and Adams' rule:
    an intensity edge bends every angle's image alike). Gradient: the neighbours' difference
    plus that curvature. Each is (H, W), float32.
    """
    cp = np.pad(c, 2, mode="reflect")
    rp = np.pad(raw, 2, mode="reflect")
    mid = rp[2:-2, 2:-2]
    curv_h = 2.0 * mid - rp[2:-2, :-4] - rp[2:-2, 4:]
    curv_v = 2.0 * mid - rp[:-4, 2:-2] - rp[4:, 2:-2]
    left, right = cp[2:-2, 1:-3], cp[2:-2, 3:-1]
    up, down = cp[1:-3, 2:-2], cp[3:-1, 2:-2]
    est_h = 0.5 * (left + right) + 0.25 * curv_h
    est_v = 0.5 * (up + down) + 0.25 * curv_v
    grad_h = np.abs(left - right) + np.abs(curv_h)
    grad_v = np.abs(up - down) + np.abs(curv_v)
    return est_h, est_v, grad_h, grad_v


def _directional_fill(raw: np.ndarray, i: int, j: int) -> np.ndarray:
    out = np.zeros_like(raw)
    out[i::2, j::2] = raw[i::2, j::2]
    # Step 1: the samples' row neighbours from left/right, their column neighbours from up/down
    # (the only directions with samples at distance 1).
    est_h, est_v, _, _ = _directional(out, raw)
    out[i::2, 1 - j::2] = est_h[i::2, 1 - j::2]
    out[1 - i::2, j::2] = est_v[1 - i::2, j::2]
    # Step 2: the pixels diagonal to the samples now have all four neighbours; take the
    # direction along the edge (the smaller gradient), both when they tie.
    est_h, est_v, grad_h, grad_v = _directional(out, raw)
    pick = np.where(grad_h < grad_v, est_h, np.where(grad_v < grad_h, est_v,
                                                       0.5 * (est_h + est_v)))
    out[1 - i::2, 1 - j::2] = pick[1 - i::2, 1 - j::2]
    return out
