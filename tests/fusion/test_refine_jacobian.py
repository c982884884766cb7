"""The refinement's analytic Jacobian against central finite differences of its residuals."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.calibration.refine import State, problem, rodrigues
from fusion.pairs import Pairs

K_PAL = np.array([[885.0, 0.4, 360.0], [0.0, 964.0, 288.0], [0.0, 0.0, 1.0]])
DISTORTIONS = {"none": np.zeros(5), "opencv": np.array([-0.21, 0.07, 0.003, -0.002, 0.015])}


def _central_difference(fun, x: np.ndarray, step: float = 1e-6) -> np.ndarray:
    cols = []
    for j in range(len(x)):
        h = step * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        cols.append((fun(xp) - fun(xm)) / (2.0 * h))
    return np.column_stack(cols)


def _random_problem(rng: np.random.Generator, dist: np.ndarray, *, refine_k: bool,
                    refine_range: bool):
    n = 40
    r = rodrigues(rng.uniform(-0.6, 0.6, 3))
    t = rng.uniform(-0.3, 0.3, 3)
    # Points 1.5–6 m in front of the camera, across the wide image (|x'|, |y'| up to ~0.5).
    x_cam = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.4, 0.4, n), np.ones(n)])
    x_cam *= rng.uniform(1.5, 6.0, n)[:, None]
    xyz = (x_cam - t) @ r
    uv = rng.uniform(0, 700, (n, 2))
    pairs = Pairs(uv, xyz, sigma_px=rng.uniform(0.2, 1.0, n), dop=rng.uniform(0, 1, n),
                  aop_deg=rng.uniform(0, 180, n), intensity=rng.uniform(0, 255, n),
                  source="random")
    k = K_PAL.copy()
    if refine_k:
        k[0, 1] = 0.0  # the refinement frees fx, fy, cx, cy and holds skew at 0
    state = State(K=k, dist=dist, R=r, t=t)
    prob, x0 = problem(state, pairs, refine_k=refine_k, refine_range=refine_range)
    if refine_range:
        x0[-4:] = rng.normal(0, 0.02, 4)
    return prob, x0


@pytest.mark.parametrize("refine_range", [False, True], ids=["pose", "range"])
@pytest.mark.parametrize("refine_k", [False, True], ids=["K-fixed", "K-free"])
@pytest.mark.parametrize("dist_name", list(DISTORTIONS))
def test_analytic_jacobian_matches_central_differences(rng, dist_name, refine_k, refine_range):
    for _ in range(5):
        prob, x0 = _random_problem(rng, DISTORTIONS[dist_name], refine_k=refine_k,
                                   refine_range=refine_range)
        analytic = prob.jac(x0)
        numeric = _central_difference(prob.fun, x0)
        assert analytic.shape == numeric.shape == (len(prob.fun(x0)), len(x0))
        # Relative to each column's scale: pixels per radian, metre and pixel differ by 1e3.
        scale = np.abs(numeric).max(axis=0)
        rel = np.abs(analytic - numeric).max(axis=0) / scale
        assert rel.max() < 1e-6, f"worst column {int(np.argmax(rel))}: {rel.max():.2e}"
