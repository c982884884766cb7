"""The compiled Stokes/DoP/AoP kernels against the same formulas written as float64 numpy.

The reference is the arithmetic the kernels replace (a pseudo-inverse product, the saturation
and floor masks, min(√(S1² + S2²), S0)/S0, 90° − ½·atan2(S2, −S1) folded into [0°, 180°)),
done in float64, with the NaN policy of ``fusion.polarization``'s docstring.
"""

from __future__ import annotations

import numpy as np
import pytest

from fusion.fastmath import BLOCK
from fusion.polarization import (
    dop_aop,
    frame_mean,
    mean_frames,
    stokes,
    stokes_dop_aop,
    stokes_solver,
)

TOL_RAD = 1e-6
ANGLES = [0.0, 44.9, 90.1, 135.0]
SPECIALS = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1e-45, -1e-45, 3.4e38, -3.4e38,
                     1.0, -1.0, 4.0, 250.0], np.float32)


def _stokes_ref(images: np.ndarray, angles, saturation=None) -> np.ndarray:
    pinv = stokes_solver(angles).astype(np.float32).astype(np.float64)
    n, h, w = images.shape
    flat = images.astype(np.float32).astype(np.float64).reshape(n, -1)
    s = (pinv @ flat).reshape(3, h, w)
    if saturation is None and np.issubdtype(images.dtype, np.integer):
        saturation = np.iinfo(images.dtype).max
    if saturation is not None:
        with np.errstate(invalid="ignore"):
            s[:, images.max(axis=0) >= saturation] = np.nan
    return s


def _dop_aop_ref(s: np.ndarray, s0_floor: float) -> tuple[np.ndarray, np.ndarray]:
    s0, s1, s2 = s.astype(np.float64)
    with np.errstate(all="ignore"):
        # |S| as float32 squares give it: past 1.8e19 it is ∞ (a DoP of 1, or NaN over S0 = ∞).
        mag = np.sqrt(np.square(s[1], dtype=np.float32) + np.square(s[2], dtype=np.float32))
        dop = np.fmin(mag.astype(np.float64), s0) / s0
        dop[np.isnan(s1) | np.isnan(s2)] = np.nan
        aop = 90.0 - np.degrees(0.5 * np.arctan2(s2, -s1))
        aop[(aop >= 180.0) | (aop < 0.0)] = 0.0
        unmeasured = s0 <= np.float32(s0_floor)
    dop[unmeasured] = np.nan
    aop[unmeasured] = np.nan
    return dop, aop


def _axial_diff_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a.astype(np.float64) - b + 90.0) % 180.0 - 90.0)


def _check_dop_aop(s: np.ndarray, s0_floor: float) -> None:
    dop, aop = dop_aop(s, s0_floor=s0_floor)
    dop_ref, aop_ref = _dop_aop_ref(s, s0_floor)
    np.testing.assert_array_equal(np.isnan(dop), np.isnan(dop_ref))
    np.testing.assert_array_equal(np.isnan(aop), np.isnan(aop_ref))
    ok = ~np.isnan(dop_ref)
    # float32 √ and division: a few ulps of a value ≤ 1.
    assert np.abs(dop[ok] - dop_ref[ok]).max(initial=0.0) <= 1e-6
    assert np.all((dop[ok] >= 0) & (dop[ok] <= 1))
    ok = ~np.isnan(aop_ref)
    # AoP is ½·atan2: its error in radians is half the arctangent's.
    err_rad = np.deg2rad(_axial_diff_deg(aop[ok], aop_ref[ok]))
    assert err_rad.max(initial=0.0) <= 0.5 * TOL_RAD
    assert np.all((aop[ok] >= 0) & (aop[ok] < 180))


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.uint8, np.uint16])
def test_stokes_matches_the_float64_product_and_masks(dtype):
    rng = np.random.default_rng(5)
    top = 255 if dtype == np.uint8 else 4095
    images = rng.integers(0, top + 1, (4, 37, 3 * 61)).astype(dtype)  # rows of any width
    images[2, 3, 4] = top
    level = None if dtype == np.uint8 else top  # uint8: the default, its maximum
    got = stokes(images, ANGLES, saturation=level)
    ref = _stokes_ref(images, ANGLES, saturation=level)
    assert got.dtype == np.float32 and got.shape == ref.shape
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    assert np.isnan(got[:, 3, 4]).all()
    # float32 sums of four products: a few ulps of the largest term.
    ok = ~np.isnan(ref)
    assert np.abs(got[ok] - ref[ok]).max() <= 4 * np.spacing(np.float32(2 * top))


