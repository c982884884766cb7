"""The hidden target's range, from geometry the LiDAR does see: the floor, and the pane.

Camera rays. A pixel (u, v) undistorted to (x', y') gives the ray o + s·d in the LiDAR frame with
o = −Rᵀt (the camera centre) and d = Rᵀ·(x', y', 1)/‖·‖ (x_cam = R·x_lidar + t).

The floor is the plane fitted to the LiDAR's floor returns in front of the glass (near-
horizontal, below the sensors, the most inliers); behind the glass the same plane goes on.

Two cases (the report says which):

* **contact** — the target's floor contact is in view (a glass door, a partition): the rays
  through its lowest image edge meet the floor plane at its footprint's front edge; ``range_m`` is
  the least horizontal (X–Y) distance from the LiDAR origin along that edge (where the edge's
  slope was too noisy to keep, the line through its middle along the pane). σ combines the edge's
  pixel uncertainty (the line's standard error, at least ``edge_floor_px``) through ∂r/∂v,
  the floor plane's height uncertainty through r/h, and a 5 mm floor.
* **bounds** — the contact is hidden (a sill, the image's edge): the ray through the target's
  lowest visible pixel enters behind the pane and meets the floor plane further on; the target
  stands on the floor in front of that point. ``range_interval_m`` = [where the ray crosses the
  pane, where it meets the floor], horizontal distances; ``range_m`` is None.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from fusion.cloud import Cloud, fit_plane_ransac
from fusion.fill import TargetBlob, inner_columns

log = logging.getLogger(__name__)

CONTACT = "contact"
BOUNDS = "bounds"


@dataclass(frozen=True)
class Floor:
    """plane : (4,) unit normal up (toward the sensors above it); sigma_h_m : height σ, m."""

    plane: np.ndarray
    sigma_h_m: float
    n_points: int


@dataclass(frozen=True)
class Target:
    """One ranged target (the ``target.json`` record; see :meth:`as_json`).

    range_m : horizontal distance to the nearest footprint point (None for bounds).
    range_sigma_m : its σ (None for bounds).
    range_interval_m : [near, far] horizontal distances.
    case : ``contact`` or ``bounds``.
    center_lidar : (3,) centre of the visible front face, metres (its depth is not seen).
    size_m : [w, h, d], metres; d is None (the camera sees the front face only); for bounds
        all None: how wide a target is depends on how far it is, and that is not known.
    contact_lidar : (M, 3) floor points along the lowest edge (contact) or the lowest sight
        line's floor point (bounds).
    width_interval_m : for bounds, [w_near, w_far]: the width across the line of sight its
        silhouette (front face and any side seen) would have at the near and at the far end of
        the range interval (None for contact).
    """

    range_m: float | None
    range_sigma_m: float | None
    range_interval_m: tuple[float, float]
    case: str
    center_lidar: np.ndarray
    size_m: tuple[float, float, float | None]
    contact_lidar: np.ndarray
    width_interval_m: tuple[float, float] | None = None

    def as_json(self) -> dict[str, object]:
        def r(x: float | None, n: int = 4) -> float | None:  # None for what is not known
            return None if x is None or not np.isfinite(x) else round(float(x), n)

        return {"range_m": r(self.range_m), "range_sigma_m": r(self.range_sigma_m),
                "range_interval_m": [r(v) for v in self.range_interval_m], "case": self.case,
                "center_lidar": [r(v) for v in self.center_lidar],
                "size_m": [r(v) for v in self.size_m],
                "width_interval_m": (None if self.width_interval_m is None
                                     else [r(v) for v in self.width_interval_m])}


def camera_rays(uv_px: np.ndarray, *, K: np.ndarray, dist: np.ndarray, R: np.ndarray,
                t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), unit directions (N, 3)) of the camera rays through pixels (N, 2), LiDAR
    frame."""
    import cv2

    uv = np.asarray(uv_px, float).reshape(-1, 1, 2)
    origin = -np.asarray(R, float).T @ np.asarray(t, float)
    if uv.shape[0] == 0:
        return origin, np.zeros((0, 3))
    und = cv2.undistortPoints(uv, np.asarray(K, float), np.asarray(dist, float).ravel(),
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40,
                                        1e-10)).reshape(-1, 2)
    d_cam = np.column_stack([und, np.ones(len(und))])
    d = d_cam @ np.asarray(R, float)  # Rᵀ·d_cam, row-wise
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return origin, d


