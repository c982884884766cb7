"""The paper's M_polar read as a second depth model (``paper-polar``): depth from polarization.

The paper (NOTES.md step 5) fits a mapping M_polar on Fᵢ = [Xᵢ, Yᵢ, Zᵢ, DoPᵢ, AoPᵢ, Iᵢ, 1] and
"inverts" it to turn the polarization image into 3D points where the LiDAR has none. It does not
say how depth is fixed at such a pixel. The calibration's reading of M_polar
(:mod:`fusion.calibration.model`) is a range correction δr(DoP, AoP, I) along each LiDAR ray: it
corrects a range that exists, and at a pixel with no return there is none to correct, while the
pixel's (u, v) and M_polar's two projective equations leave the point's depth along its camera
ray free. The one reading that gives depth from the paper's features alone, and the one used
here, is their least-squares inversion taken literally: a linear regression of depth on the
features, learnt where the LiDAR does measure depth, applied where it does not.

* **Training points:** the LiDAR points the camera sees (coloured, not hidden, not the pane's
  own returns) whose pixels lie within ``reach_px`` of the pane's image footprint — the wall,
  frame and floor around the pane, the surfaces the pane's view is set in. Their target is
  the distance from the camera centre to the point, d (metres).
* **Features:** [1, DoP, AoP/180°, S0/255] (:func:`fusion.calibration.model.range_features`),
  from the filtered Stokes maps at the pixel. The paper's Iᵢ is the LiDAR's echo intensity;
  behind the glass there is no echo, so the camera's S0 stands in its place (the same feature
  on both sides of the pane, or the regression could not be applied behind it).
* **Fit:** ordinary least squares, d = F·c. Its per-pixel σ is the prediction's standard error,
  s·√(1 + fᵀ(FᵀF)⁻¹f), with s the residuals' standard deviation.
* **The target:** each target pixel (every ``step_px``) is put on its camera ray at the
  predicted depth; ``range_m`` is the median horizontal (X–Y) distance of those points from
  the LiDAR origin, its σ the median per-pixel σ. The σ is not divided by √M: the M pixels
  share one regression, whose error at the target (its extrapolation behind the pane) is one
  error, not M independent ones.

What to expect, and what the tests measure: depth is not a function of polarization. The
regression learns the depth of the pane's surround from features that barely vary with it, so
behind the glass it answers about the surround's depth, not the target's. That does not hinge
on ``reach_px``: on glass-door seed 0 (10⁻² lx, the cart's foot at 4.73 m) the median depth
given to the cart's pixels is 3.63, 3.38 and 2.95 m for 40, 80 and 160 px, 3.04 m trained on
the whole view (R² 0.02–0.28).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from fusion.calibration.model import range_features
from fusion.ranging import Target

log = logging.getLogger(__name__)

PAPER_POLAR = "paper-polar"


@dataclass(frozen=True)
class PolarDepth:
    """The fitted regression d = F·coef (module docstring).

    coef : (4,) metres per feature [1, DoP, AoP/180°, S0/255].
    inv_gram : (4, 4) (FᵀF)⁻¹ of the training features.
    sigma_m : the residuals' standard deviation, metres.
    n_points : training points. r2 : the share of the depths' variance the features explain.
    depth_span_m : (min, max) of the training depths, metres.
    """

    coef: np.ndarray
    inv_gram: np.ndarray
    sigma_m: float
    n_points: int
    r2: float
    depth_span_m: tuple[float, float]

    def predict(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(depth, its σ) per row of ``features`` (N, 4), metres."""
        f = np.asarray(features, np.float64)
        lev = np.einsum("ni,ij,nj->n", f, self.inv_gram, f)
        return f @ self.coef, self.sigma_m * np.sqrt(1.0 + np.maximum(lev, 0.0))

    def as_json(self) -> dict[str, object]:
        return {"coef_m": np.round(self.coef, 5).tolist(),
                "features": ["1", "DoP", "AoP/180", "S0/255"], "sigma_m": round(self.sigma_m, 4),
                "points": self.n_points, "r2": round(self.r2, 4),
                "depth_span_m": [round(v, 4) for v in self.depth_span_m]}


