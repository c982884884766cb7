"""LiDAR → camera calibration from 2D–3D pairs.

Model: a LiDAR point x (metres, LiDAR frame) is seen at pixel (u, v) with::

    x_cam = R·x + t,      s·[u, v, 1]ᵀ = K·[R | t]·[x, 1]ᵀ = M·[x, 1]ᵀ

(then OpenCV's lens distortion, :mod:`fusion.camera`). M is stored scaled so that its third
row's first three entries have unit norm; its third row then gives the depth in metres.

Methods (``method=``):

``dlt``
    Normalised direct linear transform (Hartley): one SVD for the 11 parameters of M from ≥ 6
    non-coplanar pairs, M decomposed into K (upper triangular), R and t by an RQ decomposition.
    Every pair counts; no outlier rejection (the paper's "original" least squares).
``wls``
    The paper's weighted least squares: the DLT with each pair weighted by wᵢ = 1/σᵢ², then two
    re-weighting passes in which each row is divided by the pair's projective depth (so that the
    algebraic error becomes a pixel error) and the weight becomes 1/(σᵢ² + rᵢ²) with rᵢ the
    previous pass's reprojection error (iteratively re-weighted least squares).
``pnp-lm`` (default)
    The most accurate robust solver here. With known intrinsics: RANSAC PnP (OpenCV, SQPnP) for
    the inliers, then Levenberg–Marquardt refinement of R, t on the inliers with a robust
    (soft-L1) loss on pixel residuals scaled by σᵢ. Without intrinsics: RANSAC over minimal
    6-pair DLTs for the inliers, ``wls`` on the inliers and RQ decomposition to start, then the
    same robust refinement of fx, fy, cx, cy (zero skew, no distortion), R and t. Inliers are
    re-drawn from all pairs with the refined model (residual ≤ the RANSAC threshold).

    Give K. On the bench it comes from chessboard views
    (:func:`fusion.camera.calibrate_chessboard`; ``polarfuse camera intrinsics`` writes the
    K.json that ``polarfuse calibrate --K`` reads). Without it the principal point trades
    against the pan and tilt of R (a shift of cx looks like a turn about the camera's y
    axis), and that is a limit of the data, not of the solver: for 60 pairs at 1 px over a
    720 × 576 view (10 % outliers, 3–12 m) the Cramér–Rao bound on the rotation error is
    ≈ 0.15° median, and this solver sits on it (0.14°), while with K given the bound and the
    result are ≈ 0.04°. The bound falls as 1/√N: about 130 pairs reach 0.1° without K.
``paper-polar``
    The paper's polarization-augmented mapping M_polar on Fᵢ = [X, Y, Z, DoP, AoP, I, 1]. The
    paper says only that M_polar "contains a depth offset related to polarization". Read here as
    a range correction along each LiDAR ray, linear in the three features::

        x′ = x + (x/|x|)·δr,   δr = c₀ + c_D·DoP + c_A·AoP/180° + c_I·I/255

    which is how a LiDAR's range really errs: time-walk with echo intensity, and bias on glass
    or polarizing (specular) surfaces. Starting from ``pnp-lm``, R, t (and K when not given)
    and the four coefficients are refined together on the inliers; the coefficients carry a
    Gaussian prior of 5 cm (they are seen only through the LiDAR–camera parallax, so a small
    baseline leaves them weakly determined). With the ray direction replaced by the inliers'
    mean direction b̂, the model is the 3 × 7 matrix
    ``M_polar = [M₃ₓ₃ | M₃ₓ₃·b̂·c_D | M₃ₓ₃·b̂·c_A/180 | M₃ₓ₃·b̂·c_I/255 | m₄ + M₃ₓ₃·b̂·c₀]``,
    which is reported; residuals use the exact per-ray model.

With known intrinsics the DLT methods solve M on undistorted pixels and take the pose from
K⁻¹·M (:func:`pose_given_k`); the reported K is the given one.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fusion.camera import Camera, project, to_pixels, undistort_points
from fusion.metrics import (
    DEFAULT_TAU_PX,
    MatchMetrics,
    errors_mm,
    match_metrics,
    reprojection_errors,
)
from fusion.pairs import Pairs

log = logging.getLogger(__name__)

METHODS = ("dlt", "wls", "pnp-lm", "paper-polar")
DEFAULT_METHOD = "pnp-lm"
MIN_PAIRS = 6
# Pairs thinner than this fraction of their extent are treated as coplanar: the DLT's 12 × 12
# system is then rank-deficient up to noise and its M meaningless.
COPLANAR_RATIO = 1e-2
# Labelled pixels are rarely better than this, whatever σ a file claims: the inlier threshold's
# floor, pixels.
MIN_THRESHOLD_PX = 0.5
# Prior standard deviation of the paper-polar range coefficients, metres.
RANGE_PRIOR_M = 0.05


@dataclass(frozen=True)
class RangeCorrection:
    """δr = offset_m + per_dop_m·DoP + per_aop_m·AoP/180° + per_intensity_m·I/255 (metres)."""

    offset_m: float
    per_dop_m: float
    per_aop_m: float
    per_intensity_m: float

    @property
    def coefficients(self) -> np.ndarray:
        return np.array([self.offset_m, self.per_dop_m, self.per_aop_m, self.per_intensity_m])

    def delta_m(self, pairs: Pairs) -> np.ndarray:
        """δr per pair, metres, shape (N,)."""
        return _features(pairs) @ self.coefficients


@dataclass(frozen=True)
class Calibration:
    """A LiDAR → camera calibration and how well it fits its pairs.

    K : ndarray (3, 3), pixels. dist : ndarray (5,), (k1, k2, p1, p2, k3).
    R : ndarray (3, 3); t : ndarray (3,), metres — x_cam = R·x_lidar + t.
    M : ndarray (3, 4) = K·[R | t], third row's first three entries of unit norm.
    method : one of :data:`METHODS`.
    residuals_px : ndarray (N,), Euclidean reprojection error of every input pair, pixels.
    inliers : ndarray (N,), bool — pairs the final fit used.
    K_given : the intrinsics were supplied (not estimated).
    range_correction : paper-polar only.
    M_polar : ndarray (3, 7), paper-polar only.
    ransac_threshold_px : ndarray (N,) or None — per-pair inlier threshold, robust methods.
    """

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    M: np.ndarray
    method: str
    residuals_px: np.ndarray
    inliers: np.ndarray
    K_given: bool = False
    range_correction: RangeCorrection | None = None
    M_polar: np.ndarray | None = None
    ransac_threshold_px: np.ndarray | None = field(default=None, repr=False)

    @property
    def camera(self) -> Camera:
        return Camera(K=self.K, dist=self.dist)

    def to_camera_frame(self, pairs: Pairs) -> np.ndarray:
        """x_cam (N, 3), metres, of the pairs' LiDAR points (range-corrected for paper-polar)."""
        return _to_cam(self.R, self.t, pairs, self.range_correction)

    def project(self, pairs: Pairs) -> np.ndarray:
        """Pixels (N, 2) where the pairs' LiDAR points land."""
        return project(self.to_camera_frame(pairs), self.camera)


