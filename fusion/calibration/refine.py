"""Robust non-linear refinement of a calibration on pixel residuals (soft-L1, trust region)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.calibration.model import RangeCorrection, range_features, to_cam
from fusion.camera import Camera, distort, project, to_pixels
from fusion.metrics import reprojection_errors
from fusion.pairs import Pairs

# Prior standard deviation of the paper-polar range coefficients, metres.
RANGE_PRIOR_M = 0.05


def pair_features(pairs: Pairs) -> np.ndarray:
    """:func:`range_features` of the pairs' DoP, AoP and intensity columns, (N, 4)."""
    return range_features(pairs.dop, pairs.aop_deg, pairs.intensity, source=pairs.source)


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector (3,), radians."""
    import cv2

    r, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return np.asarray(r)


def rvec_of(r: np.ndarray) -> np.ndarray:
    """Rotation vector (3,), radians, of a rotation matrix (3, 3)."""
    import cv2

    v, _ = cv2.Rodrigues(np.asarray(r, dtype=np.float64))
    return np.asarray(v).ravel()


@dataclass
class State:
    """What the robust refinement varies: intrinsics (when estimated), pose, range terms."""

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    rc: RangeCorrection | None = None


def residuals_state(state: State, pairs: Pairs) -> np.ndarray:
    """Pixel error (N,) of every pair under ``state``; inf where a point is behind the camera."""
    feats = pair_features(pairs) if state.rc is not None else None
    x_cam = to_cam(state.R, state.t, pairs.xyz_m, state.rc, feats)
    uv = project(x_cam, Camera(K=state.K, dist=state.dist))
    r = reprojection_errors(pairs.uv_px, uv)
    return np.where(np.isfinite(r), r, np.inf)


@dataclass
class Problem:
    """The refinement's residuals and their Jacobian over the parameter vector x.

    x = [rotation vector (3,), t (3,), then fx, fy, cx, cy when ``refine_k``, then the four
    range coefficients when ``refine_range``]. Residuals: u errors of every pair, then v errors,
    each divided by its σ, then (``refine_range``) the coefficients over their prior σ.
    """

    pairs: Pairs
    k0: np.ndarray
    dist: np.ndarray
    refine_k: bool
    refine_range: bool
    feats: np.ndarray | None
    unit: np.ndarray

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        r = rodrigues(x[0:3])
        t = x[3:6]
        k = self.k0
        j = 6
        if self.refine_k:
            k = np.array([[x[j], 0.0, x[j + 2]], [0.0, x[j + 1], x[j + 3]], [0.0, 0.0, 1.0]])
            j += 4
        c = x[j : j + 4] if self.refine_range else None
        return r, t, k, c

    def _points(self, c: np.ndarray | None) -> np.ndarray:
        xyz = self.pairs.xyz_m
        if c is not None and self.feats is not None:
            xyz = xyz + self.unit * (self.feats @ c)[:, None]
        return xyz

    def fun(self, x: np.ndarray) -> np.ndarray:
        r, t, k, c = self.unpack(x)
        pc = self._points(c) @ r.T + t
        z = np.where(pc[:, 2] > 1e-6, pc[:, 2], 1e-6)
        # Clamping Z keeps the residual finite (and large) for a point the iterate puts behind
        # the camera, where project() would give NaN.
        px = to_pixels(pc[:, 0] / z, pc[:, 1] / z, k, self.dist)
        res = ((px - self.pairs.uv_px) / self.pairs.sigma[:, None]).ravel(order="F")
        if c is not None:
            res = np.concatenate([res, c / RANGE_PRIOR_M])
        return res

    def jac(self, x: np.ndarray) -> np.ndarray:
        """Analytic ∂residuals/∂x, (2N [+4], len(x)): the chain pose → camera frame →
        normalised → distorted → pixels (:mod:`fusion.camera`), in place of SciPy's finite
        differences, which cost one residual evaluation per parameter per iteration."""
        import cv2

        r, t, k, c = self.unpack(x)
        xyz = self._points(c)
        _, dr = cv2.Rodrigues(np.asarray(x[0:3], dtype=np.float64).reshape(3, 1))
        pc = xyz @ r.T + t
        front = pc[:, 2] > 1e-6
        z = np.where(front, pc[:, 2], 1e-6)
        xn, yn = pc[:, 0] / z, pc[:, 1] / z
        k1, k2, p1, p2, k3 = self.dist
        r2 = xn * xn + yn * yn
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        d_radial = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3)  # ∂radial/∂r²
        a = radial + 2.0 * xn * xn * d_radial + 2.0 * p1 * yn + 6.0 * p2 * xn  # ∂x''/∂x'
        b = 2.0 * xn * yn * d_radial + 2.0 * p1 * xn + 2.0 * p2 * yn  # ∂x''/∂y' = ∂y''/∂x'
        d = radial + 2.0 * yn * yn * d_radial + 6.0 * p1 * yn + 2.0 * p2 * xn  # ∂y''/∂y'
        w = 1.0 / (self.pairs.sigma * z)
        # ∂(u/σ)/∂pc and ∂(v/σ)/∂pc per point, (N, 3); the clamped Z is a constant.
        g_u = np.empty((len(z), 3))
        g_v = np.empty((len(z), 3))
        g_u[:, 0] = (k[0, 0] * a + k[0, 1] * b) * w
        g_u[:, 1] = (k[0, 0] * b + k[0, 1] * d) * w
        g_v[:, 0] = k[1, 1] * b * w
        g_v[:, 1] = k[1, 1] * d * w
        for g in (g_u, g_v):
            g[:, 2] = np.where(front, -(g[:, 0] * xn + g[:, 1] * yn), 0.0)
        # ∂pc/∂rvec_i = ∂R/∂rvec_i · xyz: column 3i+a of ``rot`` is its axis a.
        rot = (xyz @ np.asarray(dr).reshape(9, 3).T).reshape(-1, 3, 3)
        out = np.zeros((2 * len(z) + (4 if c is not None else 0), len(x)))
        n = len(z)
        for rows, g in ((slice(0, n), g_u), (slice(n, 2 * n), g_v)):
            out[rows, 0:3] = np.einsum("nia,na->ni", rot, g)
            out[rows, 3:6] = g
            if c is not None and self.feats is not None:
                along = np.einsum("na,na->n", self.unit @ r.T, g)
                out[rows, len(x) - 4 :] = along[:, None] * self.feats
        if self.refine_k:
            xd, yd = distort(xn, yn, self.dist)
            inv_sigma = 1.0 / self.pairs.sigma
            out[:n, 6] = xd * inv_sigma
            out[:n, 8] = inv_sigma
            out[n : 2 * n, 7] = yd * inv_sigma
            out[n : 2 * n, 9] = inv_sigma
        if c is not None:
            out[2 * n :, len(x) - 4 :] = np.eye(4) / RANGE_PRIOR_M
        return out


def problem(state: State, pairs: Pairs, *, refine_k: bool, refine_range: bool) -> tuple[
    Problem, np.ndarray
]:
    """The refinement's :class:`Problem` on ``pairs`` and its start x0 from ``state``."""
    k0 = state.K
    x0 = [rvec_of(state.R), np.ravel(state.t)]
    if refine_k:
        x0.append(np.array([k0[0, 0], k0[1, 1], k0[0, 2], k0[1, 2]]))
    if refine_range:
        x0.append(np.zeros(4) if state.rc is None else state.rc.coefficients)
    rng_m = np.linalg.norm(pairs.xyz_m, axis=1)
    unit = pairs.xyz_m / np.where(rng_m > 0, rng_m, 1.0)[:, None]
    prob = Problem(pairs=pairs, k0=k0, dist=state.dist, refine_k=refine_k,
                   refine_range=refine_range,
                   feats=pair_features(pairs) if refine_range else None, unit=unit)
    return prob, np.concatenate(x0)


def refine(
    state: State,
    pairs: Pairs,
    *,
    refine_k: bool,
    refine_range: bool,
    f_scale: float = 2.0,
) -> State:
    """Robust Levenberg–Marquardt-type refinement (trust-region, soft-L1 loss) on ``pairs``.

    Residuals are the pixel errors per axis divided by σᵢ, so ``f_scale`` is in units of σ:
    2σ keeps the loss quadratic for almost every inlier.
    """
    from scipy.optimize import least_squares

    prob, x0 = problem(state, pairs, refine_k=refine_k, refine_range=refine_range)
    sol = least_squares(prob.fun, x0, jac=prob.jac, loss="soft_l1", f_scale=f_scale,
                        x_scale="jac", method="trf", max_nfev=200)
    r, t, k, c = prob.unpack(sol.x)
    rc = None if c is None else RangeCorrection(*(float(v) for v in c))
    return State(K=k, dist=state.dist, R=r, t=np.asarray(t), rc=rc)
