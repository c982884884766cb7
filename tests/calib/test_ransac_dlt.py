"""The K-free RANSAC start: the batched minimal DLT against the one-at-a-time DLT, and the
LO-RANSAC inlier mask against the outliers planted in a synthetic set."""

from __future__ import annotations

import numpy as np

from app.demo import make_scene
from fusion.calibration.dlt import dlt, dlt_batch, residuals_m, residuals_m_batch


def _exact(rng, n=60):
    scene = make_scene(rng, n_pairs=n, pixel_sigma_px=0.0, range_sigma_m=0.0,
                       outlier_fraction=0.0, walk_m_per_decade=0.0)
    from fusion.calibration import compose

    return scene, compose(scene.camera.K, scene.R, scene.t)


def test_batched_dlt_is_the_dlt_sample_by_sample(rng):
    scene, m_true = _exact(rng)
    uv, xyz = scene.pairs.uv_px, scene.pairs.xyz_m
    idx = np.stack([rng.choice(len(uv), 6, replace=False) for _ in range(20)])
    m = dlt_batch(uv[idx], xyz[idx])
    # Noise-free minimal samples: every M is the true one (rounding through the solves).
    np.testing.assert_allclose(m, np.broadcast_to(m_true, m.shape), atol=1e-6)
    # On noisy larger samples the batched solve (last entry fixed) and the SVD minimise the
    # same algebraic error under different scale constraints: close, not equal.
    noisy = uv + rng.normal(0, 0.5, uv.shape)
    idx12 = np.stack([rng.choice(len(uv), 12, replace=False) for _ in range(10)])
    mb = dlt_batch(noisy[idx12], xyz[idx12])
    for k in range(10):
        ms = dlt(noisy[idx12[k]], xyz[idx12[k]])
        r_b = residuals_m(mb[k], noisy[idx12[k]], xyz[idx12[k]])
        r_s = residuals_m(ms, noisy[idx12[k]], xyz[idx12[k]])
        assert np.sqrt(np.mean(r_b**2)) < 1.5 * np.sqrt(np.mean(r_s**2)) + 1e-9
    r = residuals_m_batch(m[:3], uv, xyz)
    np.testing.assert_allclose(r, np.stack([residuals_m(mk, uv, xyz) for mk in m[:3]]),
                               atol=1e-9)


def test_lo_ransac_finds_the_planted_outliers(rng):
    from fusion.calibration.solve import _ransac_dlt

    scene, _ = _exact(rng, n=200)
    uv = scene.pairs.uv_px + rng.normal(0, 0.5, (200, 2))
    bad = rng.random(200) < 0.3  # 30 %: the adaptive stop needs dozens of samples, not one
    uv[bad] += rng.choice([-1, 1], (int(bad.sum()), 2)) * rng.uniform(10, 60, (int(bad.sum()), 2))
    inl = _ransac_dlt(uv, scene.pairs.xyz_m, np.full(200, 2.5), seed=3)
    assert not (inl & bad).any()
    assert (inl | bad).mean() >= 0.99  # a 0.5 px pair outside 2.5 px is a 5σ event