# ---------------------------------------------------------------------------------------------
# Checks


def check_pairs(pairs: Pairs, *, need_depth_spread: bool) -> None:
    """Refuse sets the solvers cannot use, with messages naming the argument."""
    n = len(pairs)
    if n < MIN_PAIRS:
        raise ValueError(f"{pairs.source}: need at least {MIN_PAIRS} pairs, got {n}")
    if need_depth_spread:
        ratio, thickness_m = _planarity(pairs.xyz_m)
        if ratio < COPLANAR_RATIO:
            raise ValueError(
                f"{pairs.source}: the 3-D points are coplanar (off-plane spread {thickness_m:.3g} "
                f"m, {ratio:.2g} of their extent); the DLT needs points off one plane — give the "
                "intrinsics (K.json) to use PnP, or add points at other depths"
            )


def _planarity(xyz: np.ndarray) -> tuple[float, float]:
    centred = xyz - xyz.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0:
        return 0.0, 0.0
    return float(sv[2] / sv[0]), float(sv[2] / np.sqrt(len(xyz)))


# ---------------------------------------------------------------------------------------------
# Linear pieces: DLT, composition, decomposition


def _normaliser(points: np.ndarray) -> np.ndarray:
    """Hartley's similarity: centroid to 0, mean distance √d."""
    d = points.shape[1]
    c = points.mean(axis=0)
    mean_dist = np.mean(np.linalg.norm(points - c, axis=1))
    s = np.sqrt(d) / mean_dist if mean_dist > 0 else 1.0
    t = np.eye(d + 1)
    t[:d, :d] *= s
    t[:d, d] = -s * c
    return t


