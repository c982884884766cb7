"""The pane's outline seen by the camera: the LiDAR's corners refined where the camera sees
through the pane.

The LiDAR places each side of the visible pane between its last pane beam and the first beam
beside it (a few cm apart at 3.5 m); the camera, a few mm per pixel there, sees the same outline
as a step in S0 — the lit wall or frame on one side, the scene behind the glass (through a pane
that passes 90 % or less) on the other. That step is the camera seeing through the pane, and
where it stands out it moves the side: each side's projection is searched across for the step
(:func:`fusion.footedge.step_fit`, a blurred step over a linear trend, with its σ) in four
stretches along it; each stretch's edge pixel is cast back along the camera's ray onto the
surface that makes the outline (the LiDAR's points just beside the side: the pane's own plane
for a flush frame, the wall in front for a pane seen through an opening), and from there along
the LiDAR's sight line onto the pane's plane — the outline as the LiDAR sees it, as the truth
gives it. A side with no clear step (a door's foot on a floor that goes on behind the glass, a
pane behind an object) keeps the LiDAR's line.

Frames: LiDAR (X right, Y forward, Z up), metres; pane coordinates as in :mod:`fusion.glass`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from fusion.footedge import step_fit
from fusion.glass import beam_on_plane, pane_axes

log = logging.getLogger(__name__)

SIDES = ("bottom", "right", "top", "left")  # corners (0→1), (1→2), (2→3), (3→0)


@dataclass(frozen=True)
class PaneOutline:
    """corners_lidar : (4, 3) refined corners, metres. seen : per side, whether the camera's step
    moved it. step_sigma : per side, the step's contrast over its noise (the see-through
    check; 0 where not measured). shift_m : per side, how far the side moved (mean), metres."""

    corners_lidar: np.ndarray
    seen: tuple[bool, bool, bool, bool]
    step_sigma: tuple[float, float, float, float]
    shift_m: tuple[float, float, float, float]

    def as_json(self) -> dict[str, object]:
        return {"sides": list(SIDES), "camera_sees_step": list(self.seen),
                "step_sigma": [round(v, 1) for v in self.step_sigma],
                "shift_m": [round(v, 4) for v in self.shift_m]}


def _project(pts: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray
             ) -> np.ndarray:
    import cv2

    uv, _ = cv2.projectPoints(np.asarray(pts, np.float64).reshape(-1, 1, 3),
                              cv2.Rodrigues(np.asarray(R, np.float64))[0],
                              np.asarray(t, np.float64), np.asarray(K, np.float64),
                              np.asarray(dist, np.float64).ravel())
    return uv.reshape(-1, 2)


def _rays(uv: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    from fusion.ranging import camera_rays

    return camera_rays(uv, K=K, dist=dist, R=R, t=t)


def _occluder_offset(xyz: np.ndarray, plane: np.ndarray, q_out: np.ndarray, a: np.ndarray,
                     b: np.ndarray, u_ax: np.ndarray, v_ax: np.ndarray) -> float | None:
    """Signed distance (toward the sensors) from the pane's plane of the LiDAR points just
    outside the side a→b (pane coordinates), median; None where they are not one surface."""
    d = b - a
    length = float(np.hypot(*d))
    n_out = np.array([d[1], -d[0]]) / length  # the quad runs counter-clockwise: right is out
    rel = q_out - a
    along = rel @ d / length
    across = rel @ n_out
    near = (along > 0.15 * length) & (along < 0.85 * length) & (across > 0) & (across < 0.1)
    if near.sum() < 5:
        return None
    off = xyz[near] @ plane[:3] + plane[3]
    if float(np.subtract(*np.percentile(off, [75, 25]))) > 0.05 or not -0.01 < np.median(off) < 1.0:
        return None  # a floor, or a wall and something else: no one edge
    return float(np.median(off))


def refine_outline(corners_lidar: np.ndarray, plane: np.ndarray, s0: np.ndarray,
                   xyz_lidar: np.ndarray, *, K: np.ndarray, dist: np.ndarray, R: np.ndarray,
                   t: np.ndarray, reach_px: int = 14, min_step_sigma: float = 8.0,
                   max_sigma_px: float = 1.0, n_stretches: int = 4) -> PaneOutline:
    """Refine the pane's 4 visible corners with the camera (module docstring).

    corners_lidar : (4, 3) metres (bottom-left, bottom-right, top-right, top-left).
    plane : (4,) the pane's plane, normal toward the sensors. s0 : (H, W) S0, DN, smoothed.
    xyz_lidar : (N, 3) the LiDAR cloud, metres (the outline's occluders are found in it).
    """
    corners = np.asarray(corners_lidar, float)
    u_ax, v_ax = pane_axes(plane[:3])
    q = np.column_stack([corners @ u_ax, corners @ v_ax])
    # The outline's occluders stand on the pane or up to a metre in front of it.
    off = xyz_lidar @ plane[:3] + plane[3]
    xyz = xyz_lidar[(off > -0.05) & (off < 1.05)]
    on = beam_on_plane(xyz / np.linalg.norm(xyz, axis=1, keepdims=True), plane)
    ok = np.all(np.isfinite(on), axis=1)
    q_out, xyz = np.column_stack([on[ok] @ u_ax, on[ok] @ v_ax]), xyz[ok]
    img = np.ascontiguousarray(np.nan_to_num(s0).astype(np.float32))
    w_pt = -plane[3] * plane[:3]
    lines, seen, snr, shift = [], [], [], []
    for i in range(4):
        a, b = q[i], q[(i + 1) % 4]
        line = _side(a, b, i)
        off = _occluder_offset(xyz, plane, q_out, a, b, u_ax, v_ax)
        res = None if off is None else _side_from_image(
            img, a, b, off, plane, u_ax, v_ax, w_pt, K=K, dist=dist, R=R, t=t,
            reach_px=reach_px, n_stretches=n_stretches)
        if res is not None and res[1] >= min_step_sigma and res[2] <= max_sigma_px:
            new = _fit_side(res[0], i)
            if new is not None:
                lines.append(new)
                seen.append(True)
                snr.append(res[1])
                mid = 0.5 * (a + b)
                shift.append(_dist_to_line(mid, new, i) - _dist_to_line(mid, line, i))
                continue
        lines.append(line)
        seen.append(False)
        snr.append(0.0 if res is None else res[1])
        shift.append(0.0)
    qc = [_meet(lines[3], lines[0]), _meet(lines[1], lines[0]), _meet(lines[1], lines[2]),
          _meet(lines[3], lines[2])]
    out = np.array([w_pt + (u - w_pt @ u_ax) * u_ax + (v - w_pt @ v_ax) * v_ax for u, v in qc])
    if not np.all(np.isfinite(out)) or np.max(np.linalg.norm(out - corners, axis=1)) > 0.1:
        log.info("camera outline disagrees with the LiDAR's by > 10 cm: the LiDAR's stands")
        return PaneOutline(corners, (False,) * 4, tuple(snr), (0.0,) * 4)  # type: ignore[arg-type]
    return PaneOutline(out, tuple(seen), tuple(snr), tuple(shift))  # type: ignore[arg-type]


def _side(a: np.ndarray, b: np.ndarray, i: int) -> np.ndarray:
    """The side through a, b: bottom/top as v = c·u + d, left/right as u = c·v + d."""
    if i in (0, 2):
        c = (b[1] - a[1]) / (b[0] - a[0])
        return np.array([c, a[1] - c * a[0]])
    c = (b[0] - a[0]) / (b[1] - a[1])
    return np.array([c, a[0] - c * a[1]])


def _fit_side(pts: np.ndarray, i: int) -> np.ndarray | None:
    if pts.shape[0] < 3:
        return None
    x, y = (pts[:, 0], pts[:, 1]) if i in (0, 2) else (pts[:, 1], pts[:, 0])
    return np.polyfit(x, y, 1)


def _dist_to_line(p: np.ndarray, line: np.ndarray, i: int) -> float:
    if i in (0, 2):
        return float(p[1] - np.polyval(line, p[0]))
    return float(p[0] - np.polyval(line, p[1]))


def _meet(side: np.ndarray, bottom_top: np.ndarray) -> tuple[float, float]:
    """Intersection of u = a·v + b (a side) with v = c·u + d (bottom or top)."""
    a, b = side
    c, d = bottom_top
    v = (c * b + d) / (1 - c * a)
    return float(a * v + b), float(v)


def _side_from_image(img: np.ndarray, a: np.ndarray, b: np.ndarray, off_m: float,
                     plane: np.ndarray, u_ax: np.ndarray, v_ax: np.ndarray, w_pt: np.ndarray,
                     *, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray,
                     reach_px: int, n_stretches: int
                     ) -> tuple[np.ndarray, float, float] | None:
    """The side a→b found in the image: (points on the pane's plane in pane coordinates (M, 2),
    the weakest stretch's step over its noise, the largest stretch σ in pixels)."""
    import cv2

    occ = plane.copy()
    occ[3] -= off_m  # the occluding surface, parallel to the pane, off_m nearer the sensors
    s = np.linspace(0.15, 0.85, 8 * n_stretches)
    qs = a[None, :] + s[:, None] * (b - a)[None, :]
    on_pane = w_pt + (qs[:, :1] - w_pt @ u_ax) * u_ax + (qs[:, 1:] - w_pt @ v_ax) * v_ax
    # The LiDAR's sight line through the side's point, on the occluder: what the camera sees.
    on_occ = beam_on_plane(on_pane / np.linalg.norm(on_pane, axis=1, keepdims=True), occ)
    if not np.all(np.isfinite(on_occ)):
        return None
    uv = _project(on_occ, K, dist, R, t)
    h, w = img.shape
    if np.any(uv < reach_px + 2) or np.any(uv[:, 0] > w - reach_px - 3) \
            or np.any(uv[:, 1] > h - reach_px - 3):
        return None
    d_img = uv[-1] - uv[0]
    n_img = np.array([-d_img[1], d_img[0]]) / np.linalg.norm(d_img)
    offs = np.arange(-reach_px, reach_px + 1, dtype=np.float32)
    mx = (uv[:, 0:1] + offs[None, :] * n_img[0]).astype(np.float32)
    my = (uv[:, 1:2] + offs[None, :] * n_img[1]).astype(np.float32)
    prof = cv2.remap(img, mx, my, cv2.INTER_LINEAR)  # (samples, offsets)
    pts, worst, sig_max = [], np.inf, 0.0
    for idx in np.array_split(np.arange(s.size), n_stretches):
        p = prof[idx].mean(axis=0).astype(np.float64)
        fit = step_fit(p, float(reach_px), reach_px=reach_px, blur_px=1.6, margin_px=3)
        if fit is None:
            return None
        e, sd, c_sigma = fit
        worst, sig_max = min(worst, c_sigma), max(sig_max, sd)
        k = int(np.mean(idx))
        px = uv[k] + (e - reach_px) * n_img
        o, dr = _rays(px[None, :], K, dist, R, t)
        hit = o + dr[0] * (-(o @ occ[:3] + occ[3]) / (dr[0] @ occ[:3]))
        back = beam_on_plane(hit[None, :] / np.linalg.norm(hit), plane)[0]
        pts.append([back @ u_ax, back @ v_ax])
    return np.asarray(pts), float(worst), float(sig_max)
