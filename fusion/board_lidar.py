"""The calibration board in the LiDAR cloud: its plane, its edges fitted to the board's known
size, its corners and centre in the LiDAR frame, each with its standard deviation.

Finding it. The accumulated cloud (:func:`fusion.cloud.accumulate`) is range-gated and split
into clusters (Open3D's DBSCAN); in each cluster the dominant planes are segmented
(:func:`fusion.cloud.fit_plane_ransac`) and their inliers split again into connected pieces.
The board is the flat piece whose in-plane extent (principal axes, √12·σ for a uniformly
covered rectangle) is nearest the known width × height, within ``size_tolerance``.

Edges. The LiDAR samples the board on a grid of beams ~0.4° apart (1.7 cm at 2.4 m), so the
edges are not where the outermost points are. Every beam whose ray meets the plane near the
board is labelled: *on* when its point lies on the plane (within ``plane_tol_m``), *off* when
it lies behind it or the beam returned nothing; beams whose point is in front (something
between) are left out. Mixed pixels — footprints straddling an edge — report either the board
or the background, or a merged range between them; their centre ray is within the footprint's
radius of the edge whichever label they get, so the labels are soft: the rectangle of the known
size (centre and rotation in the plane, three parameters) maximises the logistic likelihood
Σ log σ(±s/τ) of the labels, s the signed distance of the beam's plane point to the rectangle's
boundary (inside positive) and τ about the footprint radius. Every crossing of the grid with an
edge constrains it; an edge crossing the grid obliquely constrains it to well below the beam
spacing. The parameters' covariance is the inverse Hessian of that likelihood (the labels
being the measurement), to which the plane's own uncertainty is added.

The checker. Its squares reflect at 905 nm as two levels (e.g. 4 and 37 on the reflectivity
byte), so the beams on the board carry its pattern: each internal line of the checker, crossed
by the beam grid as the outer edges are, constrains the rectangle the same way (dark/bright
labels, a logistic in the signed distance to the nearest line) — 15 lines beside the 4 edges,
and without the edges' mixed pixels. Given ``checker``, the rectangle fitted to the edges picks
the pattern's parity and the fit is redone with both; the outer corners land within a
millimetre instead of 2–3 mm. A board of one grey in the LiDAR keeps the edges only.

Range walk. The LiDAR reads bright returns short and dark ones long (physics.md §4.4: about
−1 cm per decade of reflectivity); on a checker the two greys sit ~7 mm apart and the plane
through all of them ~1 mm in front of the board. The plane is fitted with the walk
b·log10((I + 1)/11) taken out of every point along its ray, b fitted on the board itself.

Frames. LiDAR frame (X right, Y boresight, Z up), metres. The board's frame: x along its width
to the right as the sensors see it, y along its height downward, z = x × y along the normal
away from the sensors; the origin is the top-left outer corner — the order and sense of
:meth:`fusion.board_image.BoardGeometry.outer_xy_m` shifted by the margin, as long as the board
is rolled less than 45° (the long side being the checker's columns).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fusion.cloud import Cloud, fit_plane_ransac

log = logging.getLogger(__name__)

# The ML-30S's range walk is zero near this reflectivity byte (physics.md §4.4: measured on the
# real unit, −1.0 cm per decade about I = 10); the board fits the slope, not this zero.
WALK_ZERO_REFL = 10.0


@dataclass(frozen=True)
class BoardInLidar:
    """Where the board lies in the LiDAR frame.

    corners_lidar_m : ndarray (4, 3), float64, metres — outer corners top-left, top-right,
        bottom-right, bottom-left as the sensors see them.
    corner_sigma_m : ndarray (4,) — σ per coordinate of each corner, metres (√(trace/3) of its
        covariance).
    centre_lidar_m : ndarray (3,), metres. centre_sigma_m : float, metres (likewise).
    R_lidar_from_board : ndarray (3, 3) — columns: the board's x, y, z axes in the LiDAR frame.
    plane : ndarray (4,) — [a, b, c, d], unit normal toward the LiDAR, a·x + b·y + c·z + d = 0.
    plane_rms_m : RMS distance of the board's points to the plane, metres.
    n_points : points on the board. n_labelled : beams labelled for the edge fit.
    width_m, height_m : the board size fitted.
    walk_m_per_decade : the range walk's slope fitted on the board, metres per decade of
        reflectivity (0 when the board shows one grey).
    checker_used : whether the checker's lines in reflectivity entered the fit.
    """

    corners_lidar_m: np.ndarray
    corner_sigma_m: np.ndarray
    centre_lidar_m: np.ndarray
    centre_sigma_m: float
    R_lidar_from_board: np.ndarray
    plane: np.ndarray
    plane_rms_m: float
    n_points: int
    n_labelled: int
    width_m: float
    height_m: float
    walk_m_per_decade: float = 0.0
    checker_used: bool = False

    def board_to_lidar(self, xy_board_m: np.ndarray) -> np.ndarray:
        """LiDAR-frame points (N, 3), metres, of board points (N, 2), metres from the top-left
        outer corner (x right, y down)."""
        xy = np.asarray(xy_board_m, dtype=np.float64).reshape(-1, 2)
        r = self.R_lidar_from_board
        return self.corners_lidar_m[0] + xy[:, :1] * r[:, 0] + xy[:, 1:2] * r[:, 1]


@dataclass(frozen=True)
class _Piece:
    """A flat candidate: its points, plane and in-plane frame."""

    xyz_m: np.ndarray
    plane: np.ndarray
    origin_m: np.ndarray
    e_u: np.ndarray
    e_v: np.ndarray
    uv_m: np.ndarray
    extent_m: tuple[float, float]


def _plane_frame(plane: np.ndarray, origin_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane unit axes: e_u nearest LiDAR +X (right), e_v nearest −Z (down)."""
    n = plane[:3]
    e_u = np.array([1.0, 0.0, 0.0]) - n[0] * n
    e_u /= np.linalg.norm(e_u)
    e_v = np.cross(n, e_u)
    if e_v[2] > 0:
        e_v = -e_v
    return e_u, e_v


