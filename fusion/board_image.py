"""The calibration board in the camera image: checker corners in the averaged S0 image, and the
board's outer corners from them and the board's geometry, each with its standard deviation.

The board is a plane; its checker has ``cols × rows`` inner corners ``square_m`` apart, and its
outer edge lies ``margin_m`` beyond the outermost inner corners on every side (board
coordinates: metres, origin at the first inner corner, x along the columns, y along the rows).

Corners are found by OpenCV's sector-based detector (``findChessboardCornersSB``, sub-pixel by
design) on S0 stretched to 8 bits between its 1st and 99th percentiles — S0 at the scene's light
is dim and floating-point. The board-to-image homography H is fitted to the corners by least
squares (distortion is taken out first when the camera is given); the corners' σ is the RMS of
the fit's residuals per axis, √(Σ r² / (2N − 8)), and the outer corners are H applied to the
board's outer corners, with σ propagated from the fit: cov(h) = σ²·(JᵀJ)⁻¹ over the eight
parameters of H, and each outer corner's covariance G·cov(h)·Gᵀ (J, G: Jacobians of the
projection).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from fusion.camera import Camera, undistort_points

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BoardGeometry:
    """A checkerboard: inner corners (cols, rows), square side and margin to its edge, metres."""

    cols: int
    rows: int
    square_m: float
    margin_m: float

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise ValueError(f"cols, rows: need at least 3x3 inner corners, got "
                             f"{self.cols}x{self.rows}")
        if not self.square_m > 0 or not self.margin_m >= 0:
            raise ValueError(f"square_m must be > 0 and margin_m >= 0, got {self.square_m}, "
                             f"{self.margin_m}")

    def inner_xy_m(self) -> np.ndarray:
        """Inner corners in board coordinates, (cols·rows, 2), metres, row by row (OpenCV's
        order)."""
        gx, gy = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        return np.column_stack([gx.ravel(), gy.ravel()]) * self.square_m

    def outer_xy_m(self) -> np.ndarray:
        """The board's four outer corners, (4, 2), metres: (−m, −m), (W + m, −m),
        (W + m, H + m), (−m, H + m), with W, H the inner checker's extent."""
        m = self.margin_m
        w, h = (self.cols - 1) * self.square_m, (self.rows - 1) * self.square_m
        return np.array([[-m, -m], [w + m, -m], [w + m, h + m], [-m, h + m]])


@dataclass(frozen=True)
class BoardInImage:
    """Where the board lies in one image.

    corners_px : ndarray (N, 2), float64 — inner corners, pixels, in
        :meth:`BoardGeometry.inner_xy_m`'s order (undistorted when a camera was given).
    corner_sigma_px : σ of one corner coordinate, pixels (from the homography fit).
    outer_px : ndarray (4, 2) — the board's outer corners, pixels.
    outer_sigma_px : ndarray (4,) — σ per coordinate of each outer corner, pixels (the square
        root of half the trace of its covariance).
    H : ndarray (3, 3) — board (metres) → image (pixels) homography, H[2, 2] = 1.
    """

    corners_px: np.ndarray
    corner_sigma_px: float
    outer_px: np.ndarray
    outer_sigma_px: np.ndarray
    H: np.ndarray


def to_u8(s0: np.ndarray) -> np.ndarray:
    """S0 (any real dtype, NaN allowed) stretched to uint8 between its 1st and 99th
    percentiles; NaN pixels black."""
    v = np.asarray(s0, dtype=np.float64)
    finite = np.isfinite(v)
    if not finite.any():
        return np.zeros(v.shape, np.uint8)
    lo, hi = np.percentile(v[finite], [1.0, 99.0])
    span = hi - lo if hi > lo else 1.0
    out = np.clip((np.where(finite, v, lo) - lo) / span * 255.0 + 0.5, 0, 255)
    return out.astype(np.uint8)


