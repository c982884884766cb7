"""The solvers: normalised DLT, the paper's weighted least squares, RANSAC + robust refinement
(``pnp-lm``) and the polarization-augmented ``paper-polar`` (methods in :mod:`fusion.calibration`).
"""

from __future__ import annotations

import logging

import numpy as np

from fusion.calibration.dlt import (
    compose,
    decompose,
    dlt,
    dlt_batch,
    planarity,
    pose_given_k,
    residuals_m,
    residuals_m_batch,
)
from fusion.calibration.model import DEFAULT_METHOD, METHODS, Calibration
from fusion.calibration.refine import (
    State,
    pair_features,
    refine,
    residuals_state,
    rodrigues,
)
from fusion.camera import Camera, undistort_points
from fusion.pairs import Pairs

log = logging.getLogger(__name__)

MIN_PAIRS = 6
# Pairs thinner than this fraction of their extent are treated as coplanar: the DLT's 12 × 12
# system is then rank-deficient up to noise and its M meaningless.
COPLANAR_RATIO = 1e-2
# Labelled pixels are rarely better than this, whatever σ a file claims: the inlier threshold's
# floor, pixels.
MIN_THRESHOLD_PX = 0.5


# ---------------------------------------------------------------------------------------------
# Checks


def check_pairs(pairs: Pairs, *, need_depth_spread: bool) -> None:
    """Refuse sets the solvers cannot use, with messages naming the argument."""
    n = len(pairs)
    if n < MIN_PAIRS:
        raise ValueError(f"{pairs.source}: need at least {MIN_PAIRS} pairs, got {n}")
    if need_depth_spread:
        ratio, thickness_m = planarity(pairs.xyz_m)
        if ratio < COPLANAR_RATIO:
            raise ValueError(
                f"{pairs.source}: the 3-D points are coplanar (off-plane spread {thickness_m:.3g} "
                f"m, {ratio:.2g} of their extent); the DLT needs points off one plane — give the "
                "intrinsics (K.json) to use PnP, or add points at other depths"
            )


# ---------------------------------------------------------------------------------------------
# Solvers


def _wls_m(uv: np.ndarray, xyz: np.ndarray, sigma: np.ndarray, *, passes: int = 2) -> np.ndarray:
    """The paper's weighted DLT with two re-weighting passes (module docstring)."""
    m = dlt(uv, xyz, row_weights=1.0 / sigma)
    w2 = 1.0 / sigma**2
    for _ in range(passes):
        depth = xyz @ m[2, :3] + m[2, 3]
        r = residuals_m(m, uv, xyz)
        r = np.where(np.isfinite(r), r, 1e6)
        w2 = 1.0 / (sigma**2 + r**2)
        m = dlt(uv, xyz, row_weights=np.sqrt(w2) / np.maximum(np.abs(depth), 1e-9))
    return m


def _samples(rng: np.random.Generator, n: int, b: int) -> np.ndarray:
    """``b`` samples of :data:`MIN_PAIRS` distinct indices below ``n``, (b, 6): drawn with
    replacement, the rows that repeat an index drawn again (rare once n ≫ 6)."""
    idx = rng.integers(0, n, (b, MIN_PAIRS))
    while True:
        srt = np.sort(idx, axis=1)
        dup = np.any(srt[:, 1:] == srt[:, :-1], axis=1)
        if not dup.any():
            return idx
        idx[dup] = rng.integers(0, n, (int(dup.sum()), MIN_PAIRS))


def _not_coplanar(pts: np.ndarray) -> np.ndarray:
    """Which of the samples (B, k, 3) span 3-D: the scatter's determinant against its trace
    cubed (λ₀λ₁λ₂ / (Σλ/3)³), 1e-9 about the off-plane spread of 1e-3 of :func:`planarity`,
    without a batched SVD."""
    c = pts - pts.mean(axis=1, keepdims=True)
    scatter = np.swapaxes(c, 1, 2) @ c
    tr = np.trace(scatter, axis1=1, axis2=2) / 3
    return np.linalg.det(scatter) > 1e-9 * np.maximum(tr, 1e-300) ** 3


