"""The vendor SDK's far-range angle correction for ML30S+ frames (spec §3.3), off by default.

The SDK's main branch bends the azimuth and elevation of every point at 3 m or more of a
single-echo ML30S+ frame by a small amount that depends on the laser (one of four offset vectors
R0…R3, by slot) and, for FOVs 1, 2, 5 and 6, on the position along the scan line. The vendor's
ROS driver and its newer SDK leave it out; turn it on only for parity with the SDK's output.
"""

from __future__ import annotations

import numpy as np

from drivers.ml30s.calibration import unit_vectors_rad

NEAR_LIMIT_M = 3.0
# Offset vectors, metres, one per slot of a 4-slot group.
R = np.array(
    [
        [0.0433094, -0.016089, 0.0151864],
        [0.0398198, -0.0177786, -0.0101136],
        [-0.0398198, -0.0177786, -0.0101136],
        [-0.0433094, -0.016089, 0.0151864],
    ]
)
SIGN = np.array([1.0, 1.0, -1.0, -1.0])
RATIO = np.array([0, 0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1, 1, 1, 1, 1], dtype=float)
POINTS_PER_GROUP = 4
GROUPS_PER_LINE = 80


def plus_far_correction(
    distance_m: np.ndarray,
    azimuth_rad: np.ndarray,
    elevation_rad: np.ndarray,
    fov: np.ndarray,
    *,
    per_group: int = POINTS_PER_GROUP,
) -> np.ndarray:
    """XYZ of an ML30S+ single-echo frame with the SDK's far-range correction.

    Parameters
    ----------
    distance_m : (N,) float64, metres, in packet order (N = 51,200).
    azimuth_rad, elevation_rad : (N,) float64, each slot's table angles, radians.
    fov : (N,) int, each slot's field of view.
    per_group : points per group: 4 in normal mode, 8 in the B1 EP1 mode.

    Returns
    -------
    (N, 3) float64, metres; points nearer than 3 m are exactly the uncorrected ones.
    """
    d = np.asarray(distance_m, dtype=np.float64)
    n = d.shape[0]
    i = np.arange(n)
    if per_group not in (4, 8):
        raise ValueError(f"per_group={per_group}: expected 4 (normal) or 8 (EP1)")
    g_idx, m = i // per_group, (i % per_group) % 4
    xyz = d[:, None] * unit_vectors_rad(azimuth_rad, elevation_rad)
    far = d >= NEAR_LIMIT_M
    rm = R[m]
    rn = np.linalg.norm(rm, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos_t = np.einsum("ij,ij->i", rm, xyz) / (rn * d)
        theta = np.arccos(np.clip(cos_t, -1.0, 1.0))
        common = SIGN[m] * rn * (0.5 - 1.0 / d) * np.sin(theta)
    q = g_idx % GROUPS_PER_LINE
    q = np.where((g_idx // GROUPS_PER_LINE) % 2 == 1, GROUPS_PER_LINE - 1 - q, q)
    b = q // 5
    ratio = np.ones(n)
    ratio = np.where(np.isin(fov, (1, 5)), RATIO[b], ratio)
    ratio = np.where(np.isin(fov, (2, 6)), RATIO[15 - b], ratio)
    common = np.where(far, common * ratio, 0.0)
    azi = azimuth_rad + common * np.cos(elevation_rad)
    ele = elevation_rad + common * np.sin(elevation_rad)
    out = d[:, None] * unit_vectors_rad(azi, ele)
    return np.where(far[:, None], out, xyz)
