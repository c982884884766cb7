"""Pinhole camera with OpenCV's distortion model.

Model (OpenCV ``calib3d``): a point x_cam = (X, Y, Z) in the camera frame (x right, y down,
z forward, metres) maps to normalised coordinates (x', y') = (X/Z, Y/Z), is distorted with
r² = x'² + y'²::

    x'' = x'·(1 + k1·r² + k2·r⁴ + k3·r⁶) + 2·p1·x'y' + p2·(r² + 2x'²)
    y'' = y'·(1 + k1·r² + k2·r⁴ + k3·r⁶) + p1·(r² + 2y'²) + 2·p2·x'y'

and lands at pixel u = fx·x'' + cx, v = fy·y'' + cy. Pixels follow OpenCV's convention: (0, 0) is
the centre of the top-left pixel. The distortion vector is (k1, k2, p1, p2, k3).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one camera.

    K : ndarray (3, 3), float64, pixels — [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
    dist : ndarray (5,), float64 — (k1, k2, p1, p2, k3).
    size : (width, height) in pixels, or None when unknown.
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        k = np.asarray(self.K, dtype=np.float64)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)):
            raise ValueError(f"K must be a finite 3x3 matrix, got {np.shape(self.K)}")
        if not (k[0, 0] > 0 and k[1, 1] > 0):
            raise ValueError(f"K: focal lengths must be positive, got fx={k[0, 0]}, fy={k[1, 1]}")
        # The projection reads only fx, s, cx, fy, cy: any other layout (a transposed K has
        # cx, cy in its last row) would be used silently wrong, so it is refused.
        if abs(k[1, 0]) > 1e-9 * k[0, 0] or not np.allclose(k[2], [0.0, 0.0, 1.0], atol=1e-9):
            raise ValueError(
                "K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] row by row, got rows "
                f"{k[1].tolist()} and {k[2].tolist()} (is it transposed?)"
            )
        d = np.zeros(5)
        given = np.asarray(self.dist, dtype=np.float64).ravel()
        if given.size > 5 or not np.all(np.isfinite(given)):
            raise ValueError(f"dist must be up to 5 finite values (k1,k2,p1,p2,k3), got {given}")
        d[: given.size] = given
        object.__setattr__(self, "K", k)
        object.__setattr__(self, "dist", d)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def to_dict(self) -> dict[str, Any]:
        """The K.json layout: ``{"K": 3×3, "dist": [k1,k2,p1,p2,k3], "size": [w, h]}``."""
        out: dict[str, Any] = {"K": self.K.tolist(), "dist": self.dist.tolist()}
        if self.size is not None:
            out["size"] = list(self.size)
        return out


def camera_from_dict(doc: Any) -> Camera:
    """A :class:`Camera` from the K.json document; ``ValueError`` naming the key when bad."""
    if not isinstance(doc, dict) or "K" not in doc:
        raise ValueError("expected an object with key 'K' (and 'dist', 'size')")
    size = doc.get("size")
    if size is not None:
        if not (isinstance(size, list) and len(size) == 2
                and all(isinstance(x, int) for x in size)):
            raise ValueError(f"'size' must be [width, height] in pixels, got {size!r}")
        size = (int(size[0]), int(size[1]))
    try:
        return Camera(
            K=np.asarray(doc["K"], dtype=np.float64),
            dist=np.asarray(doc.get("dist", [0, 0, 0, 0, 0]), dtype=np.float64),
            size=size,
        )
    except TypeError as exc:
        raise ValueError(str(exc)) from None


def project(xyz_cam_m: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixels of camera-frame points (model in the module docstring).

    Parameters
    ----------
    xyz_cam_m : ndarray (N, 3), metres, camera frame. Points with Z ≤ 0 give NaN.
    camera : Camera

    Returns
    -------
    ndarray (N, 2), float64, pixels (u, v).
    """
    p = np.asarray(xyz_cam_m, dtype=np.float64).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(z > 0, p[:, 0] / z, np.nan)
        y = np.where(z > 0, p[:, 1] / z, np.nan)
    return to_pixels(x, y, camera.K, camera.dist)