def _piece(xyz: np.ndarray, plane: np.ndarray) -> _Piece:
    origin = xyz.mean(axis=0)
    e_u, e_v = _plane_frame(plane, origin)
    uv = np.column_stack([(xyz - origin) @ e_u, (xyz - origin) @ e_v])
    # Extent along the principal axes, end to end: the beams' density varies across a tilted
    # board, which biases moments but not the ends.
    _, _, vt = np.linalg.svd(uv - uv.mean(axis=0), full_matrices=False)
    along = uv @ vt.T
    ext = np.percentile(along, 99.5, axis=0) - np.percentile(along, 0.5, axis=0)
    return _Piece(xyz, plane, origin, e_u, e_v, uv, (float(ext[0]), float(ext[1])))


def _components(xyz: np.ndarray, eps_m: float, min_points: int) -> list[np.ndarray]:
    """Index arrays of the connected pieces of ``xyz`` (points within ``eps_m`` of each other
    joined), pieces of at least ``min_points``, largest first. Single linkage rather than
    DBSCAN: the beams thin out along a board's edges and at its far side, where a density
    rule would cut it up."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = len(xyz)
    if n < min_points:
        return []
    pairs = cKDTree(xyz).query_pairs(eps_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    counts = np.bincount(labels)
    groups = [np.flatnonzero(labels == k) for k in np.flatnonzero(counts >= min_points)]
    return sorted(groups, key=len, reverse=True)


def _candidates(xyz: np.ndarray, *, plane_tol_m: float, eps_m: float, min_points: int,
                seed: int) -> list[_Piece]:
    """Flat connected pieces of the cloud: up to three planes per cluster, each split again."""
    out = []
    for idx in _components(xyz, eps_m, min_points):
        rest = xyz[idx]
        for _ in range(3):
            if len(rest) < min_points:
                break
            plane, inl = fit_plane_ransac(rest, distance_m=plane_tol_m, iterations=200,
                                          seed=seed)
            if inl.size < min_points:
                break
            for sub in _components(rest[inl], eps_m, min_points):
                out.append(_piece(rest[inl][sub], plane))
            rest = np.delete(rest, inl, axis=0)
    return out


def _signed_distance(uv: np.ndarray, p: np.ndarray, w: float, h: float) -> np.ndarray:
    """Signed distance-like margin (inside positive) of points (N, 2) to the rectangle of size
    w × h with centre p[:2] and rotation p[2] (radians); exact inside and across an edge."""
    c, s = np.cos(p[2]), np.sin(p[2])
    d = uv - p[:2]
    x = c * d[:, 0] + s * d[:, 1]
    y = -s * d[:, 0] + c * d[:, 1]
    return np.minimum(w / 2 - np.abs(x), h / 2 - np.abs(y))


def _nll(p: np.ndarray, uv: np.ndarray, sign: np.ndarray, w: float, h: float,
         tau_m: float) -> float:
    """−log-likelihood of the on/off labels (sign ±1) under the rectangle p."""
    z = sign * _signed_distance(uv, p, w, h) / tau_m
    return float(np.sum(np.logaddexp(0.0, -z)))


def _hessian(fn: Callable[[np.ndarray], float], p: np.ndarray, steps: np.ndarray
             ) -> np.ndarray:
    """Central-difference Hessian of the scalar function fn at p."""
    n = len(p)
    hess = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            ei, ej = np.eye(n)[i] * steps[i], np.eye(n)[j] * steps[j]
            val = (fn(p + ei + ej) - fn(p + ei - ej) - fn(p - ei + ej)
                   + fn(p - ei - ej)) / (4 * steps[i] * steps[j])
            hess[i, j] = hess[j, i] = val
    return hess


def _labels(piece: _Piece, cloud: Cloud, dirs_lidar: np.ndarray, *, plane_tol_m: float,
            reach_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-plane points (M, 2) of the beams near the piece, their labels (+1 on, −1 off) and
    reflectivity (M,) (0 where the beam returned nothing)."""
    n, d0 = piece.plane[:3], piece.plane[3]
    cosang = dirs_lidar @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t_m = -d0 / cosang
    ok = np.isfinite(t_m) & (t_m > 0)
    hit = np.where(ok[:, None], dirs_lidar * np.where(ok, t_m, 0.0)[:, None], np.nan)
    uv = np.column_stack([(hit - piece.origin_m) @ piece.e_u, (hit - piece.origin_m) @ piece.e_v])
    lo = piece.uv_m.min(axis=0) - reach_m
    hi = piece.uv_m.max(axis=0) + reach_m
    near = ok & np.all((uv >= lo) & (uv <= hi), axis=1)
    rng_m = np.full(len(dirs_lidar), np.inf)  # no return: the beam went past the board
    refl = np.zeros(len(dirs_lidar))
    has = cloud.slot >= 0
    rng_m[cloud.slot[has]] = cloud.range_m[has]
    refl[cloud.slot[has]] = cloud.intensity[has]
    delta = rng_m - np.where(ok, t_m, np.nan)
    on = near & (np.abs(delta) <= plane_tol_m)
    off = near & (delta > plane_tol_m)
    keep = on | off
    return uv[keep], np.where(on[keep], 1.0, -1.0), refl[keep]


