"""The calibration stimulus carries its truth: exact pairs project as K, R, t say."""

from __future__ import annotations

import numpy as np

from sim.stimulus import calibration_pairs


def test_noise_free_pairs_are_the_pinhole_of_the_truth_and_outliers_are_far():
    st = calibration_pairs(4, n_pairs=150, pixel_sigma_px=0.0, range_sigma_m=0.0,
                           walk_m_per_decade=0.0, outlier_fraction=0.2)
    x_cam = st.xyz_m @ st.R.T + st.t
    uv = (x_cam @ st.K.T)[:, :2] / x_cam[:, 2:3]  # no distortion: the plain pinhole
    err = np.hypot(*(uv - st.uv_px).T)
    assert st.outlier.sum() == 30
    assert err[~st.outlier].max() < 1e-9
    assert err[st.outlier].min() >= 20.0
    w, h = st.size
    assert (uv[:, 0] >= 0).all() and (uv[:, 0] <= w - 1).all() and (uv[:, 1] <= h - 1).all()
    assert x_cam[:, 2].min() >= 3.0 and x_cam[:, 2].max() <= 12.0
    np.testing.assert_allclose(st.R @ st.R.T, np.eye(3), atol=1e-12)
    assert st.sigma_px is None


def test_same_seed_same_stimulus():
    a, b = calibration_pairs(9, n_pairs=30), calibration_pairs(9, n_pairs=30)
    for name in ("uv_px", "xyz_m", "dop", "aop_deg", "intensity", "R", "outlier"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.uv_px, calibration_pairs(10, n_pairs=30).uv_px)
