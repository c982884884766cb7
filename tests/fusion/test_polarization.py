"""Stokes/DoP/AoP against exact synthetic truth and the real IMX250MZR polarizer image."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fusion.polarization import (
    analyzer_matrix,
    debias_dop,
    dop_aop,
    filter_stokes,
    mean_frames,
    stokes,
    stokes_variance,
)


def _truth(rng: np.random.Generator, shape: tuple[int, int] = (24, 32)):
    s0 = rng.uniform(50.0, 200.0, shape)
    dop = rng.uniform(0.0, 1.0, shape)
    aop_deg = rng.uniform(0.0, 180.0, shape)
    s1 = s0 * dop * np.cos(np.deg2rad(2 * aop_deg))
    s2 = s0 * dop * np.sin(np.deg2rad(2 * aop_deg))
    return s0, s1, s2, dop, aop_deg


def _render(s0, s1, s2, angles_deg, t1=1.0, t2=0.0):
    """physics.md §2.2, first row of the polarizer's Mueller matrix, written out per angle."""
    out = []
    for theta in np.deg2rad(angles_deg):
        out.append(0.5 * (t1 + t2) * s0
                   + 0.5 * (t1 - t2) * (s1 * np.cos(2 * theta) + s2 * np.sin(2 * theta)))
    return np.stack(out)


def _circ_diff_deg(a, b):
    """Difference of two axial angles (period 180°), in (-90, 90]."""
    return (np.asarray(a, float) - np.asarray(b, float) + 90.0) % 180.0 - 90.0


def test_stokes_exact_at_arbitrary_reached_angles(rng):
    s0, s1, s2, _, _ = _truth(rng)
    angles = [0.31, 44.9, 90.07, 134.6, 12.5]
    er, t1 = 40.0, 0.88
    images = _render(s0, s1, s2, angles, t1=t1, t2=t1 / er).astype(np.float32)
    s = stokes(images, angles, extinction_ratio=er, transmission=t1)
    assert s.dtype == np.float32 and s.shape == (3, *s0.shape)
    # float32 arithmetic on values ≤ 200: 1e-4 absolute is ~50 ulps at 200.
    np.testing.assert_allclose(s[0], s0, atol=1e-4 * 200)
    np.testing.assert_allclose(s[1], s1, atol=1e-4 * 200)
    np.testing.assert_allclose(s[2], s2, atol=1e-4 * 200)


def test_solving_at_nominal_angles_is_wrong_by_the_angle_error(rng):
    """An exposure at 44.9° solved as 45° gives a different answer: the reached angle matters."""
    s0, s1, s2, _, aop = _truth(rng)
    reached = [0.0, 44.9, 90.0, 135.0]
    images = _render(s0, s1, s2, reached).astype(np.float32)
    _, aop_reached = dop_aop(stokes(images, reached))
    _, aop_nominal = dop_aop(stokes(images, [0, 45, 90, 135]))
    err_reached = np.abs(_circ_diff_deg(aop_reached, aop)).max()
    err_nominal = np.abs(_circ_diff_deg(aop_nominal, aop)).max()
    assert err_reached < 0.01  # float32 atan2 on these values is good to ~1e-4°
    assert err_nominal > 0.02  # 0.1° of analyzer error shows up as several hundredths of AoP


def test_nominal_angles_give_the_closed_form(rng):
    images = rng.uniform(0, 255, (4, 8, 9)).astype(np.float32)
    i0, i45, i90, i135 = images
    s = stokes(images, [0, 45, 90, 135])
    np.testing.assert_allclose(s[0], (i0 + i45 + i90 + i135) / 2, atol=1e-3)
    np.testing.assert_allclose(s[1], i0 - i90, atol=1e-3)
    np.testing.assert_allclose(s[2], i45 - i135, atol=1e-3)