@dataclass(frozen=True)
class Checker:
    """The board's checker as the LiDAR sees it, in reflectivity: its internal lines lie
    ``first_m + k·square_m`` from the board's left (top) outer edge, k = 0 … ``n_x`` − 1
    (``n_y`` − 1) — :class:`fusion.board_image.BoardGeometry`'s inner corners' lines."""

    square_m: float
    first_m: float
    n_x: int
    n_y: int


@dataclass(frozen=True)
class _Labels:
    """What the rectangle is fitted to: the edge labels (in-plane points (M, 2), ±1 on/off)
    and, when the checker shows in reflectivity, the on-board beams' points (K, 2) with ±1
    dark/bright and the parity (±1) of the checker that matched them."""

    uv: np.ndarray
    sign: np.ndarray
    uv_c: np.ndarray | None = None
    dark: np.ndarray | None = None
    checker: Checker | None = None
    parity: float = 1.0


def _checker_distance(uv: np.ndarray, p: np.ndarray, w: float, h: float, ch: Checker
                      ) -> np.ndarray:
    """Signed distance (N,) of in-plane points to the nearest internal checker line of the
    rectangle p, positive on the squares of even parity (counted from the top-left)."""
    c, s = np.cos(p[2]), np.sin(p[2])
    d = uv - p[:2]
    out = []
    for coord, n in ((c * d[:, 0] + s * d[:, 1] + w / 2, ch.n_x),
                     (-s * d[:, 0] + c * d[:, 1] + h / 2, ch.n_y)):
        k = np.clip(np.round((coord - ch.first_m) / ch.square_m), 0, n - 1)
        off = coord - (ch.first_m + k * ch.square_m)
        out.append((off, k + (off > 0)))  # the square index: lines passed
    (dx, ix), (dy, iy) = out
    return np.where((ix + iy) % 2 == 0, 1.0, -1.0) * np.minimum(np.abs(dx), np.abs(dy))