def test_stokes_saturation_in_the_images_type_and_nan_exposures():
    images = np.full((4, 2, 5), 100, np.uint8)
    images[1, 0, :] = [249, 250, 251, 255, 0]
    for level, expected in ((250, [0, 1, 1, 1, 0]), (250.5, [0, 0, 1, 1, 0]),
                            (300, [0, 0, 0, 0, 0]), (float("nan"), [0, 0, 0, 0, 0]),
                            (-1, [1, 1, 1, 1, 1])):
        got = np.isnan(stokes(images, ANGLES, saturation=level)[0, 0])
        np.testing.assert_array_equal(got, np.array(expected, bool), err_msg=f"{level}")
    # A NaN exposure makes the maximum NaN (below any level), as numpy's maximum does; the
    # pixel's Stokes are NaN through the product anyway.
    f = np.full((4, 1, 2), 100.0, np.float32)
    f[:, 0, 0] = [300.0, np.nan, 1.0, 1.0]
    f[:, 0, 1] = [300.0, 2.0, 1.0, 1.0]
    s = stokes(f, ANGLES, saturation=250)
    assert np.isnan(s[:, 0, 1]).all()
    np.testing.assert_array_equal(np.isnan(s[:, 0, 0]), np.isnan(_stokes_ref(f, ANGLES, 250)
                                                                 [:, 0, 0]))