def test_dop_aop_recover_truth_and_stay_in_range(rng):
    s0, s1, s2, dop_true, aop_true = _truth(rng)
    images = _render(s0, s1, s2, [0, 60, 120]).astype(np.float32)
    dop, aop = dop_aop(stokes(images, [0, 60, 120]))
    assert dop.dtype == np.float32 and aop.dtype == np.float32
    np.testing.assert_allclose(dop, dop_true, atol=1e-5)
    # Axial angles: compare modulo 180°. Low-DoP pixels have an ill-conditioned AoP, so the
    # tolerance is scaled by 1/DoP (float32 S1/S2 error ~1e-5·S0).
    tol = 1e-3 / np.maximum(dop_true, 1e-3)
    assert np.all(np.abs(_circ_diff_deg(aop, aop_true)) <= tol)
    assert np.all((aop >= 0) & (aop < 180))
    assert np.all((dop >= 0) & (dop <= 1))


def test_aop_is_measured_from_plus_u_toward_minus_v():
    """Light polarized along the image diagonal running up-right has AoP 45° (not 135°)."""
    h = w = 4
    s = np.zeros((3, h, w), np.float32)
    s[0] = 1.0
    s[2] = 1.0  # S2 > 0: maximum transmission at θ = 45°, i.e. from +u toward −v
    _, aop = dop_aop(s)
    np.testing.assert_allclose(aop, 45.0, atol=1e-5)


def test_aop_never_reaches_180_by_rounding():
    # atan2 of a tiny negative S2 with S1 > 0 is just below 0, i.e. just below 180° after folding.
    s = np.array([[[1.0]], [[1.0]], [[-1e-9]]], np.float32)
    _, aop = dop_aop(s)
    assert 0.0 <= aop[0, 0] < 180.0


def test_saturated_and_dark_pixels_are_nan_and_only_they(rng):
    images = rng.integers(10, 200, (4, 16, 16), dtype=np.uint8)
    images[2, 3, 4] = 255
    images[:, 7, 7] = 0
    s = stokes(images, [0, 45, 90, 135])
    assert np.isnan(s[:, 3, 4]).all()
    dop, aop = dop_aop(s, s0_floor=0.0)
    bad = np.zeros((16, 16), bool)
    bad[3, 4] = bad[7, 7] = True
    assert np.array_equal(np.isnan(dop), bad)
    assert np.array_equal(np.isnan(aop), bad)
    assert np.all((dop[~bad] >= 0) & (dop[~bad] <= 1))
    assert np.all((aop[~bad] >= 0) & (aop[~bad] < 180))
    # A float image has no default saturation; an explicit one applies.
    f = images.astype(np.float32)
    assert np.isfinite(stokes(f, [0, 45, 90, 135])).all()
    assert np.isnan(stokes(f, [0, 45, 90, 135], saturation=250)[:, 3, 4]).all()


def test_repeated_angles_are_least_squares_averaging(rng):
    frames = rng.normal(100, 5, (8, 6, 7)).astype(np.float32)
    angles = [0, 0, 45, 45, 90, 90, 135, 135]
    averaged = frames.reshape(4, 2, 6, 7).mean(axis=1)
    np.testing.assert_allclose(stokes(frames, angles), stokes(averaged, [0, 45, 90, 135]),
                               atol=1e-3)


@pytest.mark.parametrize(
    ("images", "angles", "message"),
    [
        ([np.zeros((4, 4)), np.zeros((4, 5)), np.zeros((4, 4))], [0, 60, 120], r"images\[1\]"),
        ([np.zeros((4, 4), np.uint8), np.zeros((4, 4), np.uint16), np.zeros((4, 4), np.uint8)],
         [0, 60, 120], r"images\[1\] has dtype uint16"),
        (np.zeros((2, 4, 4)), [0, 90], "at least 3"),
        (np.zeros((3, 4, 4)), [0, 90, 180], r"angles_deg \[0\.0, 90\.0, 180\.0\] do not.*distinct"),
        (np.zeros((3, 4, 4)), [0, 45], "2 angles for 3 images"),
        (np.zeros((3, 4, 4)), [0, np.nan, 90], "finite"),
    ],
)
def test_bad_input_is_named(images, angles, message):
    with pytest.raises(ValueError, match=message):
        stokes(images, angles)


def test_extinction_ratio_must_be_physical():
    with pytest.raises(ValueError, match="extinction_ratio"):
        analyzer_matrix([0, 45, 90], extinction_ratio=0.5)