def _nll_all(p: np.ndarray, lab: _Labels, w: float, h: float, tau_m: float) -> float:
    """−log-likelihood of the edge labels and, when present, the checker's dark/bright ones."""
    out = _nll(p, lab.uv, lab.sign, w, h, tau_m)
    if lab.checker is not None and lab.uv_c is not None and lab.dark is not None:
        z = lab.parity * lab.dark * _checker_distance(lab.uv_c, p, w, h, lab.checker) / tau_m
        out += float(np.sum(np.logaddexp(0.0, -z)))
    return out


def _fit_rectangle(lab: _Labels, start: np.ndarray, w: float, h: float, tau_m: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The rectangle (centre u, v, rotation) of the labels' maximum likelihood, and its
    covariance (3, 3)."""
    from scipy.optimize import minimize

    p = start
    step = np.array([0.01, 0.01, 0.02])  # 1 cm, 1 cm, 1.1°: the start's own uncertainty
    for tau in (4 * tau_m, 2 * tau_m, tau_m):  # coarse to fine: wide basins first
        simplex = np.vstack([p, p + np.diag(step)])
        res = minimize(_nll_all, p, args=(lab, w, h, tau), method="Nelder-Mead",
                       options={"xatol": 1e-5, "fatol": 1e-6, "maxiter": 4000,
                                "initial_simplex": simplex})
        p = res.x
        step = step / 4

    def f(q: np.ndarray) -> float:
        return _nll_all(q, lab, w, h, tau_m)

    hess = _hessian(f, p, np.array([tau_m / 2, tau_m / 2, tau_m / (2 * max(w, h))]))
    try:
        cov = np.linalg.inv(hess)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.nan)
    if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) <= 0):
        cov = np.diag([tau_m**2, tau_m**2, (tau_m / max(w, h)) ** 2])
    return p, cov


def _two_levels(refl: np.ndarray) -> np.ndarray | None:
    """+1 dark, −1 bright for reflectivities (K,) that fall in two clear levels (two-means on
    log reflectivity, the levels at least 2× apart, each a tenth of the beams), else None."""
    x = np.log(np.asarray(refl, dtype=np.float64) + 1.0)
    if len(x) < 20:
        return None
    lo, hi = np.percentile(x, [10, 90])
    for _ in range(20):
        cut = 0.5 * (lo + hi)
        dark = x < cut
        if dark.all() or not dark.any():
            return None
        lo, hi = float(x[dark].mean()), float(x[~dark].mean())
    share = dark.mean()
    if hi - lo < np.log(2.0) or not 0.1 <= share <= 0.9:
        return None
    return np.where(x < 0.5 * (lo + hi), 1.0, -1.0)


def _with_checker(lab: _Labels, refl: np.ndarray, edges: np.ndarray, w: float, h: float,
                  checker: Checker | None) -> _Labels:
    """The labels with the checker's added, when it shows (:func:`_two_levels`) and the
    rectangle fitted to the edges alone agrees with one parity of it on nine beams in ten
    (the edges put the rectangle within a few millimetres; the piece's principal axes, the
    edge fit's start, can be off by 15° on a tilted board)."""
    if checker is None:
        return lab
    on = lab.sign > 0
    dark = _two_levels(refl[on])
    if dark is None:
        log.info("the checker does not show in the LiDAR's reflectivity; edges only")
        return lab
    uv_c = lab.uv[on]
    agree = float(np.mean(dark * _checker_distance(uv_c, edges, w, h, checker) > 0))
    if 0.1 < agree < 0.9:
        log.info("the checker in reflectivity agrees with the edges on %.0f %% of the beams; "
                 "edges only", 100 * max(agree, 1 - agree))
        return lab
    return _Labels(lab.uv, lab.sign, uv_c, dark, checker, 1.0 if agree >= 0.9 else -1.0)


def _start(piece: _Piece, w: float, h: float) -> np.ndarray:
    """Centre and rotation of the piece's points: the long principal axis along the width, the
    centre midway between the ends along both axes (not the centroid: see :func:`_piece`)."""
    c = piece.uv_m.mean(axis=0)
    _, _, vt = np.linalg.svd(piece.uv_m - c, full_matrices=False)
    along = (piece.uv_m - c) @ vt.T
    mid = c + vt.T @ (0.5 * (along.max(axis=0) + along.min(axis=0)))
    axis = vt[0] if w >= h else vt[1]
    if axis[0] < 0:
        axis = -axis
    return np.array([mid[0], mid[1], np.arctan2(axis[1], axis[0])])


def find_board_lidar(
    cloud: Cloud,
    dirs_lidar: np.ndarray,
    *,
    width_m: float,
    height_m: float,
    min_range_m: float = 0.5,
    max_range_m: float = 8.0,
    plane_tol_m: float = 0.02,
    cluster_eps_m: float = 0.06,
    size_tolerance: float = 0.2,
    edge_softness_m: float = 0.003,
    checker: Checker | None = None,
    seed: int = 0,
) -> BoardInLidar | None:
    """The board of ``width_m`` × ``height_m`` in an accumulated cloud, or None when no flat
    piece of that size is in it (module docstring).

    Parameters
    ----------
    cloud : the accumulated cloud (one point per slot, ``slot`` set).
    dirs_lidar : ndarray (S, 3) — unit beam direction of every slot (S = ``cloud.n_slots``).
    width_m, height_m : the board's outer size, metres (width the longer side as the sensors
        see it when the board is level).
    min_range_m, max_range_m : where to look, metres from the LiDAR.
    plane_tol_m : a point within this of the plane is on it (RANSAC and edge labels), metres.
    cluster_eps_m : neighbour distance joining points into one piece, metres (a few beam
        spacings at the board's range).
    size_tolerance : relative difference of a piece's extent from the board's accepted.
    edge_softness_m : τ of the edge labels' logistic, metres (about the footprint radius).
    checker : the board's checker; where its squares show as two levels of reflectivity,
        every internal line of it constrains the fit as the outer edges do.
    seed : RANSAC seed.
    """
    for name, v in (("width_m", width_m), ("height_m", height_m), ("plane_tol_m", plane_tol_m),
                    ("cluster_eps_m", cluster_eps_m), ("edge_softness_m", edge_softness_m),
                    ("size_tolerance", size_tolerance)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be > 0, got {v!r}")
    dirs = np.asarray(dirs_lidar, dtype=np.float64)
    if dirs.ndim != 2 or dirs.shape[1] != 3 or dirs.shape[0] != cloud.n_slots:
        raise ValueError(f"dirs_lidar: expected ({cloud.n_slots}, 3), got {dirs.shape}")
    near = cloud.drop_invalid().range_gate(min_range_m, max_range_m)
    pieces = _candidates(near.xyz_m, plane_tol_m=plane_tol_m, eps_m=cluster_eps_m,
                         min_points=30, seed=seed)
    want = np.array(sorted((width_m, height_m), reverse=True))

    def misfit(pc: _Piece) -> float:
        return float(np.max(np.abs(np.array(pc.extent_m) - want) / want))

    fits = [pc for pc in pieces if misfit(pc) <= size_tolerance]
    if not fits:
        log.info("no flat piece of %.3g x %.3g m among %d pieces", width_m, height_m,
                 len(pieces))
        return None
    piece = min(fits, key=misfit)
    return _board_from_piece(piece, near, dirs, width_m=width_m, height_m=height_m,
                             plane_tol_m=plane_tol_m, tau_m=edge_softness_m,
                             checker=checker)


def _walk_plane(xyz: np.ndarray, refl: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                             np.ndarray, float]:
    """The plane of a flat piece's points (N, 3) with the range walk of their reflectivity
    (N,) taken out: Δr = b·log10((I + 1)/(I₀ + 1)), zero at I₀ = :data:`WALK_ZERO_REFL`
    (physics.md §4.4), the slope b fitted here — the board's dark and bright squares sit at
    two levels of reflectivity, and the plane through both is what fixes b. Returns the
    walk-corrected points, the plane (unit normal toward the LiDAR), the singular values of
    the corrected points about their mean, and b (metres per decade)."""
    g = np.log10((np.asarray(refl, dtype=np.float64) + 1.0) / (WALK_ZERO_REFL + 1.0))
    unit = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
    b = 0.0
    # A flat piece of one grey shows no b: left at 0. Otherwise the residual along the normal
    # is (u·n)·Δb·g: least squares for Δb (the plane's offset taking the mean), three times.
    for _ in range(3 if g.std() > 0.05 else 0):
        plane, _ = _plane_of(xyz - unit * (b * g)[:, None])
        a = (unit @ plane[:3]) * g
        r = (xyz - unit * (b * g)[:, None]) @ plane[:3]
        a_c = a - a.mean()
        b += float(np.sum(a_c * (r - r.mean())) / max(float(np.sum(a_c * a_c)), 1e-300))
    pts = xyz - unit * (b * g)[:, None]
    plane, sv = _plane_of(pts)
    return pts, plane, sv, b


def _plane_of(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares plane of points (N, 3), unit normal toward the LiDAR, and the points'
    singular values about their mean (3,)."""
    c = xyz.mean(axis=0)
    _, sv, vt = np.linalg.svd(xyz - c, full_matrices=False)
    normal = vt[2] if vt[2] @ c < 0 else -vt[2]
    return np.append(normal, -normal @ c), sv


def _board_from_piece(piece: _Piece, cloud: Cloud, dirs: np.ndarray, *, width_m: float,
                      height_m: float, plane_tol_m: float, tau_m: float,
                      checker: Checker | None) -> BoardInLidar:
    """The board's pose from its piece: the walk-corrected plane, then the rectangle."""
    from scipy.spatial import cKDTree

    # Refit the plane on the piece's points by least squares, walk taken out, and re-take
    # its frame. The piece's reflectivities: its points are the cloud's own.
    _, at = cKDTree(cloud.xyz_m).query(piece.xyz_m)
    xyz, plane, sv, walk_b = _walk_plane(piece.xyz_m, cloud.intensity[at])
    piece = _piece(xyz, plane)
    resid = piece.xyz_m @ plane[:3] + plane[3]
    rms = float(np.sqrt(np.mean(resid**2)))
    uv, sign, refl = _labels(piece, cloud, dirs, plane_tol_m=plane_tol_m, reach_m=0.1)
    edges = _Labels(uv, sign)
    p, cov = _fit_rectangle(edges, _start(piece, width_m, height_m), width_m, height_m, tau_m)
    lab = _with_checker(edges, refl, p, width_m, height_m, checker)
    if lab.checker is not None:
        p, cov = _fit_rectangle(lab, p, width_m, height_m, tau_m)
    ca, sa = np.cos(p[2]), np.sin(p[2])
    ax_u = np.array([ca, sa])  # the width's direction in (e_u, e_v)
    ax_v = np.array([-sa, ca])
    x_hat = ax_u[0] * piece.e_u + ax_u[1] * piece.e_v
    y_hat = ax_v[0] * piece.e_u + ax_v[1] * piece.e_v
    centre = piece.origin_m + p[0] * piece.e_u + p[1] * piece.e_v
    offsets = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [width_m / 2, height_m / 2]
    corners = centre + offsets[:, :1] * x_hat + offsets[:, 1:] * y_hat
    # σ: in-plane from the edge fit (a corner moves with the centre and, by its lever arm,
    # with the rotation), off-plane from the plane fit (its offset and tilt).
    n_pts = len(piece.xyz_m)
    sig_off0 = rms / np.sqrt(n_pts)
    spread = sv[:2] / np.sqrt(n_pts)
    sigma = []
    for off in offsets:
        g = np.array([[1.0, 0.0, -off[0] * sa - off[1] * ca],
                      [0.0, 1.0, off[0] * ca - off[1] * sa]])
        cov_in = g @ cov @ g.T
        tilt = rms / np.sqrt(n_pts) * np.linalg.norm(off / np.maximum(spread, 1e-9))
        sigma.append(np.sqrt((np.trace(cov_in) + sig_off0**2 + tilt**2) / 3))
    return BoardInLidar(
        corners_lidar_m=corners,
        corner_sigma_m=np.array(sigma),
        centre_lidar_m=centre,
        centre_sigma_m=float(np.sqrt((cov[0, 0] + cov[1, 1] + sig_off0**2) / 3)),
        R_lidar_from_board=np.column_stack([x_hat, y_hat, np.cross(x_hat, y_hat)]),
        plane=plane,
        plane_rms_m=rms,
        n_points=n_pts,
        n_labelled=len(uv),
        width_m=float(width_m),
        height_m=float(height_m),
        walk_m_per_decade=walk_b,
        checker_used=lab.checker is not None,
    )
