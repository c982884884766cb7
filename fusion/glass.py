"""The glass pane as the LiDAR sees it: its plane, its 4 visible corners, its blind zone.

A pane that hides what stands behind it (``../shared/specs/physics.md`` §3.2–3.4) shows in the
cloud as a planar patch of points (a) whose echoes are the pane's weak diffuse backscatter
(reflectivity byte ≈ 0 in every frame) or, within a degree or two of its normal, a saturated
specular spot (byte ≥ 250), where the wall around it returns ordinary bytes, and (b) behind which
no slot of the patch's directions returns anything. Glazing stands in walls, doors and
partitions, so its normal is taken to be within ``max_tilt_deg`` of horizontal (this keeps the
far floor, whose grazing returns are also weak, from being taken for glass).

Steps: candidate points (weak or saturated) → the plane with most candidates (RANSAC) → the
largest angularly connected patch of candidates on it → its boundary: for each patch slot and
each angular neighbour outside the patch, the mid-direction of the two beams meets the plane at
a boundary sample (the true edge lies between the two beams, the midpoint is unbiased over
many rows) → one straight line per side (left, right, bottom, top: the pane seen through a
rectangular opening is a quadrilateral) → 4 corners from adjacent lines. The blind zone is
every slot whose beam crosses that quadrilateral.

Frames and units: LiDAR frame (X right, Y boresight, Z up), metres. Pane coordinates: u along
the plane, horizontal, to the sensors' right; v up the plane.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from fusion.cloud import Cloud, fit_plane_ransac

log = logging.getLogger(__name__)

WEAK_INTENSITY = 0.5  # mean byte below this: a pane's diffuse backscatter (ρ ≈ 0.01 → x < 1)
SATURATED_INTENSITY = 250.0
PANE_MAX_INTENSITY = 1.5  # a pane return now and then reads a byte or two; walls read tens


@dataclass(frozen=True)
class Glass:
    """One pane.

    plane : (4,) float64 [a, b, c, d], unit normal toward the sensors, a·x + b·y + c·z + d = 0.
    corners_lidar : (4, 3) float64, metres: bottom-left, bottom-right, top-right, top-left as
        seen from the sensors (the visible pane: the opening as the LiDAR sees it).
    blind_slots : (S,) bool, the slots whose beams cross the visible pane.
    pane_slots : (M,) int64, slots of the pane's own points.
    rms_m : RMS distance of the pane's points from the plane, metres.
    beyond_fraction : share of the blind zone's returns that come from beyond the plane.
    beam_spacing_rad : the LiDAR's typical angle between neighbouring beams.
    """

    plane: np.ndarray
    corners_lidar: np.ndarray
    blind_slots: np.ndarray
    pane_slots: np.ndarray
    rms_m: float
    beyond_fraction: float
    beam_spacing_rad: float

    @property
    def normal_lidar(self) -> np.ndarray:
        return self.plane[:3]

    def as_json(self) -> dict[str, object]:
        """The ``glass`` object of ``glass.json``."""
        return {"corners_lidar": np.round(self.corners_lidar, 5).tolist(),
                "normal_lidar": np.round(self.normal_lidar, 6).tolist(),
                "plane": np.round(self.plane, 6).tolist(), "rms_m": round(self.rms_m, 5),
                "pane_points": int(self.pane_slots.size),
                "blind_slots": int(self.blind_slots.sum())}


def pane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, v): unit in-plane axes, u horizontal to the sensors' right, v up the plane."""
    n = np.asarray(normal, float)
    u = np.array([-n[1], n[0], 0.0])
    if np.linalg.norm(u) < 1e-9:  # a horizontal pane: any horizontal u
        u = np.array([1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return u, v / np.linalg.norm(v) * np.sign(v[2] if abs(v[2]) > 1e-9 else 1.0)


def beam_on_plane(dirs: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Where unit beams from the origin meet the plane, (N, 3) metres (NaN if never)."""
    denom = dirs @ plane[:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -plane[3] / denom
    t = np.where((denom < 0) & np.isfinite(t) & (t > 0), t, np.nan)
    return dirs * t[:, None]


def find_glass(cloud: Cloud, dirs_lidar: np.ndarray, *, min_area_m2: float = 0.3,
               max_tilt_deg: float = 30.0, distance_m: float = 0.03, seed: int = 0
               ) -> Glass | None:
    """The pane in an accumulated cloud, or None when the cloud shows none.

    Parameters
    ----------
    cloud : accumulated LiDAR cloud (:func:`fusion.cloud.accumulate`), slots kept.
    dirs_lidar : (S, 3) unit beam directions of all the sensor's slots.
    min_area_m2 : a smaller weak planar patch (a dark box face) is not a pane.
    max_tilt_deg : largest angle between the pane's normal and the horizontal.
    distance_m : plane inlier distance.
    """
    dirs = np.asarray(dirs_lidar, float)
    if dirs.shape != (cloud.n_slots, 3):
        raise ValueError(f"dirs_lidar: expected ({cloud.n_slots}, 3), got {dirs.shape}")
    weak = cloud.intensity < WEAK_INTENSITY
    sat = cloud.intensity >= SATURATED_INTENSITY
    cand = np.flatnonzero((weak | sat) & (cloud.range_m > 0.5))
    if cand.size < 30:
        return None
    plane, _ = _vertical_plane(cloud.xyz_m[cand[weak[cand]]], distance_m, seed, max_tilt_deg)
    if not np.all(np.isfinite(plane)):
        return None
    tree = cKDTree(dirs)
    spacing = _spacing_rad(dirs, tree)
    dist = np.abs(cloud.xyz_m[cand] @ plane[:3] + plane[3])
    # The specular spot reads a few cm short (saturation bias): a wider band for it.
    on = cand[(dist <= distance_m) | (sat[cand] & (dist <= 2 * distance_m + 0.03))]
    patch = _largest_patch(dirs, cloud.slot[on], spacing)
    # Pane points brighter than the weak threshold (a byte of 1–4 now and then) are still pane:
    # on the plane, beside the patch. Left out they would read as holes with edges inside.
    dist_all = np.abs(cloud.xyz_m @ plane[:3] + plane[3])
    paneish = (cloud.intensity < PANE_MAX_INTENSITY) | (cloud.intensity >= SATURATED_INTENSITY)
    maybe = np.flatnonzero((dist_all <= distance_m) & paneish)
    members = _grow(dirs, cloud.slot[on][patch], cloud.slot[maybe], spacing)
    keep = np.isin(cloud.slot, members)
    slots, pts = cloud.slot[keep], cloud.xyz_m[keep]
    u_ax, v_ax = pane_axes(plane[:3])
    uv = np.column_stack([pts @ u_ax, pts @ v_ax])
    area = _hull_area(uv)
    if area < min_area_m2:
        log.info("weak planar patch of %.2f m² is below %.2f m²: no pane", area, min_area_m2)
        return None
    corners = _corners(dirs, slots, plane, u_ax, v_ax, tree, spacing)
    if corners is None:
        return None
    blind = blind_zone(dirs, plane, corners)
    rng_slot = cloud.to_slots(cloud.range_m)
    on_plane = np.linalg.norm(beam_on_plane(dirs, plane), axis=1)
    ret = blind & np.isfinite(rng_slot)
    beyond = ret & (rng_slot > on_plane + 0.1)
    frac = float(beyond.sum() / max(ret.sum(), 1))
    if frac > 0.05:
        log.info("%.0f %% of the patch's beams return from beyond it: not a pane", 100 * frac)
        return None
    rms = float(np.sqrt(np.mean((pts @ plane[:3] + plane[3]) ** 2)))
    return Glass(plane, corners, blind, slots, rms, frac, spacing)


def blind_zone(dirs_lidar: np.ndarray, plane: np.ndarray, corners_lidar: np.ndarray
               ) -> np.ndarray:
    """(S,) bool: the beams that cross the quadrilateral ``corners_lidar`` on ``plane``."""
    u_ax, v_ax = pane_axes(plane[:3])
    hit = beam_on_plane(np.asarray(dirs_lidar, float), plane)
    q = np.column_stack([hit @ u_ax, hit @ v_ax])
    c = np.column_stack([corners_lidar @ u_ax, corners_lidar @ v_ax])
    inside = np.all(np.isfinite(q), axis=1)
    for i in range(4):
        a, b = c[i], c[(i + 1) % 4]
        cross = (b[0] - a[0]) * (q[:, 1] - a[1]) - (b[1] - a[1]) * (q[:, 0] - a[0])
        inside &= np.nan_to_num(cross, nan=-1.0) >= 0
    return inside


def _vertical_plane(pts: np.ndarray, distance_m: float, seed: int, max_tilt_deg: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC among planes whose normal is within ``max_tilt_deg`` of horizontal."""
    best: tuple[np.ndarray, np.ndarray] = (np.full(4, np.nan), np.zeros(0, np.int64))
    for az in range(0, 180, 30):  # a horizontal hint per sector, each ±(90 − tilt) wide
        a = np.radians(az)
        hint = np.array([np.cos(a), np.sin(a), 0.0])
        plane, inl = fit_plane_ransac(pts, distance_m=distance_m, iterations=200, seed=seed,
                                      normal_hint=hint, max_angle_deg=max_tilt_deg)
        if np.all(np.isfinite(plane)) and abs(plane[2]) <= np.sin(np.radians(max_tilt_deg)) \
                and inl.size > best[1].size:
            best = (plane, inl)
    return best


def beam_spacing_rad(dirs_lidar: np.ndarray) -> float:
    """The typical angle between neighbouring beams of (S, 3) unit directions, radians."""
    d = np.asarray(dirs_lidar, float)
    return _spacing_rad(d, cKDTree(d))


def _spacing_rad(dirs: np.ndarray, tree: cKDTree) -> float:
    """The beams' typical row/column spacing, radians: the median angle to the 4th nearest
    beam (the ML-30S's FOVs interleave, so the nearest beam is often much closer)."""
    sample = dirs[:: max(1, dirs.shape[0] // 2000)]
    d, _ = tree.query(sample, k=5)
    return float(np.median(d[:, 4]))


def _largest_patch(dirs: np.ndarray, slots: np.ndarray, spacing: float) -> np.ndarray:
    """Indices into ``slots`` of their largest angularly connected group."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if slots.size == 0:
        return np.zeros(0, np.int64)
    sub = dirs[slots]
    tree = cKDTree(sub)
    pairs = tree.query_pairs(2.0 * spacing, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                   shape=(slots.size, slots.size))
    _, labels = connected_components(g, directed=False)
    big = np.argmax(np.bincount(labels))
    return np.flatnonzero(labels == big)


def _grow(dirs: np.ndarray, seed_slots: np.ndarray, extra_slots: np.ndarray, spacing: float,
          *, rounds: int = 3) -> np.ndarray:
    """``seed_slots`` plus the ``extra_slots`` angularly next to them (a few dilations)."""
    members = set(seed_slots.tolist())
    rest = np.setdiff1d(extra_slots, seed_slots)
    for _ in range(rounds):
        if rest.size == 0:
            break
        near = cKDTree(dirs[np.fromiter(members, np.int64)]).query(dirs[rest], k=1)[0]
        add = near <= 1.6 * spacing
        if not add.any():
            break
        members.update(rest[add].tolist())
        rest = rest[~add]
    return np.fromiter(members, np.int64)


def _hull_area(uv: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError

    if uv.shape[0] < 3:
        return 0.0
    try:
        return float(ConvexHull(uv).volume)
    except QhullError:
        return 0.0


def _corners(dirs: np.ndarray, slots: np.ndarray, plane: np.ndarray, u_ax: np.ndarray,
             v_ax: np.ndarray, tree: cKDTree, spacing: float) -> np.ndarray | None:
    """4 corners from straight lines fitted to the patch's boundary samples on each side."""
    in_pane = np.zeros(dirs.shape[0], bool)
    in_pane[slots] = True
    dist, nb = tree.query(dirs[slots], k=16, distance_upper_bound=2.0 * spacing)
    found = np.isfinite(dist)
    nb_safe = np.where(found, nb, 0)
    pair = found & ~in_pane[nb_safe]
    a = np.repeat(slots, 16).reshape(-1, 16)[pair]
    b = nb_safe[pair]
    if a.size < 12:
        return None
    mid = dirs[a] + dirs[b]
    mid /= np.linalg.norm(mid, axis=1, keepdims=True)
    pa = beam_on_plane(dirs[a], plane)
    pm = beam_on_plane(mid, plane)
    pb = beam_on_plane(dirs[b], plane)
    ok = np.all(np.isfinite(pm), axis=1) & np.all(np.isfinite(pb), axis=1)
    qa = np.column_stack([pa @ u_ax, pa @ v_ax])[ok]
    qm = np.column_stack([pm @ u_ax, pm @ v_ax])[ok]
    step = (np.column_stack([pb @ u_ax, pb @ v_ax])[ok] - qa)
    horiz = np.abs(step[:, 0]) > 2 * np.abs(step[:, 1])
    vert = np.abs(step[:, 1]) > 2 * np.abs(step[:, 0])
    # Scan lines are slanted, so a beam beside a pane beam may fall off the pane's bottom or
    # top edge: a side takes only samples in the outer quarter of the patch on its side.
    lo, hi = qa.min(axis=0), qa.max(axis=0)
    band = 0.25 * (hi - lo)
    # Near a corner a beam beside the pane meets the other side's wall: keep clear of them.
    mid_u = (qm[:, 0] > lo[0] + 0.2 * band[0]) & (qm[:, 0] < hi[0] - 0.2 * band[0])
    mid_v = (qm[:, 1] > lo[1] + 0.2 * band[1]) & (qm[:, 1] < hi[1] - 0.2 * band[1])
    sides = {"left": horiz & (step[:, 0] < 0) & (qm[:, 0] < lo[0] + band[0]) & mid_v,
             "right": horiz & (step[:, 0] > 0) & (qm[:, 0] > hi[0] - band[0]) & mid_v,
             "bottom": vert & (step[:, 1] < 0) & (qm[:, 1] < lo[1] + band[1]) & mid_u,
             "top": vert & (step[:, 1] > 0) & (qm[:, 1] > hi[1] - band[1]) & mid_u}
    qb = qa + step
    lines = {}
    for name, m in sides.items():
        if m.sum() < 4:
            log.info("pane boundary: too few samples on its %s side", name)
            return None
        # left/right: u as a line in v; bottom/top: v as a line in u.
        ix, iy = (1, 0) if name in ("left", "right") else (0, 1)
        pre = _robust_line(qm[m, ix], qm[m, iy])
        pane_below = 1.0 if name in ("right", "top") else -1.0
        lines[name] = _separating_line(qa[m][:, [ix, iy]], qb[m][:, [ix, iy]], pre, pane_below)
        log.debug("pane edge %s: %d samples, line %s (midpoints %s)", name, int(m.sum()),
                  np.round(lines[name], 4), np.round(pre, 4))
    corners_uv = [_meet(lines["left"], lines["bottom"]), _meet(lines["right"], lines["bottom"]),
                  _meet(lines["right"], lines["top"]), _meet(lines["left"], lines["top"])]
    w = -plane[3] * plane[:3]  # the plane's point nearest the origin
    out = np.array([w + (u - w @ u_ax) * u_ax + (v - w @ v_ax) * v_ax for u, v in corners_uv])
    return out


def _robust_line(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """y = a·x + b through the bulk of the samples: start from the median level, then
    weighted least squares on the samples within 3 robust σ (at least 5 mm), three times.

    Each 5 cm stretch of the edge weighs the same however many samples it holds: where two
    FOVs interleave the samples crowd, and their common phase against the edge would tilt the
    line; over the whole edge the slanted scan lines take every phase.
    """
    coef = np.array([0.0, float(np.median(y))])
    cell = np.floor(x / 0.05).astype(np.int64)
    _, inv, counts = np.unique(cell, return_inverse=True, return_counts=True)
    w = 1.0 / counts[inv]
    for _ in range(3):
        res = y - np.polyval(coef, x)
        keep = np.abs(res) <= max(3 * 1.4826 * float(np.median(np.abs(res))), 0.005)
        if keep.sum() < 2:
            break
        coef = np.polyfit(x[keep], y[keep], 1, w=np.sqrt(w[keep]))
    return coef


def _separating_line(pane: np.ndarray, outer: np.ndarray, pre: np.ndarray, sense: float
                     ) -> np.ndarray:
    """The line y = a·x + b with the widest margin between the pane's beams and the beams just
    outside it (both as (x, y) on the plane), near the midpoint line ``pre``.

    The edge lies somewhere between the last pane beam and the first outside beam; midpoints
    alone follow the scan grid's phase along the edge (a sawtooth that tilts a fitted line),
    while the band left free by both sets is centred on the edge. ``sense`` = +1: pane beams
    below the line (y < a·x + b). A soft margin (a linear programme: maximise the margin less
    10 × the summed violations) lets a few stray beams stand on the wrong side. Samples more
    than 4 cm off ``pre`` are left out; if the programme fails, ``pre`` stands.
    """
    from scipy.optimize import linprog

    def near(q: np.ndarray) -> np.ndarray:
        return q[np.abs(q[:, 1] - np.polyval(pre, q[:, 0])) < 0.04]

    p, o = near(pane), near(outer)
    if p.shape[0] < 2 or o.shape[0] < 2:
        return pre
    # A few hundred beams per side pin the band as well as thousands (the programme grows).
    rng = np.random.default_rng(0)
    p = p if len(p) <= 200 else p[rng.choice(len(p), 200, replace=False)]
    o = o if len(o) <= 200 else o[rng.choice(len(o), 200, replace=False)]
    n_p, n_o = len(p), len(o)
    n = n_p + n_o
    # Variables (a, b, m, ξ_1…ξ_n): pane  sense·(a·x + b − y) + ξ ≥ m,
    #                                outer sense·(y − a·x − b) + ξ ≥ m.
    x = np.concatenate([p[:, 0], o[:, 0]])
    y = np.concatenate([p[:, 1], o[:, 1]])
    sg = np.concatenate([np.full(n_p, sense), np.full(n_o, -sense)])
    A = np.hstack([np.column_stack([-sg * x, -sg, np.ones(n)]), -np.eye(n)])
    rhs = -sg * y
    cost = np.concatenate([[0.0, 0.0, -1.0], np.full(n, 10.0 / n)])
    bounds = [(-1, 1), (None, None), (None, 0.1)] + [(0, None)] * n
    res = linprog(cost, A_ub=A, b_ub=rhs, bounds=bounds, method="highs")
    if not res.success:
        log.debug("pane edge: %s; the midpoint line stands", res.message)
        return pre
    return np.array(res.x[:2])


def _meet(side: np.ndarray, bottom_top: np.ndarray) -> tuple[float, float]:
    """Intersection of u = a·v + b (a side) with v = c·u + d (bottom or top)."""
    a, b = side
    c, d = bottom_top
    v = (c * b + d) / (1 - c * a)
    return float(a * v + b), float(v)