def test_noise_estimate_and_propagation_match_monte_carlo(rng):
    sigma_dn, n_frames = 4.0, 16
    s_true = np.array([100.0, 20.0, -10.0])
    angles = [0.0, 45.0, 90.0, 135.0]
    shape = (64, 64)
    clean = _render(*(np.full(shape, v) for v in s_true), angles)
    frames = clean[:, None] + rng.normal(0, sigma_dn, (4, n_frames, *shape))
    stats = [mean_frames(frames[i]) for i in range(4)]
    means = np.stack([m for m, _ in stats])
    var_of_mean = np.stack([v for _, v in stats])
    # The sample variance of 16 frames has relative s.d. √(2/15) ≈ 0.37 per pixel; the mean of
    # 4096 pixels is good to 0.6 %, so 3 % is a safe bound on σ²/F.
    assert var_of_mean.mean() == pytest.approx(sigma_dn**2 / n_frames, rel=0.03)
    s = stokes(means.astype(np.float32), angles)
    predicted = stokes_variance(var_of_mean, angles).reshape(3, -1).mean(axis=1)
    observed = s.reshape(3, -1).var(axis=1)
    # σ(S0) = σ_I, σ(S1) = σ(S2) = √2·σ_I (physics.md §2.8), here for the mean of F frames.
    np.testing.assert_allclose(predicted, sigma_dn**2 / n_frames * np.array([1, 2, 2]), rtol=0.03)
    # Sample variance over 4096 pixels: relative s.d. 2.2 %; 8 % is ~3.5 s.d.
    np.testing.assert_allclose(observed, predicted, rtol=0.08)


def test_debias_removes_the_rice_bias_at_low_light(rng):
    sigma_dn, s0 = 6.0, 100.0
    angles = [0.0, 45.0, 90.0, 135.0]
    shape = (200, 200)
    for p_true in (0.0, 0.25):
        s1 = np.full(shape, s0 * p_true)
        clean = _render(np.full(shape, s0), s1, np.zeros(shape), angles)
        noisy = (clean + rng.normal(0, sigma_dn, clean.shape)).astype(np.float32)
        s = stokes(noisy, angles)
        var = stokes_variance(np.full(noisy.shape, sigma_dn**2, np.float32), angles)
        raw, _ = dop_aop(s)
        fixed = debias_dop(s, var)
        sigma_p = np.sqrt(2) * sigma_dn / s0  # per-component σ of S1/S0, physics.md §2.8
        if p_true == 0.0:
            # Rayleigh median 1.177·σ_p (physics.md §2.8); 40 000 samples pin it to ~0.5 %.
            assert np.median(raw) == pytest.approx(1.177 * sigma_p, rel=0.03)
            # MAS is monotone in p̂, so its median is MAS(1.177·σ_p) = 0.859·σ_p.
            assert np.median(fixed) == pytest.approx(0.859 * sigma_p, rel=0.03)
        else:
            bias_raw = raw.mean() - p_true
            bias_fixed = fixed.mean() - p_true
            # Raw bias ≈ σ_p²/(2p) = 0.0144 here; MAS leaves a few % of it.
            assert bias_raw > 0.01
            assert abs(bias_fixed) < 0.2 * bias_raw


def test_gaussian_filter_reduces_white_noise_as_theory_says(rng):
    sigma_px = 2.0
    s = np.stack([np.full((128, 128), 100.0), np.zeros((128, 128)), np.zeros((128, 128))])
    noise = rng.normal(0, 1.0, s.shape)
    out = filter_stokes((s + noise).astype(np.float32), method="gaussian", sigma_px=sigma_px)
    # White noise through a unit-sum Gaussian of σ px keeps a standard deviation of
    # 1/(2·√π·σ) = 0.141 at σ = 2; border effects and a finite sample: 10 %.
    assert out[1, 8:-8, 8:-8].std() == pytest.approx(1 / (2 * np.sqrt(np.pi) * sigma_px), rel=0.1)


