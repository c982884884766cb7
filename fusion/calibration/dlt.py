"""The linear algebra of the projection matrix M = K·[R | t]: the normalised DLT, composing M
and taking it apart again (RQ), and the pose from M when K is known."""

from __future__ import annotations

import numpy as np


def planarity(xyz: np.ndarray) -> tuple[float, float]:
    """(off-plane spread / extent, off-plane RMS thickness in metres) of points (N, 3)."""
    centred = xyz - xyz.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0:
        return 0.0, 0.0
    return float(sv[2] / sv[0]), float(sv[2] / np.sqrt(len(xyz)))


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


def project_m(m: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of points (N, 3) through M, no distortion; NaN behind the camera."""
    xh = xyz @ m[:, :3].T + m[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(xh[:, 2:3] > 0, xh[:, :2] / xh[:, 2:3], np.nan)


def residuals_m(m: np.ndarray, uv: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Pixel distance (N,) between ``uv`` and the points through M; inf behind the camera."""
    d = project_m(m, xyz) - uv
    r = np.hypot(d[:, 0], d[:, 1])
    return np.where(np.isfinite(r), r, np.inf)


def dlt_batch(uv_px: np.ndarray, xyz_m: np.ndarray) -> np.ndarray:
    """Normalised DLT of many small sets at once: M (B, 3, 4) from B sets of k ≥ 6 pairs,
    ``uv_px`` (B, k, 2) and ``xyz_m`` (B, k, 3); each M scaled as :func:`normalise_m` scales
    it against its own points. One batched SVD instead of B calls of :func:`dlt`."""
    uv = np.asarray(uv_px, dtype=np.float64)
    xyz = np.asarray(xyz_m, dtype=np.float64)
    b, k = uv.shape[:2]
    c2, c3 = uv.mean(axis=1, keepdims=True), xyz.mean(axis=1, keepdims=True)
    # Hartley's similarity per set (:func:`_normaliser`): mean distance √2 and √3.
    s2 = np.sqrt(2) / np.maximum(np.linalg.norm(uv - c2, axis=2).mean(axis=1), 1e-300)
    s3 = np.sqrt(3) / np.maximum(np.linalg.norm(xyz - c3, axis=2).mean(axis=1), 1e-300)
    uvn = (uv - c2) * s2[:, None, None]
    xh = np.concatenate([(xyz - c3) * s3[:, None, None], np.ones((b, k, 1))], axis=2)
    a = np.zeros((b, 2 * k, 12))
    a[:, 0::2, 0:4] = xh
    a[:, 0::2, 8:12] = -uvn[:, :, :1] * xh
    a[:, 1::2, 4:8] = xh
    a[:, 1::2, 8:12] = -uvn[:, :, 1:2] * xh
    # The last entry of normalised M is the depth of the points' centroid, never 0 for points
    # in front: fixed to 1, the least-squares rest is one batched 11 × 11 solve, a hundredth of
    # the time of a batched SVD on small matrices. A singular batch falls back to the SVD.
    try:
        ata = np.swapaxes(a[:, :, :11], 1, 2)
        x = np.linalg.solve(ata @ a[:, :, :11], -(ata @ a[:, :, 11:]))[:, :, 0]
        pn = np.concatenate([x, np.ones((b, 1))], axis=1).reshape(b, 3, 4)
    except np.linalg.LinAlgError:
        pn = np.linalg.svd(a)[2][:, -1].reshape(b, 3, 4)
    # M = T2⁻¹·Pn·T3, the similarities written out.
    t3 = np.zeros((b, 4, 4))
    t3[:, :3, :3] = s3[:, None, None] * np.eye(3)
    t3[:, :3, 3] = -s3[:, None] * c3[:, 0]
    t3[:, 3, 3] = 1.0
    t2_inv = np.zeros((b, 3, 3))
    t2_inv[:, :2, :2] = np.eye(2) / s2[:, None, None]
    t2_inv[:, :2, 2] = c2[:, 0]
    t2_inv[:, 2, 2] = 1.0
    m = t2_inv @ pn @ t3
    m /= np.linalg.norm(m[:, 2, :3], axis=1)[:, None, None]
    depth = (xyz @ m[:, 2, :3, None])[:, :, 0] + m[:, 2, 3:]
    return m * np.where(np.median(depth, axis=1) < 0, -1.0, 1.0)[:, None, None]


def residuals_m_batch(m: np.ndarray, uv: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """:func:`residuals_m` of many M (B, 3, 4) at once: pixel distances (B, N), inf behind."""
    xh = m[:, :, :3] @ xyz.T + m[:, :, 3:]  # (B, 3, N): matmul, not einsum (BLAS)
    z = xh[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.hypot(xh[:, 0] / z - uv[:, 0], xh[:, 1] / z - uv[:, 1])
    return np.where((z > 0) & np.isfinite(r), r, np.inf)