def test_dop_aop_match_the_float64_formulas_over_a_frame():
    rng = np.random.default_rng(6)
    images = rng.uniform(0, 255, (4, 48, 7 * BLOCK // 48 + 5)).astype(np.float32)
    s = stokes(images, ANGLES)
    _check_dop_aop(s, s0_floor=0.0)
    _check_dop_aop(s, s0_floor=float(np.median(s[0])))  # half the pixels below the floor


def test_dop_aop_of_integer_stokes_with_ties_zeros_and_saturation():
    """Integer images give exact zeros and |S1| = |S2| ties; saturated pixels are NaN Stokes."""
    rng = np.random.default_rng(7)
    images = rng.integers(0, 8, (4, 64, 3 * BLOCK // 64 + 9), dtype=np.uint8)
    images[0, ::7, ::5] = 255
    s = stokes(images, [0.0, 45.0, 90.0, 135.0])
    assert np.isnan(s[0]).any() and ((s[1] == 0) & (s[2] == 0)).any()
    _check_dop_aop(s, s0_floor=0.0)
    _check_dop_aop(s, s0_floor=2.0)


def test_dop_aop_of_every_combination_of_special_values():
    a, b, c = np.meshgrid(SPECIALS, SPECIALS, SPECIALS, indexing="ij")
    s = np.stack([a.ravel(), b.ravel(), c.ravel()]).reshape(3, 1, -1)
    for floor in (0.0, 4.0):
        dop, aop = dop_aop(s, s0_floor=floor)
        dop_ref, aop_ref = _dop_aop_ref(s, floor)
        np.testing.assert_array_equal(np.isnan(dop), np.isnan(dop_ref))
        np.testing.assert_array_equal(np.isnan(aop), np.isnan(aop_ref))
        ok = ~np.isnan(dop_ref)
        np.testing.assert_allclose(dop[ok], dop_ref[ok], atol=1e-6)
        ok = ~np.isnan(aop_ref)
        assert np.deg2rad(_axial_diff_deg(aop[ok], aop_ref[ok])).max() <= 0.5 * TOL_RAD


def test_dop_aop_takes_strided_and_float64_stokes():
    rng = np.random.default_rng(8)
    s = rng.normal(size=(3, 20, 40))
    s[0] = np.abs(s[0]) + 1.0
    view = s[:, :, ::2]  # not contiguous, float64
    _check_dop_aop(view.astype(np.float32), s0_floor=0.0)
    d1, a1 = dop_aop(view)
    d2, a2 = dop_aop(np.ascontiguousarray(view, dtype=np.float32))
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_array_equal(a1, a2)


@pytest.mark.parametrize(("dtype", "width"), [(np.float32, 720), (np.uint8, 720),
                                              (np.uint16, BLOCK + 37), (np.float64, 3)])
def test_stokes_dop_aop_is_the_two_calls_element_for_element(dtype, width):
    """The one-pass entry point gives the very arrays of stokes() then dop_aop(), NaN for NaN,
    with saturated, NaN, zero and below-floor pixels, and rows wider than a kernel block."""
    rng = np.random.default_rng(9)
    top = 255 if dtype is np.uint8 else 1000
    images = rng.integers(0, top, (4, 11, width)).astype(dtype)
    images[1, ::3, ::7] = np.iinfo(dtype).max if np.issubdtype(dtype, np.integer) else np.nan
    images[:, 5, : width // 2] = 0
    for kwargs in ({}, {"saturation": top * 0.9, "s0_floor": float(top) / 2},
                   {"extinction_ratio": 50.0, "s0_floor": 0.0}):
        floor = kwargs.pop("s0_floor", 0.0)
        s, dop, aop = stokes_dop_aop(images, ANGLES, s0_floor=floor, **kwargs)
        s_ref = stokes(images, ANGLES, **kwargs)
        dop_ref, aop_ref = dop_aop(s_ref, s0_floor=floor)
        np.testing.assert_array_equal(s, s_ref)
        np.testing.assert_array_equal(dop, dop_ref)
        np.testing.assert_array_equal(aop, aop_ref)
        assert np.isnan(dop).any() and (~np.isnan(dop)).any()


def test_stokes_dop_aop_refuses_what_the_two_calls_refuse():
    images = np.ones((4, 2, 2), np.float32)
    with pytest.raises(ValueError, match="s0_floor"):
        stokes_dop_aop(images, ANGLES, s0_floor=-1.0)
    with pytest.raises(ValueError, match="angles"):
        stokes_dop_aop(images, ANGLES[:3])


@pytest.mark.parametrize(("dtype", "n_frames"), [(np.uint8, 8), (np.uint16, 2), (np.float32, 3),
                                                 (np.float64, 5)])
def test_frame_averages_are_numpys_float64_mean_and_var_to_the_bit(dtype, n_frames):
    """mean_frames and frame_mean against numpy's mean and var(ddof=1) / F in float64, rounded
    to float32 once: the compiled pass keeps numpy's order of additions, so the bits agree,
    NaN frames included."""
    rng = np.random.default_rng(10)
    stack = rng.normal(200, 60, (n_frames, 7, 2 * BLOCK + 3)).clip(0, 4000).astype(dtype)
    if np.issubdtype(dtype, np.floating):
        stack[1, 2, ::5] = np.nan
    x = stack.astype(np.float64)
    mean_ref = x.mean(axis=0).astype(np.float32)
    var_ref = (x.var(axis=0, ddof=1) / n_frames).astype(np.float32)
    mean, var = mean_frames(stack)
    np.testing.assert_array_equal(mean, mean_ref)
    np.testing.assert_array_equal(var, var_ref)
    np.testing.assert_array_equal(frame_mean(stack), mean_ref)
    np.testing.assert_array_equal(frame_mean(stack[:1]), stack[0].astype(np.float32))
    np.testing.assert_array_equal(frame_mean(list(stack[::2])), x[::2].mean(axis=0)
                                  .astype(np.float32))
    with pytest.raises(ValueError, match="real numbers"):
        frame_mean(stack.astype(np.complex64))
