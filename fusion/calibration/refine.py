"""Robust non-linear refinement of a calibration on pixel residuals (soft-L1, trust region)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.calibration.model import RangeCorrection, range_features, to_cam
from fusion.camera import Camera, project, to_pixels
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

    k0 = state.K
    x0 = [rvec_of(state.R), np.ravel(state.t)]
    if refine_k:
        x0.append(np.array([k0[0, 0], k0[1, 1], k0[0, 2], k0[1, 2]]))
    if refine_range:
        x0.append(np.zeros(4) if state.rc is None else state.rc.coefficients)
    x0_arr = np.concatenate(x0)
    sigma = pairs.sigma
    uv = pairs.uv_px
    dist = state.dist
    feats = pair_features(pairs) if refine_range else None
    rng_m = np.linalg.norm(pairs.xyz_m, axis=1)
    unit = pairs.xyz_m / np.where(rng_m > 0, rng_m, 1.0)[:, None]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        r = rodrigues(x[0:3])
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
    return State(K=k, dist=dist, R=r, t=np.asarray(t), rc=rc)