def _project(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of board points (N, 2) through the 8 parameters h (H[2, 2] = 1)."""
    den = h[6] * xy[:, 0] + h[7] * xy[:, 1] + 1.0
    u = (h[0] * xy[:, 0] + h[1] * xy[:, 1] + h[2]) / den
    v = (h[3] * xy[:, 0] + h[4] * xy[:, 1] + h[5]) / den
    return np.column_stack([u, v])


def _jacobian(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """∂(u, v)/∂h, (2N, 8), rows u₀, v₀, u₁, v₁, … (central differences)."""
    jac = np.empty((2 * len(xy), 8))
    for k in range(8):
        step = 1e-6 * max(abs(h[k]), 1e-3)
        hp, hm = h.copy(), h.copy()
        hp[k] += step
        hm[k] -= step
        jac[:, k] = ((_project(hp, xy) - _project(hm, xy)) / (2 * step)).ravel()
    return jac


def fit_board(corners_px: np.ndarray, geometry: BoardGeometry) -> BoardInImage:
    """Homography, corner σ and outer corners with σ from found inner corners (N, 2), pixels.

    Raises ``ValueError`` when the corners are not the geometry's N or the fit is degenerate.
    """
    import cv2

    uv = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    xy = geometry.inner_xy_m()
    if len(uv) != len(xy):
        raise ValueError(f"corners_px: {len(uv)} corners for a {geometry.cols}x{geometry.rows} "
                         "board")
    h0, _ = cv2.findHomography(xy, uv, 0)
    if h0 is None or not np.isfinite(h0).all() or abs(h0[2, 2]) < 1e-12:
        raise ValueError("corners_px: no homography fits these corners (degenerate?)")
    h = (h0 / h0[2, 2]).ravel()[:8]
    # Gauss-Newton on the pixel residuals (findHomography's least squares is algebraic).
    for _ in range(10):
        r = (uv - _project(h, xy)).ravel()
        jac = _jacobian(h, xy)
        dh = np.linalg.lstsq(jac, r, rcond=None)[0]
        h = h + dh
        if np.abs(dh).max() < 1e-12 * max(np.abs(h).max(), 1.0):
            break
    r = (uv - _project(h, xy)).ravel()
    dof = len(r) - 8
    sigma = float(np.sqrt(np.sum(r * r) / dof))
    jac = _jacobian(h, xy)
    cov_h = sigma**2 * np.linalg.inv(jac.T @ jac)
    outer_xy = geometry.outer_xy_m()
    g = _jacobian(h, outer_xy)
    cov_outer = g @ cov_h @ g.T
    sig_outer = np.array([np.sqrt(0.5 * (cov_outer[2 * i, 2 * i] + cov_outer[2 * i + 1, 2 * i + 1]))
                          for i in range(4)])
    return BoardInImage(corners_px=uv, corner_sigma_px=sigma, outer_px=_project(h, outer_xy),
                        outer_sigma_px=sig_outer, H=np.append(h, 1.0).reshape(3, 3))


def find_board(
    s0: np.ndarray, geometry: BoardGeometry, *, camera: Camera | None = None
) -> BoardInImage | None:
    """The board in an (averaged) S0 image, or None when the checker is not found.

    Parameters
    ----------
    s0 : ndarray (H, W), any real dtype, DN — e.g. the S0 of a board capture.
    geometry : the board.
    camera : intrinsics; when given, the corners are undistorted before the (projective) fit,
        and every pixel returned is an undistorted one.
    """
    import cv2

    image = to_u8(s0)
    pattern = (geometry.cols, geometry.rows)
    found, corners = cv2.findChessboardCornersSB(image, pattern, flags=cv2.CALIB_CB_ACCURACY)
    if not found or corners is None:
        log.info("no %dx%d checker found", *pattern)
        return None
    uv = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    uv = _board_order(uv, geometry)
    if camera is not None:
        uv = undistort_points(uv, camera)
    return fit_board(uv, geometry)


def _board_order(uv: np.ndarray, geometry: BoardGeometry) -> np.ndarray:
    """The corners as OpenCV returns them, row by row; a square checker can come back turned
    by 90°, which no order of a rectangular one can, so only the start corner is normalised:
    the first corner is the one nearest the image's top-left."""
    grid = uv.reshape(geometry.rows, geometry.cols, 2)
    starts = {"as is": grid, "reversed": grid[::-1, ::-1]}
    best = min(starts.values(), key=lambda g: float(g[0, 0].sum()))
    return best.reshape(-1, 2)