def to_pixels(x: np.ndarray, y: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of undistorted normalised coordinates x = X/Z, y = Y/Z, each (N,).

    Distortion, then the intrinsic matrix (module docstring); the raw arrays rather than a
    :class:`Camera`, so that solvers can vary K without building cameras.
    """
    if np.any(dist):
        x, y = distort(x, y, dist)
    u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    v = K[1, 1] * y + K[1, 2]
    return np.column_stack([u, v])


def distort(x: np.ndarray, y: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's lens distortion of normalised coordinates (x', y') → (x'', y'') (module doc)."""
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def normalized(uv_px: np.ndarray, camera: Camera) -> np.ndarray:
    """Undistorted normalised coordinates (x', y') = (X/Z, Y/Z) of pixels, shape (N, 2).

    Inverts the distortion with OpenCV's iterative undistortion, run to 1e-10.
    """
    import cv2

    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
    if not camera.has_distortion:
        k = camera.K
        y = (uv[:, 0, 1] - k[1, 2]) / k[1, 1]
        x = (uv[:, 0, 0] - k[0, 2] - k[0, 1] * y) / k[0, 0]
        return np.column_stack([x, y])
    # OpenCV's default is a fixed 5 iterations, visibly short of convergence at the corners.
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x spells the iterated form so
        out = cv2.undistortPointsIter(uv, camera.K, camera.dist, None, None, crit)
    else:
        out = cv2.undistortPoints(uv, camera.K, camera.dist, None, None, None, crit)
    return out.reshape(-1, 2)


def backproject(uv_px: np.ndarray, camera: Camera) -> np.ndarray:
    """Unit rays (camera frame) through pixels: ``project(s·ray) == uv`` for every s > 0.

    Returns
    -------
    ndarray (N, 3), float64, unit vectors with positive Z.
    """
    xy = normalized(uv_px, camera)
    rays = np.column_stack([xy, np.ones(len(xy))])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def undistort_points(uv_px: np.ndarray, camera: Camera) -> np.ndarray:
    """Where pixels would be seen by the same camera without distortion, shape (N, 2)."""
    xy = normalized(uv_px, camera)
    k = camera.K
    return np.column_stack(
        [k[0, 0] * xy[:, 0] + k[0, 1] * xy[:, 1] + k[0, 2], k[1, 1] * xy[:, 1] + k[1, 2]]
    )


def undistort_image(image: np.ndarray, camera: Camera) -> np.ndarray:
    """The image as the same K without distortion would have taken it (bilinear)."""
    import cv2

    return cv2.undistort(np.asarray(image), camera.K, camera.dist)


# A chessboard square must span at least this many pixels for the corner finder to see it.
MIN_SQUARE_PX = 4
# Two views whose corners agree to this RMS (pixels) show the board from the same pose: they add
# no constraint on the intrinsics.
SAME_VIEW_RMS_PX = 0.5
# Quality limits of an intrinsic calibration: the reprojection RMS, pixels, and the standard
# deviation of fx or fy relative to its value, beyond which the result is "poor".
MAX_GOOD_RMS_PX = 1.0
MAX_GOOD_FOCAL_REL_STD = 0.02


@dataclass(frozen=True)
class ChessboardCalibration:
    """Result of :func:`calibrate_chessboard`.

    camera : the estimated intrinsics.
    rms_px : RMS reprojection error over all corners, pixels.
    per_view_rms_px : ndarray (V,), RMS per image used, pixels.
    used : indices of the input images in which the board was found.
    focal_std_px : (σ fx, σ fy), pixels — OpenCV's standard deviations of the focal lengths.
    quality : "good", or "poor" when ``rms_px`` > :data:`MAX_GOOD_RMS_PX` or σ fx/fx or σ fy/fy
        > :data:`MAX_GOOD_FOCAL_REL_STD`; ``quality_reasons`` says which.
    """

    camera: Camera
    rms_px: float
    per_view_rms_px: np.ndarray
    used: list[int]
    focal_std_px: tuple[float, float] = (float("nan"), float("nan"))
    quality: str = "good"
    quality_reasons: tuple[str, ...] = ()


def check_pattern(pattern: tuple[int, int], size: tuple[int, int]) -> None:
    """Refuse a board of ``pattern`` inner corners that cannot fit an image of ``size`` (w, h).

    A board of c × r inner corners has (c + 1) × (r + 1) squares, each at least
    :data:`MIN_SQUARE_PX` pixels across; either orientation may fit.
    """
    cols, rows = pattern
    if cols < 2 or rows < 2:
        raise ValueError(f"pattern {cols}x{rows}: need at least 2x2 inner corners")
    need = ((cols + 1) * MIN_SQUARE_PX, (rows + 1) * MIN_SQUARE_PX)
    w, h = size
    if not ((need[0] <= w and need[1] <= h) or (need[0] <= h and need[1] <= w)):
        raise ValueError(f"pattern {cols}x{rows}: {cols + 1}x{rows + 1} squares of at least "
                         f"{MIN_SQUARE_PX} px cannot fit the {w}x{h} images")


def _distinct_views(corners: list[np.ndarray]) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, of views whose corners agree to :data:`SAME_VIEW_RMS_PX`."""
    same = []
    for i in range(len(corners)):
        for j in range(i + 1, len(corners)):
            d = corners[i].reshape(-1, 2) - corners[j].reshape(-1, 2)
            if np.sqrt(np.mean(np.sum(d * d, axis=1))) < SAME_VIEW_RMS_PX:
                same.append((i, j))
    return same


def _per_view_rms(obj: list[np.ndarray], img: list[np.ndarray], rvecs: Sequence[np.ndarray],
                  tvecs: Sequence[np.ndarray], k: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """RMS reprojection error (pixels) of each view, shape (V,)."""
    import cv2

    out = []
    for o, c, r, t in zip(obj, img, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, k, dist)
        # Both as (n, 2): OpenCV 5 returns the corners as (n, 2) where 4.x gave (n, 1, 2), and
        # the difference of (n, 1, 2) and (n, 2) would broadcast to (n, n, 2).
        d = proj.reshape(-1, 2).astype(np.float64) - c.reshape(-1, 2).astype(np.float64)
        out.append(float(np.sqrt(np.mean(np.sum(d * d, axis=1)))))
    return np.asarray(out)


def _quality(rms_px: float, k: np.ndarray, focal_std: tuple[float, float]) -> tuple[str, ...]:
    reasons = []
    if rms_px > MAX_GOOD_RMS_PX:
        reasons.append(f"RMS {rms_px:.3f} px > {MAX_GOOD_RMS_PX} px")
    for name, f, sd in (("fx", k[0, 0], focal_std[0]), ("fy", k[1, 1], focal_std[1])):
        if not sd <= MAX_GOOD_FOCAL_REL_STD * f:  # NaN (unknown) counts as poor
            reasons.append(f"sigma {name} {sd:.3g} px > {MAX_GOOD_FOCAL_REL_STD:.0%} of {name}")
    return tuple(reasons)


def calibrate_chessboard(
    images: Sequence[np.ndarray],
    *,
    pattern: tuple[int, int] = (9, 6),
    square_m: float = 0.025,
    fix_aspect_ratio: bool = False,
) -> ChessboardCalibration:
    """Intrinsics from views of a chessboard, through OpenCV.

    Parameters
    ----------
    images : sequence of (H, W) uint8 arrays, all the same size.
    pattern : inner corners (columns, rows); refused when it cannot fit the images
        (:func:`check_pattern`).
    square_m : side of one square, metres (scales only the extrinsics).
    fix_aspect_ratio : hold fx/fy at 1 (``CALIB_FIX_ASPECT_RATIO``).

    Raises ``ValueError`` naming the image when sizes differ, or when fewer than 3 views show
    the board from distinct poses (the same view repeated constrains nothing more).
    """
    import cv2

    if not images:
        raise ValueError("images: no chessboard images given")
    size = (int(images[0].shape[1]), int(images[0].shape[0]))
    check_pattern(pattern, size)
    board = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    board[:, :2] = np.mgrid[: pattern[0], : pattern[1]].T.reshape(-1, 2) * square_m
    img, used = [], []
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    for i, im in enumerate(images):
        if im.ndim != 2 or (im.shape[1], im.shape[0]) != size:
            raise ValueError(f"images[{i}]: shape {im.shape}, expected grey {size[1]}x{size[0]}")
        found, corners = cv2.findChessboardCorners(im, pattern)
        if not found:
            log.info("images[%d]: no %dx%d chessboard found", i, *pattern)
            continue
        corners = cv2.cornerSubPix(im, corners, (11, 11), (-1, -1), crit)
        img.append(corners)
        used.append(i)
    return calibrate_from_corners([c.reshape(-1, 2) for c in img], board[:, :2], size,
                                  used=used, fix_aspect_ratio=fix_aspect_ratio,
                                  what=f"chessboard {pattern}")


def calibrate_from_corners(
    corners_px: Sequence[np.ndarray],
    board_xy_m: np.ndarray,
    size: tuple[int, int],
    *,
    used: list[int] | None = None,
    fix_aspect_ratio: bool = False,
    fix_k3: bool = False,
    what: str = "board",
) -> ChessboardCalibration:
    """Intrinsics (OpenCV's ``calibrateCamera``) from a flat board's corners found in views.

    Parameters
    ----------
    corners_px : per view, the corners (N, 2), pixels as found (lens distortion in them), in
        the order of ``board_xy_m``.
    board_xy_m : (N, 2) — the corners on the board's plane, metres.
    size : the images' (width, height), pixels.
    used : the views' indices among the caller's inputs (default 0 … V − 1).
    fix_aspect_ratio : hold fx/fy at 1. fix_k3 : hold k3 at 0 (views that do not reach the
        image's corners leave it free to trade against k1, k2).
    what : the board, for messages.

    Raises ``ValueError`` when fewer than 3 distinct views are given.
    """
    import cv2

    used = list(range(len(corners_px))) if used is None else list(used)
    img = [np.asarray(c, dtype=np.float32).reshape(-1, 1, 2) for c in corners_px]
    board = np.zeros((len(board_xy_m), 3), np.float32)
    board[:, :2] = board_xy_m
    obj = [board] * len(img)
    if len(used) < 3:
        raise ValueError(f"images: {what} found in {len(used)} "
                         f"image{'' if len(used) == 1 else 's'}, need >= 3")
    same = _distinct_views(img)
    n_distinct = len(used) - len({j for _, j in same})
    if n_distinct < 3:
        i, j = same[0]
        raise ValueError(f"images[{used[i]}] and images[{used[j]}] show the board from the same "
                         f"pose: {n_distinct} distinct view{'' if n_distinct == 1 else 's'} of "
                         f"the board, need >= 3 (move the board between views)")
    flags = (cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect_ratio else 0) | (
        cv2.CALIB_FIX_K3 if fix_k3 else 0)
    k0 = np.eye(3)
    try:
        rms, k, dist, rvecs, tvecs, std_int, _, _ = cv2.calibrateCameraExtended(
            obj, img, size, k0, np.zeros(5), flags=flags)
    except cv2.error as exc:  # e.g. every view of the board seen face-on from one place
        raise ValueError(f"images: OpenCV could not calibrate from {len(used)} views "
                         f"({exc.err})") from None
    per_view = _per_view_rms(obj, img, rvecs, tvecs, k, dist)
    std = np.asarray(std_int, dtype=np.float64).ravel()
    focal_std = (float(std[0]), float(std[1]))
    reasons = _quality(float(rms), k, focal_std)
    cam = Camera(K=k, dist=dist.ravel()[:5], size=size)
    return ChessboardCalibration(cam, float(rms), per_view, used, focal_std,
                                 "poor" if reasons else "good", reasons)