def dlt(
    uv_px: np.ndarray, xyz_m: np.ndarray, *, row_weights: np.ndarray | None = None
) -> np.ndarray:
    """Normalised DLT for M (3, 4) from N ≥ 6 pairs; optional per-pair row weights (N,).

    Minimises Σ wᵢ²·‖algebraic residual‖² (wᵢ = 1 by default) in normalised coordinates. Returns
    M scaled by :func:`normalise_m`.
    """
    uv = np.asarray(uv_px, dtype=np.float64)
    xyz = np.asarray(xyz_m, dtype=np.float64)
    n = len(uv)
    t2 = _normaliser(uv)
    t3 = _normaliser(xyz)
    uvn = uv @ t2[:2, :2].T + t2[:2, 2]
    xh = np.column_stack([xyz @ t3[:3, :3].T + t3[:3, 3], np.ones(n)])
    a = np.zeros((2 * n, 12))
    a[0::2, 0:4] = xh
    a[0::2, 8:12] = -uvn[:, :1] * xh
    a[1::2, 4:8] = xh
    a[1::2, 8:12] = -uvn[:, 1:2] * xh
    if row_weights is not None:
        a *= np.repeat(np.asarray(row_weights, dtype=np.float64), 2)[:, None]
    _, _, vt = np.linalg.svd(a, full_matrices=False)
    pn = vt[-1].reshape(3, 4)
    m = np.linalg.solve(t2, pn @ t3)
    return normalise_m(m, xyz)


def normalise_m(m: np.ndarray, xyz_m: np.ndarray | None = None) -> np.ndarray:
    """M scaled so that ‖M[2, :3]‖ = 1, with the sign that puts most points in front."""
    m = np.asarray(m, dtype=np.float64) / np.linalg.norm(m[2, :3])
    if xyz_m is not None:
        depth = xyz_m @ m[2, :3] + m[2, 3]
        if np.median(depth) < 0:
            m = -m
    elif np.linalg.det(m[:, :3]) < 0:
        m = -m
    return m


