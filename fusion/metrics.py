"""The paper's evaluation of a LiDAR↔camera calibration on 2D–3D pairs.

For pair i with labelled pixel (u′ᵢ, v′ᵢ) and LiDAR point projected to (uᵢ, vᵢ):

- reprojection error eᵢ = √((uᵢ − u′ᵢ)² + (vᵢ − v′ᵢ)²), pixels;
- matching rate R = N_correct / N_total, a pair being correct when eᵢ ≤ τ (τ = 3 px by default;
  the paper never states its threshold, so τ is always reported with R);
- E_avg = mean eᵢ, E_max = max eᵢ (paper eqs. 9–10), in pixels and in millimetres, where the metric
  error is the distance between the LiDAR point (in the camera frame) and the ray through the
  labelled pixel, taken at the point's depth: the point on the ray with the same Z.

A pair that cannot be projected (behind the camera) counts as incorrect and is left out of the
averages; ``n_unprojected`` says how many.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.camera import Camera, backproject

DEFAULT_TAU_PX = 3.0


@dataclass(frozen=True)
class MatchMetrics:
    """Matching rate and errors over a set of pairs.

    matching_rate : fraction in [0, 1] of pairs with error ≤ tau_px.
    tau_px : the threshold used, pixels.
    e_avg_px, e_max_px : mean and max reprojection error, pixels.
    e_avg_mm, e_max_mm : mean and max metric error at the point's depth, millimetres.
    n : pairs evaluated; n_unprojected : of those, pairs behind the camera.
    """

    matching_rate: float
    tau_px: float
    e_avg_px: float
    e_max_px: float
    e_avg_mm: float
    e_max_mm: float
    n: int
    n_unprojected: int = 0


def reprojection_errors(uv_labelled_px: np.ndarray, uv_projected_px: np.ndarray) -> np.ndarray:
    """Euclidean pixel distance per pair, shape (N,), NaN where the projection is NaN."""
    a = np.asarray(uv_labelled_px, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(uv_projected_px, dtype=np.float64).reshape(-1, 2)
    if a.shape != b.shape:
        raise ValueError(f"uv_projected_px has shape {b.shape}, uv_labelled_px has {a.shape}")
    return np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])


def errors_mm(uv_labelled_px: np.ndarray, xyz_cam_m: np.ndarray, camera: Camera) -> np.ndarray:
    """Distance (mm) between each point and the labelled pixel's ray, at the point's depth.

    Parameters
    ----------
    uv_labelled_px : ndarray (N, 2), pixels.
    xyz_cam_m : ndarray (N, 3), metres, camera frame (x_cam = R·x_lidar + t).
    camera : intrinsics (the ray goes through the undistorted pixel).

    Returns
    -------
    ndarray (N,), millimetres; NaN for points with Z ≤ 0.
    """
    p = np.asarray(xyz_cam_m, dtype=np.float64).reshape(-1, 3)
    rays = backproject(uv_labelled_px, camera)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        on_ray = rays * (z / rays[:, 2])[:, None]
    d = np.linalg.norm(p - on_ray, axis=1) * 1e3
    return np.where(z > 0, d, np.nan)


def match_metrics(
    residual_px: np.ndarray, error_mm: np.ndarray, *, tau_px: float = DEFAULT_TAU_PX
) -> MatchMetrics:
    """:class:`MatchMetrics` from per-pair errors (NaN = unprojectable, counted incorrect)."""
    if not tau_px > 0:
        raise ValueError(f"tau_px must be > 0, got {tau_px!r}")
    r = np.asarray(residual_px, dtype=np.float64).ravel()
    e = np.asarray(error_mm, dtype=np.float64).ravel()
    if r.shape != e.shape:
        raise ValueError(f"error_mm has {e.size} values, residual_px has {r.size}")
    if r.size == 0:
        raise ValueError("residual_px: no pairs to evaluate")
    ok = np.isfinite(r) & np.isfinite(e)
    nan = float("nan")
    return MatchMetrics(
        matching_rate=float(np.count_nonzero(ok & (r <= tau_px)) / r.size),
        tau_px=float(tau_px),
        e_avg_px=float(r[ok].mean()) if ok.any() else nan,
        e_max_px=float(r[ok].max()) if ok.any() else nan,
        e_avg_mm=float(e[ok].mean()) if ok.any() else nan,
        e_max_mm=float(e[ok].max()) if ok.any() else nan,
        n=int(r.size),
        n_unprojected=int(np.count_nonzero(~ok)),
    )
