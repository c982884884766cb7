"""Seeded stimuli with their truth, as plain arrays, for the numeric core's demos and tests.

:func:`calibration_pairs`: LiDAR ↔ camera correspondences from a known camera and LiDAR pose,
with realistic errors — pixel noise, range noise along the LiDAR ray plus the ML-30S time-walk
(physics.md §4.4), outlier pixels — and the DoP, AoP and intensity seen at each point. The camera
is the bench's: PAL 720 × 576, f = 6 mm on the WAT-902H2's 1/2-inch CCD.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IMAGE_SIZE = (720, 576)
# f = 6 mm over the PAL sampling pitch of a 1/2-inch CCD: 8.9 µm per sample across, 8.3 µm per line.
K_TRUE = np.array([[674.0, 0.0, 361.5], [0.0, 723.0, 287.5], [0.0, 0.0, 1.0]])
# LiDAR axes (X right, Y boresight, Z up) into camera axes (x right, y down, z forward).
R_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# The LiDAR sits 12 cm above and 5 cm left of the camera, 2 cm behind it (camera frame, m).
T_TRUE_M = np.array([-0.05, -0.12, 0.02])
MIN_OUTLIER_OFFSET_PX = 20.0


@dataclass(frozen=True)
class PairStimulus:
    """Correspondences a solver sees, and the truth they were made from.

    uv_px : ndarray (N, 2), float64 — labelled pixels (noisy; outliers replaced).
    xyz_m : ndarray (N, 3), float64 — measured LiDAR points, metres, LiDAR frame.
    sigma_px : ndarray (N,) or None — the pixel noise σ each pair was given (None when 0).
    dop : ndarray (N,), [0, 1]; aop_deg : ndarray (N,), degrees; intensity : ndarray (N,), 0–255.
    K : ndarray (3, 3), dist : ndarray (5,), size : (width, height) — the true camera.
    R : ndarray (3, 3), t : ndarray (3,), metres — the true pose, x_cam = R·x_lidar + t.
    outlier : ndarray (N,), bool — pairs whose pixel was replaced by a wrong one.
    """

    uv_px: np.ndarray
    xyz_m: np.ndarray
    sigma_px: np.ndarray | None
    dop: np.ndarray
    aop_deg: np.ndarray
    intensity: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    R: np.ndarray
    t: np.ndarray
    outlier: np.ndarray


def _small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    import cv2

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    r, _ = cv2.Rodrigues(axis * np.deg2rad(rng.uniform(0.5, max_deg)))
    return np.asarray(r)


def _points_in_view(rng: np.random.Generator, n: int, k: np.ndarray, dist: np.ndarray,
                    size: tuple[int, int], depth_m: tuple[float, float]) -> np.ndarray:
    """n camera-frame points (N, 3) at uniform depth in ``depth_m`` that land in the image."""
    import cv2

    w, h = size
    # Directions over a cone wider than the view, kept where they land in the image: no
    # undistortion needed, so the truth does not lean on the code under test.
    x_cam = np.empty((0, 3))
    while len(x_cam) < n:
        z = rng.uniform(*depth_m, 4 * n)
        xy = rng.uniform(-1.0, 1.0, (4 * n, 2)) * (np.array([w, h]) / np.diag(k)[:2])
        cand = np.column_stack([xy * z[:, None], z])
        uvc, _ = cv2.projectPoints(cand.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, dist)
        uvc = uvc.reshape(-1, 2)
        inside = (uvc[:, 0] >= 0) & (uvc[:, 0] <= w - 1) & (uvc[:, 1] >= 0) & (uvc[:, 1] <= h - 1)
        x_cam = np.vstack([x_cam, cand[inside]])
    return x_cam[:n]


def calibration_pairs(
    seed: int | np.random.Generator,
    *,
    n_pairs: int = 200,
    pixel_sigma_px: float = 1.0,
    range_sigma_m: float = 0.02,
    outlier_fraction: float = 0.10,
    depth_m: tuple[float, float] = (3.0, 12.0),
    walk_m_per_decade: float = -0.01,
    K: np.ndarray | None = None,
    dist: np.ndarray | None = None,
    size: tuple[int, int] | None = None,
    t_m: np.ndarray | None = None,
) -> PairStimulus:
    """Pairs from a known camera and LiDAR pose, with the errors of the module docstring.

    Each point is drawn in a direction that lands in the image and at a uniform camera depth in
    ``depth_m``, put into the LiDAR frame with the true pose (R a turn of 0.5–3° off the axes'
    swap, t ``t_m``), then moved along its LiDAR ray by the range error (Gaussian
    ``range_sigma_m`` plus a time-walk of ``walk_m_per_decade`` per decade of the reflectivity
    byte). Labelled pixels are the true projections (OpenCV's ``projectPoints``) plus Gaussian
    ``pixel_sigma_px`` per axis; outliers get a uniform pixel at least 20 px away. DoP, AoP and
    intensity are drawn uniformly (DoP ≤ 0.6). ``seed`` (or a generator) fixes everything.
    """
    import cv2

    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    k = K_TRUE if K is None else np.asarray(K, dtype=np.float64)
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    w, h = size or IMAGE_SIZE
    r_true = _small_rotation(rng, 3.0) @ R_AXES
    t_true = T_TRUE_M if t_m is None else np.asarray(t_m, dtype=np.float64)
    n = n_pairs
    x_cam = _points_in_view(rng, n, k, d, (w, h), depth_m)
    x_lidar = (x_cam - t_true) @ r_true  # Rᵀ·(x_cam − t), row-wise
    intensity = rng.integers(0, 256, n).astype(np.float64)
    dop = rng.uniform(0.0, 0.6, n)
    aop = rng.uniform(0.0, 180.0, n)
    ray = x_lidar / np.linalg.norm(x_lidar, axis=1, keepdims=True)
    walk = walk_m_per_decade * np.log10(1.0 + intensity)
    x_meas = x_lidar + ray * (rng.normal(0.0, range_sigma_m, n) + walk)[:, None]
    rvec, _ = cv2.Rodrigues(r_true)
    uv_true, _ = cv2.projectPoints(x_lidar.reshape(-1, 1, 3), rvec, t_true, k, d)
    uv = uv_true.reshape(-1, 2) + rng.normal(0.0, pixel_sigma_px, (n, 2))
    outlier = np.zeros(n, bool)
    outlier[rng.choice(n, round(outlier_fraction * n), replace=False)] = True
    for i in np.flatnonzero(outlier):
        while True:
            cand = np.array([rng.uniform(0, w - 1), rng.uniform(0, h - 1)])
            if np.hypot(*(cand - uv_true[i, 0])) >= MIN_OUTLIER_OFFSET_PX:
                uv[i] = cand
                break
    sigma = np.full(n, pixel_sigma_px) if pixel_sigma_px > 0 else None
    return PairStimulus(uv_px=uv, xyz_m=x_meas, sigma_px=sigma, dop=dop, aop_deg=aop,
                        intensity=intensity, K=k, dist=d, size=(w, h), R=r_true, t=t_true,
                        outlier=outlier)