def compose(K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """M = K·[R | t], normalised (:func:`normalise_m`)."""
    return normalise_m(np.asarray(K) @ np.column_stack([R, np.ravel(t)]))


def decompose(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K (upper triangular, positive diagonal, K[2, 2] = 1), R (proper rotation) and t of M.

    M must have positive depth for the scene (as :func:`normalise_m` leaves it).
    """
    from scipy.linalg import rq

    m = np.asarray(m, dtype=np.float64)
    if np.linalg.det(m[:, :3]) < 0:
        # A mirrored M (det < 0) cannot be K·R with a proper rotation; flipping the sign of
        # the whole M puts the scene behind the camera, so this is refused upstream.
        raise ValueError("M is mirrored (det M[:, :3] < 0): the pairs fit no real camera")
    k, r = rq(m[:, :3])
    d = np.diag(np.sign(np.diag(k)))
    k = k @ d
    r = d @ r
    scale = k[2, 2]
    k = k / scale
    t = np.linalg.solve(k, m[:, 3]) / scale
    return k, r, t


def pose_given_k(m: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R (proper rotation) and t (metres) of M when K is known: K⁻¹·M ≈ s·[R | t].

    R is the rotation nearest (Frobenius) to K⁻¹·M[:, :3] / s, with s the mean of its singular
    values. M must have positive depth for the scene (as :func:`normalise_m` leaves it).
    """
    a = np.linalg.solve(np.asarray(K, dtype=np.float64), np.asarray(m, dtype=np.float64))
    u, sv, vt = np.linalg.svd(a[:, :3])
    if np.linalg.det(u @ vt) < 0:
        raise ValueError("M is mirrored (det M[:, :3] < 0): the pairs fit no real camera")
    return u @ vt, a[:, 3] / sv.mean()


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Angle of the rotation R_a·R_bᵀ, degrees."""
    # ‖R_a − R_b‖_F = 2√2·sin(θ/2): exact near θ = 0, where arccos of the trace is not.
    d = np.linalg.norm(np.asarray(r_a) - np.asarray(r_b))
    return float(np.degrees(2.0 * np.arcsin(min(d / (2.0 * np.sqrt(2.0)), 1.0))))


# ---------------------------------------------------------------------------------------------
# Residuals


def _features(pairs: Pairs) -> np.ndarray:
    """[1, DoP, AoP/180, I/255] per pair, shape (N, 4)."""
    if not pairs.has_polarization:
        raise ValueError(
            f"{pairs.source}: method paper-polar needs the columns dop, aop and intensity"
        )
    assert pairs.dop is not None and pairs.aop_deg is not None and pairs.intensity is not None
    return np.column_stack(
        [np.ones(len(pairs)), pairs.dop, (pairs.aop_deg % 180.0) / 180.0, pairs.intensity / 255.0]
    )


def _to_cam(
    r: np.ndarray, t: np.ndarray, pairs: Pairs, rc: RangeCorrection | None
) -> np.ndarray:
    xyz = pairs.xyz_m
    if rc is not None:
        rng_m = np.linalg.norm(xyz, axis=1, keepdims=True)
        xyz = xyz + xyz / np.where(rng_m > 0, rng_m, 1.0) * rc.delta_m(pairs)[:, None]
    return xyz @ np.asarray(r).T + np.ravel(t)


def _project_m(m: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    xh = xyz @ m[:, :3].T + m[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(xh[:, 2:3] > 0, xh[:, :2] / xh[:, 2:3], np.nan)


def _residuals_m(m: np.ndarray, uv: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    d = _project_m(m, xyz) - uv
    r = np.hypot(d[:, 0], d[:, 1])
    return np.where(np.isfinite(r), r, np.inf)


# ---------------------------------------------------------------------------------------------
# Solvers


def _wls_m(uv: np.ndarray, xyz: np.ndarray, sigma: np.ndarray, *, passes: int = 2) -> np.ndarray:
    """The paper's weighted DLT with two re-weighting passes (module docstring)."""
    m = dlt(uv, xyz, row_weights=1.0 / sigma)
    w2 = 1.0 / sigma**2
    for _ in range(passes):
        depth = xyz @ m[2, :3] + m[2, 3]
        r = _residuals_m(m, uv, xyz)
        r = np.where(np.isfinite(r), r, 1e6)
        w2 = 1.0 / (sigma**2 + r**2)
        m = dlt(uv, xyz, row_weights=np.sqrt(w2) / np.maximum(np.abs(depth), 1e-9))
    return m


def _ransac_dlt(
    uv: np.ndarray,
    xyz: np.ndarray,
    threshold_px: np.ndarray,
    *,
    seed: int,
    max_iter: int = 2000,
    confidence: float = 0.999,
) -> np.ndarray:
    """Inlier mask (N,) of the best minimal-DLT hypothesis (MSAC scoring, adaptive stop)."""
    rng = np.random.default_rng(seed)
    n = len(uv)
    best_cost = np.inf
    best = np.ones(n, bool)
    needed = max_iter
    i = 0
    thr2 = threshold_px**2
    while i < min(needed, max_iter):
        i += 1
        idx = rng.choice(n, MIN_PAIRS, replace=False)
        if _planarity(xyz[idx])[0] < 1e-3:
            continue
        m = dlt(uv[idx], xyz[idx])
        r2 = _residuals_m(m, uv, xyz) ** 2
        inl = r2 <= thr2
        cost = float(np.sum(np.minimum(r2, thr2)))
        if cost < best_cost and inl.sum() >= MIN_PAIRS:
            best_cost, best = cost, inl
            w = inl.mean()
            p_good = max(w**MIN_PAIRS, 1e-12)
            needed = int(np.ceil(np.log(1 - confidence) / np.log1p(-p_good))) if p_good < 1 else 1
            needed = max(needed, 20)
    log.debug("RANSAC DLT: %d iterations, %d/%d inliers", i, int(best.sum()), n)
    return best


def _rodrigues(rvec: np.ndarray) -> np.ndarray:
    import cv2

    r, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return np.asarray(r)


def _rvec(r: np.ndarray) -> np.ndarray:
    import cv2

    v, _ = cv2.Rodrigues(np.asarray(r, dtype=np.float64))
    return np.asarray(v).ravel()


@dataclass
class _State:
    """What the robust refinement varies: intrinsics (when estimated), pose, range terms."""

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    rc: RangeCorrection | None = None


def _refine(
    state: _State,
    pairs: Pairs,
    *,
    refine_k: bool,
    refine_range: bool,
    f_scale: float = 2.0,
) -> _State:
    """Robust Levenberg–Marquardt-type refinement (trust-region, soft-L1 loss) on ``pairs``.

    Residuals are the pixel errors per axis divided by σᵢ, so ``f_scale`` is in units of σ:
    2σ keeps the loss quadratic for almost every inlier.
    """
    from scipy.optimize import least_squares

    k0 = state.K
    x0 = [_rvec(state.R), np.ravel(state.t)]
    if refine_k:
        x0.append(np.array([k0[0, 0], k0[1, 1], k0[0, 2], k0[1, 2]]))
    if refine_range:
        x0.append(np.zeros(4) if state.rc is None else state.rc.coefficients)
    x0_arr = np.concatenate(x0)
    sigma = pairs.sigma
    uv = pairs.uv_px
    dist = state.dist
    feats = _features(pairs) if refine_range else None
    rng_m = np.linalg.norm(pairs.xyz_m, axis=1)
    unit = pairs.xyz_m / np.where(rng_m > 0, rng_m, 1.0)[:, None]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        r = _rodrigues(x[0:3])
        t = x[3:6]
        k = k0
        j = 6
        if refine_k:
            k = np.array([[x[j], 0.0, x[j + 2]], [0.0, x[j + 1], x[j + 3]], [0.0, 0.0, 1.0]])
            j += 4
        c = x[j : j + 4] if refine_range else None
        return r, t, k, c

    def fun(x: np.ndarray) -> np.ndarray:
        r, t, k, c = unpack(x)
        xyz = pairs.xyz_m
        if c is not None and feats is not None:
            xyz = xyz + unit * (feats @ c)[:, None]
        pc = xyz @ r.T + t
        z = np.where(pc[:, 2] > 1e-6, pc[:, 2], 1e-6)
        # Clamping Z keeps the residual finite (and large) for a point the iterate puts behind
        # the camera, where project() would give NaN.
        px = to_pixels(pc[:, 0] / z, pc[:, 1] / z, k, dist)
        res = ((px - uv) / sigma[:, None]).ravel(order="F")
        if c is not None:
            res = np.concatenate([res, c / RANGE_PRIOR_M])
        return res

    sol = least_squares(fun, x0_arr, loss="soft_l1", f_scale=f_scale, x_scale="jac",
                        method="trf", max_nfev=200)
    r, t, k, c = unpack(sol.x)
    rc = None if c is None else RangeCorrection(*(float(v) for v in c))
    return _State(K=k, dist=dist, R=r, t=np.asarray(t), rc=rc)


def _residuals_state(state: _State, pairs: Pairs) -> np.ndarray:
    uv = project(_to_cam(state.R, state.t, pairs, state.rc), Camera(K=state.K, dist=state.dist))
    r = reprojection_errors(pairs.uv_px, uv)
    return np.where(np.isfinite(r), r, np.inf)


def _pnp_init(pairs: Pairs, camera: Camera, threshold_px: np.ndarray, seed: int) -> _State:
    import cv2

    cv2.setRNGSeed(seed)
    try:
        ok, rvec, tvec, idx = cv2.solvePnPRansac(
            pairs.xyz_m.reshape(-1, 1, 3),
            pairs.uv_px.reshape(-1, 1, 2),
            camera.K,
            camera.dist,
            iterationsCount=2000,
            reprojectionError=float(np.median(threshold_px)),
            confidence=0.999,
            flags=cv2.SOLVEPNP_SQPNP,
        )
    except cv2.error as exc:  # degenerate sets (every pixel the same) trip its assertions
        raise ValueError(f"{pairs.source}: PnP failed on these pairs (degenerate? "
                         f"{exc.err})") from None
    if not ok or idx is None or len(idx) < MIN_PAIRS:
        raise ValueError(f"{pairs.source}: PnP found no consistent pose (too many outliers?)")
    return _State(K=camera.K, dist=camera.dist, R=_rodrigues(rvec), t=np.ravel(tvec))


def _decompose_for(pairs: Pairs, m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`decompose`, with a failure naming where the pairs came from."""
    try:
        return decompose(m)
    except ValueError as exc:
        raise ValueError(f"{pairs.source}: {exc}") from None


def _dlt_init(pairs: Pairs, threshold_px: np.ndarray, seed: int) -> tuple[_State, np.ndarray]:
    inl = _ransac_dlt(pairs.uv_px, pairs.xyz_m, threshold_px, seed=seed)
    m = _wls_m(pairs.uv_px[inl], pairs.xyz_m[inl], pairs.sigma[inl])
    k, r, t = _decompose_for(pairs, m)
    # The robust refinement holds skew at 0: square pixels' rows and columns are orthogonal.
    k[0, 1] = 0.0
    return _State(K=k, dist=np.zeros(5), R=r, t=t), inl


def calibrate(
    pairs: Pairs,
    *,
    method: str = DEFAULT_METHOD,
    camera: Camera | None = None,
    ransac_sigmas: float = 4.0,
    seed: int = 0,
) -> Calibration:
    """Solve the LiDAR → camera calibration from ``pairs`` (methods in the module docstring).

    Parameters
    ----------
    pairs : Pairs, N ≥ 6 (non-coplanar unless ``camera`` is given and the method is
        pnp-lm or paper-polar, which start from PnP).
    method : one of :data:`METHODS`.
    camera : known intrinsics (K, distortion), or None to estimate K.
    ransac_sigmas : inlier threshold of the robust methods, in units of each pair's σ (1 px when
        the pairs carry none), at least 0.5 px: 4σ rejects 0.03 % of Gaussian inliers.
    seed : RANSAC's random seed (results are reproducible).

    Returns
    -------
    Calibration
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    if not ransac_sigmas > 0:
        raise ValueError(f"ransac_sigmas must be > 0, got {ransac_sigmas!r}")
    robust = method in ("pnp-lm", "paper-polar")
    check_pairs(pairs, need_depth_spread=not (robust and camera is not None))
    if method == "paper-polar":
        _features(pairs)  # refuse early when the columns are missing
    n = len(pairs)
    threshold = np.maximum(ransac_sigmas * pairs.sigma, MIN_THRESHOLD_PX)

    if not robust:
        uv = pairs.uv_px if camera is None else undistort_points(pairs.uv_px, camera)
        m = dlt(uv, pairs.xyz_m) if method == "dlt" else _wls_m(uv, pairs.xyz_m, pairs.sigma)
        if camera is None:
            k, r, t = _decompose_for(pairs, m)
            state = _State(K=k, dist=np.zeros(5), R=r, t=t)
        else:
            # The given K is the one reported and used: only the pose comes from M.
            try:
                r, t = pose_given_k(m, camera.K)
            except ValueError as exc:
                raise ValueError(f"{pairs.source}: {exc}") from None
            state = _State(K=camera.K, dist=camera.dist, R=r, t=t)
        inliers = np.ones(n, bool)
        res = _residuals_state(state, pairs)
        return _result(state, method, res, inliers, camera is not None, None)

    if camera is not None:
        state = _pnp_init(pairs, camera, threshold, seed)
    else:
        state, _ = _dlt_init(pairs, threshold, seed)
    refine_k = camera is None
    inliers = _residuals_state(state, pairs) <= threshold
    for _ in range(3):
        if inliers.sum() < MIN_PAIRS:
            raise ValueError(f"{pairs.source}: fewer than {MIN_PAIRS} inliers after RANSAC")
        state = _refine(state, pairs.subset(inliers), refine_k=refine_k, refine_range=False)
        new = _residuals_state(state, pairs) <= threshold
        if np.array_equal(new, inliers):
            break
        inliers = new
    if method == "paper-polar":
        state = _refine(state, pairs.subset(inliers), refine_k=refine_k, refine_range=True)
        inliers = _residuals_state(state, pairs) <= threshold
    res = _residuals_state(state, pairs)
    return _result(state, method, res, inliers, camera is not None, threshold, pairs)


def _result(
    state: _State,
    method: str,
    residuals: np.ndarray,
    inliers: np.ndarray,
    k_given: bool,
    threshold: np.ndarray | None,
    pairs: Pairs | None = None,
) -> Calibration:
    m = compose(state.K, state.R, state.t)
    m_polar = None
    if state.rc is not None and pairs is not None:
        sel = pairs.xyz_m[inliers] if inliers.any() else pairs.xyz_m
        b = (sel / np.linalg.norm(sel, axis=1, keepdims=True)).mean(axis=0)
        b /= np.linalg.norm(b)
        mb = m[:, :3] @ b
        c = state.rc
        m_polar = np.column_stack(
            [m[:, :3], mb * c.per_dop_m, mb * c.per_aop_m / 180.0, mb * c.per_intensity_m / 255.0,
             m[:, 3] + mb * c.offset_m]
        )
    return Calibration(
        K=state.K,
        dist=state.dist,
        R=state.R,
        t=np.asarray(state.t, dtype=np.float64),
        M=m,
        method=method,
        residuals_px=residuals,
        inliers=inliers,
        K_given=k_given,
        range_correction=state.rc,
        M_polar=m_polar,
        ransac_threshold_px=threshold,
    )


# ---------------------------------------------------------------------------------------------
# Evaluation


def evaluate(calib: Calibration, pairs: Pairs, *, tau_px: float = DEFAULT_TAU_PX) -> MatchMetrics:
    """The paper's matching rate and errors (:mod:`fusion.metrics`) of ``calib`` on ``pairs``."""
    return match_metrics(*pair_errors(calib, pairs), tau_px=tau_px)


def pair_errors(calib: Calibration, pairs: Pairs) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection error (px) and metric error at the point's depth (mm) per pair, (N,) each."""
    r = reprojection_errors(pairs.uv_px, calib.project(pairs))
    e = errors_mm(pairs.uv_px, calib.to_camera_frame(pairs), calib.camera)
    return r, e


def kfold(
    pairs: Pairs,
    *,
    method: str = DEFAULT_METHOD,
    camera: Camera | None = None,
    folds: int = 5,
    seed: int = 0,
    tau_px: float = DEFAULT_TAU_PX,
    **options: Any,
) -> MatchMetrics:
    """Held-out metrics: each pair is scored by a calibration fitted without its fold.

    Pairs are dealt into ``folds`` folds by a permutation drawn from ``seed``; every pair is
    held out exactly once, and the metrics are taken over all held-out pairs together.
    """
    n = len(pairs)
    if folds < 2:
        raise ValueError(f"folds must be >= 2, got {folds}")
    if n - int(np.ceil(n / folds)) < MIN_PAIRS:
        raise ValueError(
            f"{pairs.source}: {n} pairs are too few for {folds}-fold evaluation "
            f"(each fit needs {MIN_PAIRS})"
        )
    order = np.random.default_rng(seed).permutation(n)
    r = np.full(n, np.nan)
    e = np.full(n, np.nan)
    for test in np.array_split(order, folds):
        train = np.setdiff1d(order, test)
        cal = calibrate(pairs.subset(train), method=method, camera=camera, seed=seed, **options)
        r[test], e[test] = pair_errors(cal, pairs.subset(test))
    return match_metrics(r, e, tau_px=tau_px)


def to_record(
    calib: Calibration,
    metrics: MatchMetrics,
    heldout: MatchMetrics | None,
    *,
    size: tuple[int, int] | None = None,
    folds: int = 5,
) -> dict[str, Any]:
    """The CALIB.json document (keys as the command-line contract states).

    ``folds`` is recorded with the held-out block: the number :func:`kfold` was run with.
    """
    keys = ("matching_rate", "tau_px", "e_avg_px", "e_max_px", "e_avg_mm", "e_max_mm")
    m = {k: getattr(metrics, k) for k in keys}
    m["n"] = metrics.n
    m["heldout"] = None if heldout is None else {
        **{k: getattr(heldout, k) for k in keys}, "n": heldout.n, "folds": folds
    }
    doc: dict[str, Any] = {
        "K": calib.K.tolist(),
        "dist": calib.dist.tolist(),
        "R": calib.R.tolist(),
        "t": calib.t.tolist(),
        "M": calib.M.tolist(),
        "method": calib.method,
        "K_given": calib.K_given,
        "residuals_px": calib.residuals_px.tolist(),
        "inliers": [bool(b) for b in calib.inliers],
        "metrics": m,
    }
    if size is not None:
        doc["size"] = list(size)
    if calib.range_correction is not None and calib.M_polar is not None:
        rc = calib.range_correction
        doc["range_correction"] = {
            "offset_m": rc.offset_m,
            "per_dop_m": rc.per_dop_m,
            "per_aop_m": rc.per_aop_m,
            "per_intensity_m": rc.per_intensity_m,
            "features": "dr = offset_m + per_dop_m*dop + per_aop_m*aop/180 + per_intensity_m*I/255",
        }
        doc["M_polar"] = calib.M_polar.tolist()
    return doc

