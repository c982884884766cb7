"""fusion.fastmath.atan2 against numpy's float64 arctan2 over the whole float32 plane."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.fastmath import BLOCK, atan2

TOL_RAD = 1e-6
SPECIALS = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1e-45, -1e-45, 1.2e-38, -1.2e-38,
                     3.4028235e38, -3.4028235e38, 1.0, -1.0, 0.5, -2.0], np.float32)


def _check(y: np.ndarray, x: np.ndarray) -> None:
    got = atan2(y, x)
    ref = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    assert got.dtype == np.float32 and got.shape == ref.shape
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    ok = ~np.isnan(ref)
    err = np.abs(got[ok].astype(np.float64) - ref[ok])
    assert err.max() <= TOL_RAD, (err.max(), y[ok][err.argmax()], x[ok][err.argmax()])
    # The sign of the angle follows y's sign bit, ±0 included, as numpy's does.
    np.testing.assert_array_equal(np.signbit(got[ok]), np.signbit(ref[ok]))


def test_whole_plane_log_uniform_magnitudes_and_both_signs():
    rng = np.random.default_rng(1)
    n = 3 * BLOCK + 17  # several blocks and a ragged last one
    mag = 10.0 ** rng.uniform(-45.5, 38.5, (2, n))
    y, x = (mag * rng.choice([-1.0, 1.0], (2, n))).astype(np.float32)
    _check(y, x)


def test_every_angle_near_the_octant_edges():
    theta = np.linspace(-np.pi, np.pi, 200_001)
    for r in (1e-30, 1.0, 1e30):
        _check((r * np.sin(theta)).astype(np.float32), (r * np.cos(theta)).astype(np.float32))
    # |y| = |x| exactly, and one ulp either side: where the octants meet.
    one = np.float32(1.0)
    near = np.array([np.nextafter(one, np.float32(0)), one, np.nextafter(one, np.float32(2))])
    yy, xx = np.meshgrid(np.concatenate([near, -near]), np.concatenate([near, -near]))
    _check(yy.ravel(), xx.ravel())


def test_zeros_infinities_nan_tiny_and_huge():
    yy, xx = np.meshgrid(SPECIALS, SPECIALS)
    _check(yy.ravel(), xx.ravel())


def test_shape_scale_and_bad_arguments():
    rng = np.random.default_rng(2)
    y, x = rng.normal(size=(2, 7, 9)).astype(np.float32)
    deg = atan2(y, x, scale=180.0 / np.pi)
    assert deg.shape == (7, 9)
    np.testing.assert_allclose(deg, np.degrees(np.arctan2(y, x).astype(np.float64)),
                               atol=180.0 / np.pi * TOL_RAD)
    with pytest.raises(ValueError, match="shape"):
        atan2(y, x[:3])
    with pytest.raises(ValueError, match="scale"):
        atan2(y, x, scale=float("nan"))
    with pytest.raises(ValueError, match="out"):
        atan2(y, x, out=np.empty((7, 9), np.float64))