def _near_footprint(uv_px: np.ndarray, footprint: np.ndarray, reach_px: int) -> np.ndarray:
    """(N,) bool: the pixel lies within ``reach_px`` of ``footprint`` (inside it included)."""
    import cv2

    h, w = footprint.shape
    k = 2 * reach_px + 1
    near = cv2.dilate(footprint.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    uv = np.nan_to_num(np.asarray(uv_px, float), nan=-1.0)
    u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.zeros(len(uv), bool)
    out[inside] = near[v[inside], u[inside]]
    return out


def fit_polar_depth(xyz_lidar_m: np.ndarray, uv_px: np.ndarray, visible: np.ndarray,
                    dop: np.ndarray, aop_deg: np.ndarray, s0: np.ndarray, *,
                    camera_origin: np.ndarray, footprint: np.ndarray, exclude: np.ndarray,
                    reach_px: int = 80, min_points: int = 50) -> PolarDepth | None:
    """Fit the regression on the LiDAR points around the pane (module docstring).

    Parameters
    ----------
    xyz_lidar_m : (N, 3) LiDAR points; uv_px : (N, 2) their pixels; visible : (N,) bool, seen
        by the camera; dop, aop_deg, s0 : (N,) the maps' values at them.
    camera_origin : (3,) the camera centre in the LiDAR frame.
    footprint : (H, W) bool, the pane's image footprint. exclude : (N,) bool, the pane's own
        points (the camera sees through them).

    Returns None with fewer than ``min_points`` training points.
    """
    sel = (np.asarray(visible, bool) & ~np.asarray(exclude, bool)
           & np.isfinite(dop) & np.isfinite(aop_deg) & np.isfinite(s0)
           & _near_footprint(uv_px, footprint, reach_px))
    n = int(sel.sum())
    if n < min_points:
        log.info("paper-polar: %d LiDAR points around the pane, %d needed", n, min_points)
        return None
    F = range_features(dop[sel], aop_deg[sel], s0[sel], source="paper-polar")
    d = np.linalg.norm(np.asarray(xyz_lidar_m, float)[sel] - np.asarray(camera_origin), axis=1)
    gram = F.T @ F
    try:
        inv = np.linalg.inv(gram)
    except np.linalg.LinAlgError:
        return None
    coef = inv @ (F.T @ d)
    res = d - F @ coef
    sigma = float(np.sqrt(res @ res / max(n - F.shape[1], 1)))
    var = float(np.var(d))
    r2 = 1.0 - float(np.var(res)) / var if var > 0 else 0.0
    return PolarDepth(coef, inv, sigma, n, r2, (float(d.min()), float(d.max())))


@dataclass(frozen=True)
class PolarPoints:
    """Target pixels put at the regression's depth: xyz (M, 3) LiDAR frame, sigma_m (M,) each
    point's depth σ, uv (M, 2) their pixels."""

    xyz_m: np.ndarray
    sigma_m: np.ndarray
    uv_px: np.ndarray


def polar_points(model: PolarDepth, uv_px: np.ndarray, dop_map: np.ndarray,
                 aop_map: np.ndarray, s0_map: np.ndarray, origin: np.ndarray,
                 rays: np.ndarray) -> PolarPoints:
    """Each pixel (M, 2) with camera ray ``rays`` (M, 3) from ``origin`` put at the depth the
    regression gives its features (read from the (H, W) maps); pixels whose features are not
    finite are left out."""
    u = np.asarray(uv_px[:, 0], np.int64)
    v = np.asarray(uv_px[:, 1], np.int64)
    dop, aop, s0 = dop_map[v, u], aop_map[v, u], s0_map[v, u]
    ok = np.isfinite(dop) & np.isfinite(aop) & np.isfinite(s0)
    depth, sig = model.predict(range_features(dop[ok], aop[ok], s0[ok], source="paper-polar"))
    pos = depth > 0  # a regression can answer a depth behind the camera
    xyz = np.asarray(origin)[None, :] + rays[ok][pos] * depth[pos, None]
    return PolarPoints(xyz, sig[pos], np.asarray(uv_px)[ok][pos])


def polar_range(pts: PolarPoints) -> tuple[float, float, np.ndarray, tuple[float, float]] | None:
    """(range_m, its σ, the centre (3,), [w, h]) of the target from its points (module
    docstring); None without points. The width is the 5–95 % spread across the line of sight,
    the height the same spread in Z, both over 0.9."""
    if pts.xyz_m.shape[0] == 0:
        return None
    xyz = pts.xyz_m
    horiz = np.hypot(xyz[:, 0], xyz[:, 1])
    r = float(np.median(horiz))
    center = np.median(xyz, axis=0)
    sight = center[:2] / max(float(np.hypot(*center[:2])), 1e-9)
    across = xyz[:, 0] * -sight[1] + xyz[:, 1] * sight[0]
    w = float(np.subtract(*np.percentile(across, [95, 5]))) / 0.9
    h = float(np.subtract(*np.percentile(xyz[:, 2], [95, 5]))) / 0.9
    return r, float(np.median(pts.sigma_m)), center, (w, h)


def polar_target(model: PolarDepth, uv_px: np.ndarray, origin: np.ndarray, rays: np.ndarray, *,
                 dop: np.ndarray, aop_deg: np.ndarray, s0: np.ndarray
                 ) -> tuple[Target, PolarPoints] | None:
    """The target ranged by the regression from its pixels ``uv_px`` (M, 2) and their camera
    rays (``origin`` (3,), ``rays`` (M, 3)) on the (H, W) maps; None without a usable pixel.
    Its ``range_interval_m`` is range ± 2σ, its ``contact_lidar`` the pixels' points."""
    pts = polar_points(model, uv_px, dop, aop_deg, s0, origin, rays)
    got = polar_range(pts)
    if got is None:
        return None
    r, sig, center, (w, h) = got
    return Target(r, sig, (r - 2 * sig, r + 2 * sig), PAPER_POLAR, center, (w, h, None),
                  pts.xyz_m), pts