def _ransac_dlt(
    uv: np.ndarray,
    xyz: np.ndarray,
    threshold_px: np.ndarray,
    *,
    seed: int,
    max_iter: int = 2000,
    confidence: float = 0.999,
    batch: int = 32,
) -> np.ndarray:
    """Inlier mask (N,) of the best DLT hypothesis: LO-RANSAC with MSAC scoring.

    Minimal 6-pair DLTs are drawn ``batch`` at a time, solved by one batched SVD
    (:func:`dlt_batch`) and scored against every pair at once. The best of a batch, when it
    beats the best so far, is polished (local optimisation): the DLT on its inliers, weighted
    by 1/threshold, re-scored, twice. The adaptive stop takes the polished model's inlier
    ratio: a minimal DLT on noisy pairs sees far fewer inliers than the model its all-inlier
    sample stands for, and stopping on its own ratio ran the count into the hundreds.
    """
    rng = np.random.default_rng(seed)
    n = len(uv)
    # Scoring holds batch × n × 4 floats at once: fewer hypotheses a batch on huge sets.
    batch = int(np.clip(2_000_000 // max(n, 1), 1, batch))
    thr2 = threshold_px**2
    best_cost = np.inf
    best = np.ones(n, bool)
    needed = max_iter
    drawn = 0
    while drawn < min(needed, max_iter):
        b = min(batch, max_iter - drawn)
        drawn += b
        idx = _samples(rng, n, b)
        pts = xyz[idx]
        ok = _not_coplanar(pts)
        if not ok.any():
            continue
        r2 = residuals_m_batch(dlt_batch(uv[idx[ok]], pts[ok]), uv, xyz) ** 2
        costs = np.minimum(r2, thr2).sum(axis=1)
        j = int(np.argmin(costs))
        if costs[j] >= best_cost:
            continue
        cost, inl = float(costs[j]), r2[j] <= thr2
        for _ in range(2):
            if inl.sum() < 2 * MIN_PAIRS:
                break
            r2_lo = residuals_m(dlt(uv[inl], xyz[inl], row_weights=1.0 / threshold_px[inl]),
                                uv, xyz) ** 2
            cost_lo = float(np.sum(np.minimum(r2_lo, thr2)))
            if cost_lo >= cost:
                break
            cost, inl = cost_lo, r2_lo <= thr2
        if cost < best_cost and inl.sum() >= MIN_PAIRS:
            best_cost, best = cost, inl
            p_good = max(inl.mean() ** MIN_PAIRS, 1e-12)
            needed = int(np.ceil(np.log(1 - confidence) / np.log1p(-p_good))) if p_good < 1 else 1
    log.debug("RANSAC DLT: %d samples, %d/%d inliers", drawn, int(best.sum()), n)
    return best


def _pnp_init(pairs: Pairs, camera: Camera, threshold_px: np.ndarray, seed: int) -> State:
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
    return State(K=camera.K, dist=camera.dist, R=rodrigues(rvec), t=np.ravel(tvec))


def _decompose_for(pairs: Pairs, m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`decompose`, with a failure naming where the pairs came from."""
    try:
        return decompose(m)
    except ValueError as exc:
        raise ValueError(f"{pairs.source}: {exc}") from None


def _dlt_init(pairs: Pairs, threshold_px: np.ndarray, seed: int) -> tuple[State, np.ndarray]:
    inl = _ransac_dlt(pairs.uv_px, pairs.xyz_m, threshold_px, seed=seed)
    m = _wls_m(pairs.uv_px[inl], pairs.xyz_m[inl], pairs.sigma[inl])
    k, r, t = _decompose_for(pairs, m)
    # The robust refinement holds skew at 0: square pixels' rows and columns are orthogonal.
    k[0, 1] = 0.0
    return State(K=k, dist=np.zeros(5), R=r, t=t), inl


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
        pair_features(pairs)  # refuse early when the columns are missing
    n = len(pairs)
    threshold = np.maximum(ransac_sigmas * pairs.sigma, MIN_THRESHOLD_PX)

    if not robust:
        uv = pairs.uv_px if camera is None else undistort_points(pairs.uv_px, camera)
        m = dlt(uv, pairs.xyz_m) if method == "dlt" else _wls_m(uv, pairs.xyz_m, pairs.sigma)
        if camera is None:
            k, r, t = _decompose_for(pairs, m)
            state = State(K=k, dist=np.zeros(5), R=r, t=t)
        else:
            # The given K is the one reported and used: only the pose comes from M.
            try:
                r, t = pose_given_k(m, camera.K)
            except ValueError as exc:
                raise ValueError(f"{pairs.source}: {exc}") from None
            state = State(K=camera.K, dist=camera.dist, R=r, t=t)
        inliers = np.ones(n, bool)
        res = residuals_state(state, pairs)
        return _result(state, method, res, inliers, camera is not None, None,
                       size=None if camera is None else camera.size)

    if camera is not None:
        state = _pnp_init(pairs, camera, threshold, seed)
    else:
        state, _ = _dlt_init(pairs, threshold, seed)
    refine_k = camera is None
    inliers = residuals_state(state, pairs) <= threshold
    for _ in range(3):
        if inliers.sum() < MIN_PAIRS:
            raise ValueError(f"{pairs.source}: fewer than {MIN_PAIRS} inliers after RANSAC")
        state = refine(state, pairs.subset(inliers), refine_k=refine_k, refine_range=False)
        new = residuals_state(state, pairs) <= threshold
        if np.array_equal(new, inliers):
            break
        inliers = new
    if method == "paper-polar":
        state = refine(state, pairs.subset(inliers), refine_k=refine_k, refine_range=True)
        inliers = residuals_state(state, pairs) <= threshold
    res = residuals_state(state, pairs)
    return _result(state, method, res, inliers, camera is not None, threshold, pairs,
                   size=None if camera is None else camera.size)


def _result(
    state: State,
    method: str,
    residuals: np.ndarray,
    inliers: np.ndarray,
    k_given: bool,
    threshold: np.ndarray | None,
    pairs: Pairs | None = None,
    size: tuple[int, int] | None = None,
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
        size=size,
    )