def test_guided_filter_keeps_an_edge_the_gaussian_blurs(rng):
    h, w = 64, 64
    s0 = np.where(np.arange(w) < w // 2, 60.0, 160.0) * np.ones((h, 1))
    dop = np.where(np.arange(w) < w // 2, 0.1, 0.6) * np.ones((h, 1))
    s = np.stack([s0, s0 * dop, np.zeros((h, w))])
    noisy = (s + rng.normal(0, 2.0, s.shape)).astype(np.float32)
    g = filter_stokes(noisy, method="gaussian", sigma_px=2.0)
    gf = filter_stokes(noisy, method="guided", radius_px=4, eps=1e-3)

    def edge_error(x):
        d, _ = dop_aop(x)
        return np.abs(d - dop)[:, w // 2 - 3 : w // 2 + 3].mean()

    def flat_noise(x):
        d, _ = dop_aop(x)
        return d[:, 4:20].std()

    # Both smooth the flat part; only the guided one follows S0's edge.
    assert flat_noise(gf) < 0.6 * flat_noise(noisy)
    assert edge_error(gf) < 0.5 * edge_error(g)


def test_filters_leave_nan_pixels_nan_and_neighbours_finite(rng):
    s = rng.uniform(1, 2, (3, 16, 16)).astype(np.float32)
    s[:, 5, 5] = np.nan
    for method in ("gaussian", "guided"):
        out = filter_stokes(s, method=method)
        assert np.array_equal(np.isnan(out).any(axis=0), np.isnan(s).any(axis=0))


def test_filter_name_is_checked():
    with pytest.raises(ValueError, match="gaussian"):
        filter_stokes(np.zeros((3, 4, 4)), method="median")  # type: ignore[arg-type]


# Disc centres (x, y) in full-resolution pixels and the AoLP/DoLP measured there
# (shared/data/pola-imx250mzr/SOURCE.md and physics.md §6.2).
POLA_DISCS = [
    ((375, 1090), 83.3, 0.517),
    ((1000, 1090), 43.7, 0.403),
    ((1560, 1090), 175.1, 0.376),
    ((2110, 1090), 135.4, 0.416),
]


def test_angle_convention_on_the_real_imx250mzr_polarizer_image(shared_data: Path):
    from app.io_images import read_gray

    raw = read_gray(shared_data / "pola-imx250mzr" / "polarizer_IMX250MZR.png")
    # Sub-lattices of the 2×2 cell, no interpolation: (0,0)=90°, (0,1)=45°, (1,0)=135°, (1,1)=0°.
    i90, i45, i135, i0 = raw[0::2, 0::2], raw[0::2, 1::2], raw[1::2, 0::2], raw[1::2, 1::2]
    dop, aop = dop_aop(stokes([i0, i45, i90, i135], [0, 45, 90, 135]))
    assert np.isnan(dop).mean() > 0.05  # the image is 13 % saturated: those cells must be NaN
    yy, xx = np.mgrid[: dop.shape[0], : dop.shape[1]]
    for (x, y), aop_ref, dop_ref in POLA_DISCS:
        disc = ((xx - x / 2) ** 2 + (yy - y / 2) ** 2 <= 50**2) & np.isfinite(dop)
        z = np.exp(2j * np.deg2rad(aop[disc].astype(np.float64))).mean()
        aop_mean = np.rad2deg(np.angle(z)) / 2 % 180
        # The references are rounded to 0.1° / 0.001 and were measured with a bilinear
        # demosaic over a slightly different disc: 0.3° and 0.01 cover both.
        assert abs(_circ_diff_deg(aop_mean, aop_ref)) < 0.3
        assert np.median(dop[disc]) == pytest.approx(dop_ref, abs=0.01)


def test_debias_with_noise_estimated_from_repeated_frames(rng):
    """The whole low-light chain: F frames per angle → mean + variance → Stokes → MAS DoP."""
    sigma_dn, s0, p_true, n_frames = 20.0, 100.0, 0.3, 8
    angles = [0.0, 45.0, 90.0, 135.0]
    shape = (150, 150)
    clean = _render(np.full(shape, s0), np.full(shape, s0 * p_true * np.cos(1.0)),
                    np.full(shape, s0 * p_true * np.sin(1.0)), angles)
    frames = clean[:, None] + rng.normal(0, sigma_dn, (4, n_frames, *shape))
    stats = [mean_frames(frames[i].astype(np.float32)) for i in range(4)]
    s = stokes(np.stack([m for m, _ in stats]), angles)
    var = stokes_variance(np.stack([v for _, v in stats]), angles)
    raw, _ = dop_aop(s)
    fixed = debias_dop(s, var)
    # σ_p = √2·20/√8/100 = 0.1 against p = 0.3: the raw mean is biased by ≈ σ_p²/(2p) ≈ 0.017.
    # A per-pixel variance from 8 frames is itself noisy (±50 %), which the estimator
    # tolerates: the bias left must still be under a quarter of the raw one.
    bias_raw = raw.mean() - p_true
    assert bias_raw > 0.01
    assert abs(fixed.mean() - p_true) < 0.25 * bias_raw


@pytest.mark.parametrize(
    ("name", "median_ref", "p90_ref"),
    [("fruits", 0.079, 0.19), ("carps", None, 0.80)],
)
def test_dolp_statistics_of_real_scenes(shared_data: Path, name, median_ref, p90_ref):
    """physics.md §6.2: diffuse fruits stay ≲ 0.1; the water reflection of the carps is strong."""
    from app.io_images import read_gray

    raw = read_gray(shared_data / "pola-imx250mzr" / f"{name}_IMX250MZR.png")
    i90, i45, i135, i0 = raw[0::2, 0::2], raw[0::2, 1::2], raw[1::2, 0::2], raw[1::2, 1::2]
    dop, _ = dop_aop(stokes([i0, i45, i90, i135], [0, 45, 90, 135]))
    measured = dop[np.isfinite(dop)]
    # References are two-digit figures from a bilinear demosaic; the sub-lattice used here
    # sees the same cells, so agreement to the references' rounding (±0.005 / ±0.01) is
    # expected. The carps' median is left out: the two references disagree (0.53 vs 0.553).
    if median_ref is not None:
        assert np.median(measured) == pytest.approx(median_ref, abs=0.005)
    assert np.percentile(measured, 90) == pytest.approx(p90_ref, abs=0.01)


@pytest.mark.slow
def test_filtered_variance_matches_the_scatter_of_filtered_noise(rng):
    from fusion.polarization import filter_variance

    sigma_px, sigma_dn = 1.5, 5.0
    shape = (96, 96)
    angles = [0.0, 45.0, 90.0, 135.0]
    clean = _render(np.full(shape, 100.0), np.full(shape, 10.0), np.zeros(shape), angles)
    trials = np.stack([
        filter_stokes(stokes((clean + rng.normal(0, sigma_dn, clean.shape)).astype(np.float32),
                             angles), method="gaussian", sigma_px=sigma_px)
        for _ in range(200)
    ])
    var_in = stokes_variance(np.full((4, *shape), sigma_dn**2, np.float32), angles)
    predicted = filter_variance(var_in, trials[0], method="gaussian", sigma_px=sigma_px)
    inner = (slice(None), slice(8, -8), slice(8, -8))  # away from the reflected border
    # Closed form for white noise: var·1/(4π σ²) = 0.0354·var, S1's var = 2·25 DN².
    assert predicted[inner][1].mean() == pytest.approx(50.0 / (4 * np.pi * sigma_px**2),
                                                       rel=0.03)
    # 200 trials give each pixel's variance to ±10 %; averaged over 6400 pixels (correlated over
    # ~2σ, so ~400 independent) the mean is good to < 1 %: 3 % bounds it.
    observed = trials.var(axis=0, ddof=1)
    np.testing.assert_allclose(observed[inner].mean(axis=(1, 2)),
                               predicted[inner].mean(axis=(1, 2)), rtol=0.03)
    with pytest.raises(ValueError, match="guided"):
        filter_variance(var_in, trials[0], method="guided")


def test_negative_s0_floor_is_refused_it_would_give_negative_dop():
    s = np.array([[[-1.0]], [[0.5]], [[0.0]]], np.float32)  # S0 < 0 after a black level
    assert np.isnan(dop_aop(s)[0]).all()
    with pytest.raises(ValueError, match="s0_floor must be >= 0"):
        dop_aop(s, s0_floor=-5.0)