def ray_plane(origin: np.ndarray, dirs: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Where rays meet a plane, (N, 3); NaN where parallel or behind the origin."""
    denom = dirs @ plane[:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -(origin @ plane[:3] + plane[3]) / denom
    s = np.where(np.isfinite(s) & (s > 0), s, np.nan)
    return origin + dirs * s[:, None]


def fit_floor(cloud: Cloud, *, below_m: float = -0.3, max_range_m: float | None = None,
              seed: int = 0) -> Floor | None:
    """The floor: the near-horizontal plane with most LiDAR points below ``below_m`` (Z),
    within ``max_range_m`` horizontally (in front of the glass)."""
    xyz = cloud.xyz_m
    keep = xyz[:, 2] < below_m
    if max_range_m is not None:
        keep &= np.hypot(xyz[:, 0], xyz[:, 1]) < max_range_m
    pts = xyz[keep]
    plane, inl = fit_plane_ransac(pts, distance_m=0.03, iterations=300, seed=seed,
                                  normal_hint=np.array([0.0, 0.0, 1.0]), max_angle_deg=10.0)
    if not np.all(np.isfinite(plane)) or inl.size < 50:
        return None
    res = pts[inl] @ plane[:3] + plane[3]
    # The height's σ: the mean residual's standard error, with a 2 mm floor for the LiDAR's
    # walk on grazing returns (not averaged away).
    sig = float(max(np.std(res) / np.sqrt(inl.size), 0.002))
    return Floor(plane, sig, int(inl.size))


def range_target(blob: TargetBlob, floor: Floor, pane_plane: np.ndarray | None, *,
                 K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray,
                 edge_floor_px: float = 0.3) -> Target | None:
    """Range the segmented target (module docstring: contact or bounds)."""
    u0, u1 = blob.u_range
    us = np.arange(u0, u1 + 1, dtype=float)
    line = blob.bottom_line
    if blob.edge is not None and blob.edge.slope_dropped and not blob.touches_bottom:
        # The edge's slope was too noisy to keep: the foot is taken to run along the pane (a
        # target stands square to the wall it is behind), a line the camera's roll and the
        # lens tilt in the image off its centre; level there, it is nearer than the foot at
        # one end and farther at the other, and the range, its nearest point, comes out long.
        u_mid = 0.5 * (u0 + u1)
        v_mid = float(np.polyval(line, u_mid))
        a = _along_slope(u_mid, v_mid, floor, pane_plane, K=K, dist=dist, R=R, t=t)
        if a is not None:
            line = np.array([a, v_mid - a * u_mid])
    vs = np.polyval(line, us)
    origin, d = camera_rays(np.column_stack([us, vs]), K=K, dist=dist, R=R, t=t)
    floor_pts = ray_plane(origin, d, floor.plane)
    if not np.all(np.isfinite(floor_pts)):
        log.info("the target's lowest edge does not look down onto the floor")
        return None
    horiz = np.hypot(floor_pts[:, 0], floor_pts[:, 1])
    if blob.touches_bottom:
        return _bounds(blob, floor, pane_plane, origin, d, floor_pts, horiz)
    i = int(np.argmin(horiz))
    r = float(horiz[i])
    # ∂r/∂v at the nearest point: the same ray one pixel lower.
    _, d1 = camera_rays(np.array([[us[i], vs[i] + 1.0]]), K=K, dist=dist, R=R, t=t)
    p1 = ray_plane(origin, d1, floor.plane)[0]
    dr_dv = abs(float(np.hypot(p1[0], p1[1])) - r)
    if blob.edge is not None:  # its σ from the column groups' scatter: grows with the noise
        sigma_v = max(blob.edge.sigma_v_px(float(us[i])), edge_floor_px)
    else:
        sigma_v = max(blob.bottom_rms_px / np.sqrt(max(blob.bottom_n, 1)), edge_floor_px)
    h_cam = float(origin @ floor.plane[:3] + floor.plane[3])
    sigma = float(np.sqrt((dr_dv * sigma_v) ** 2 + (r * floor.sigma_h_m / h_cam) ** 2
                          + 0.005 ** 2))
    # The face spans the blob's inner columns, not the foot edge's: at 10⁻³ lx the step at the
    # foot is found on part of them only (door-cart-wide seed 7: columns 257-348 of 267-459).
    face_pts = floor_pts
    if blob.mask.any():
        ends_u = np.asarray(inner_columns(blob.mask), float)
        o_e, d_e = camera_rays(np.column_stack([ends_u, np.polyval(line, ends_u)]), K=K,
                               dist=dist, R=R, t=t)
        ends = ray_plane(o_e, d_e, floor.plane)
        face_pts = ends if np.all(np.isfinite(ends)) else floor_pts
    center, size = _front_face(blob, floor, origin, face_pts, K=K, dist=dist, R=R, t=t)
    return Target(r, sigma, (r - 2 * sigma, r + 2 * sigma), CONTACT, center, size, floor_pts)


def _along_slope(u: float, v: float, floor: Floor, pane_plane: np.ndarray | None, *,
                 K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray,
                 half_m: float = 0.2) -> float | None:
    """dv/du in the image of a floor line through pixel (u, v)'s floor point, along the pane
    (square to the camera's line of sight there where no pane is known), ``half_m`` either
    side; None where it cannot be drawn."""
    from fusion.projection import project_points

    origin, d = camera_rays(np.array([[u, v]]), K=K, dist=dist, R=R, t=t)
    p = ray_plane(origin, d, floor.plane)[0]
    sight = p[:2] - origin[:2]
    if not np.all(np.isfinite(p)) or np.hypot(*sight) < 1e-6:
        return None
    n = floor.plane[:3]
    if pane_plane is not None and np.linalg.norm(np.cross(pane_plane[:3], n)) > 0.5:
        across = np.cross(pane_plane[:3], n)
    else:
        across = np.array([-sight[1], sight[0], 0.0])
    across = across - (across @ n) * n  # along the floor
    across /= np.linalg.norm(across)
    uv, _ = project_points(np.stack([p - half_m * across, p + half_m * across]), K, dist, R, t)
    du = float(uv[1, 0] - uv[0, 0])
    if not np.all(np.isfinite(uv)) or abs(du) < 1e-6:
        return None
    return float(uv[1, 1] - uv[0, 1]) / du


def _bounds(blob: TargetBlob, floor: Floor, pane_plane: np.ndarray | None, origin: np.ndarray,
            d: np.ndarray, floor_pts: np.ndarray, horiz: np.ndarray) -> Target:
    i = int(np.argmax(horiz))  # the lowest sight line that still ends on the target
    far = float(horiz[i])
    near = float(np.hypot(*origin[:2]))
    near_pt = None
    if pane_plane is not None:
        p = ray_plane(origin, d[i : i + 1], pane_plane)[0]
        if np.all(np.isfinite(p)):
            near, near_pt = float(np.hypot(p[0], p[1])), p
    # Its centre: on the bearing of the blob's middle, halfway through the interval (its
    # height is not known: the foot is hidden).
    bearing = floor_pts[len(floor_pts) // 2, :2]
    bearing = bearing / max(float(np.hypot(*bearing)), 1e-9)
    center = np.append(bearing * 0.5 * (near + far), float("nan"))
    # The width the blob's columns span scales with the distance from the camera: where the
    # floor points lie it is the chord between the end ones (the inner 80 % of the blob).
    cam = origin[:2]
    at_floor_m = float(np.mean(np.hypot(*(floor_pts[:, :2] - cam).T)))
    w_floor = float(np.linalg.norm(floor_pts[-1, :2] - floor_pts[0, :2]) / 0.8)
    d_near = float(np.hypot(*(near_pt[:2] - cam))) if near_pt is not None else 0.0
    d_far = float(np.hypot(*(floor_pts[i, :2] - cam)))
    widths = (w_floor * d_near / at_floor_m, w_floor * d_far / at_floor_m)
    nan = float("nan")
    return Target(None, None, (near, far), BOUNDS, center, (nan, nan, None),
                  floor_pts[i : i + 1], widths)


def _front_face(blob: TargetBlob, floor: Floor, origin: np.ndarray, floor_pts: np.ndarray, *,
                K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray
                ) -> tuple[np.ndarray, tuple[float, float, float | None]]:
    """Centre and [w, h, None] of the front face standing on the contact line."""
    a, b = floor_pts[0], floor_pts[-1]
    # The fitted columns are the inner 80 % of the blob: its full width is 1/0.8 of theirs.
    along = (b - a) / 0.8
    mid = 0.5 * (a + b)
    up = floor.plane[:3]
    n = np.cross(along, up)
    n /= np.linalg.norm(n)
    face = np.append(n, -n @ mid)
    u_mid = 0.5 * (blob.u_range[0] + blob.u_range[1])
    _, dt = camera_rays(np.array([[u_mid, blob.top_v]]), K=K, dist=dist, R=R, t=t)
    top = ray_plane(origin, dt, face)[0]
    height = float(top @ up + floor.plane[3]) if np.all(np.isfinite(top)) else float("nan")
    center = mid + up * height / 2
    return center, (float(np.linalg.norm(along)), height, None)
