"""The simulated camera against its physics: ideal Stokes, low-light noise, a moving polarizer."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from sim.camera import CameraParams, CameraSim, field_angles
from sim.scene import make_scene

ANGLES = (0.0, 45.0, 90.0, 135.0)


def _static(deg: float):
    return [field_angles(lambda _t: deg, 0.0), field_angles(lambda _t: deg, 0.02)]


def _stokes(imgs: dict[float, np.ndarray]) -> np.ndarray:
    return np.stack([(imgs[0] + imgs[45] + imgs[90] + imgs[135]) / 2,
                     imgs[0] - imgs[90], imgs[45] - imgs[135]])


@pytest.fixture(scope="module")
def glass_cart():
    scene, _ = make_scene("glass-cart", seed=3)
    return scene


@pytest.mark.slow
def test_noise_free_stokes_is_the_truth(glass_cart):
    cam = CameraSim(glass_cart, seed=3)
    ideal = {a: cam.frame_dn(_static(a), noise=False) for a in ANGLES}
    S = _stokes(ideal)
    truth = cam.truth_arrays()["stokes_dn"]
    # float32 truth against float64 renders: 1e-6 of the brightest S0 is float32 rounding.
    np.testing.assert_allclose(S, truth, rtol=0, atol=1e-6 * float(truth[0].max()))


@pytest.mark.slow
def test_high_light_stokes_from_noisy_exposures_within_1pct_of_s0(glass_cart):
    # Fixed gain (AGC at 0 dB) and 1 lx: walls near 125 DN per analyzer image, the brightest
    # sample 163 DN, clear of the white clip. 16 frames per angle, compared on 8 × 8 blocks;
    # the remaining noise there is ≈0.1 DN against the 1 % of S0 the issue allows. The light
    # must be high enough that the fixed pattern, which a real measurement carries too, stays
    # inside that 1 % in the dimmest block (the pane over the cart): a hot pixel's dark excess
    # adds ≈0.25 DN to a block's S0, which at 0.6 lx (S0 ≈ 30 DN there) was 1.2 %.
    cam = CameraSim(glass_cart.with_lux(1.0), params=CameraParams(agc_db=0.0, agc="fixed"),
                    seed=4)
    black = cam.params.black_dn
    mean = {}
    for a in ANGLES:
        frames = [cam.frame_dn(_static(a)).astype(np.float64) for _ in range(16)]
        mean[a] = np.mean(frames, axis=0) - black
    S = _stokes(mean)
    truth = cam.truth_arrays()["stokes_dn"].astype(np.float64)
    h, w = truth.shape[1:]

    def blocks(a: np.ndarray) -> np.ndarray:
        return a[: h // 8 * 8, : w // 8 * 8].reshape(h // 8, 8, w // 8, 8).mean(axis=(1, 3))

    ideal = {a: cam.frame_dn(_static(a), noise=False) for a in ANGLES}
    lo = np.minimum.reduce([blocks(v) for v in ideal.values()])
    hi = np.maximum.reduce([blocks(v) for v in ideal.values()])
    ok = (lo > 10) & (hi < 200)  # away from the decoder's black clip and the white clip
    assert ok.mean() > 0.9
    s0 = blocks(truth[0])[ok]
    for k in range(3):
        err = np.abs(blocks(S[k]) - blocks(truth[k]))[ok] / s0
        assert err.max() < 0.01, f"S{k}: worst block off by {err.max():.2%} of S0"


@pytest.mark.slow
def test_low_light_noise_matches_the_model_clipping_included(glass_cart):
    # 10⁻³ lx, AGC railed: ~1 e⁻ of signal against 12 e⁻ read noise, so a good share of the
    # samples falls below the decoder's floor at Y = 1. The prediction: the luma low-pass
    # shrinks white noise by Σw²; then Y is a rounded Gaussian clipped to [1, 254].
    p = CameraParams()
    cam = CameraSim(glass_cart, params=p, seed=5)
    frames = np.stack([cam.frame_dn(_static(0.0)).astype(np.float64) for _ in range(32)])
    var_meas = frames.var(axis=0, ddof=1)
    g = p.gain_dn_per_e
    lam = cam.expected_electrons(_static(0.0))
    w2 = float(np.sum(p.luma_kernel() ** 2))
    sigma = np.sqrt(w2 * g**2 * (lam + p.dark_e + p.read_e**2) + p.adc_sigma_dn**2)
    mu = p.black_dn + cam.frame_dn(_static(0.0), noise=False)
    wall = cam.object_id == cam.names.index("wall_front_left")
    mu, sigma = mu[wall][::7], sigma[wall][::7]
    k = np.arange(1, 255)[None, :].astype(np.float64)
    upper = norm.cdf((k + 0.5 - mu[:, None]) / sigma[:, None])
    lower = norm.cdf((k - 0.5 - mu[:, None]) / sigma[:, None])
    lower[:, 0] = 0.0  # everything below 1.5 reads 1
    upper[:, -1] = 1.0  # everything above 253.5 reads 254
    pk = upper - lower
    m1 = (pk * k).sum(axis=1)
    var_pred = (pk * k**2).sum(axis=1) - m1**2
    clip_share = norm.cdf((1.5 - mu) / sigma).mean()
    assert clip_share > 0.05  # the clip is really exercised here
    ratio = math.sqrt(var_meas[wall][::7].mean() / var_pred.mean())
    assert abs(ratio - 1) < 0.10, f"measured/predicted noise {ratio:.3f}"
    # The clip matters: leaving it out of the prediction moves it by ≈8 %, most of the margin.
    assert math.sqrt((sigma**2).mean() / var_pred.mean()) > 1.05


@pytest.mark.slow
def test_moving_polarizer_during_an_exposure_changes_the_image(glass_cart):
    cam = CameraSim(glass_cart.with_lux(0.05), seed=6)

    def sweep(t: np.ndarray) -> np.ndarray:  # 0 → 45° at constant speed in field 1, then still
        return 45.0 * np.clip(t / 0.02, 0.0, 1.0)

    moving = cam.make_frame(seq=0, t0_s=0.0, angle_at=sweep, host_t0_ns=0)
    still = cam.make_frame(seq=1, t0_s=0.0, angle_at=lambda _t: 45.0, host_t0_ns=0)
    assert moving.meta["moving"] and not still.meta["moving"]
    assert moving.meta["fields"][0] == pytest.approx([0.0, 45.0])
    fields = [field_angles(sweep, 0.0), field_angles(sweep, 0.02)]
    e = cam.expected_electrons(fields)
    # physics.md §5.3: a constant-speed sweep of width Δ centred at θc averages cos2θ to
    # cos2θc·sinΔ/Δ; for 45° the modulation falls to 0.900 at the centre angle 22.5°.
    sinc = math.sin(math.pi / 4) / (math.pi / 4)
    c, s = math.cos(math.radians(45)) * sinc, math.sin(math.radians(45)) * sinc
    want = cam.A[0] + cam.A[1] * c + cam.A[2] * s
    # 32-sample midpoint rule: 1e-3 of the modulation, far below the 10 % the sweep removes.
    np.testing.assert_allclose(e[0::2], want[0::2], atol=1e-3 * float(np.abs(cam.A[1:]).max()))
    still_e = cam.expected_electrons(_static(45.0))
    np.testing.assert_allclose(e[1::2], still_e[1::2], rtol=1e-9)
    # And the delivered image differs where the scene is polarized (the floor, the bin).
    pol = np.hypot(cam.A[1], cam.A[2]) > 0.05 * cam.A[0]
    assert pol.sum() > 1000
    _delivered_change_is_the_predicted_one(cam, moving, still, fields, pol)


def _delivered_change_is_the_predicted_one(cam, moving, still, fields, pol):
    """The DN change, moving − still frame, on the polarized samples, against the noise-free
    prediction w. The sweep changes samples of different AoP by different signs, so the change
    is fitted as k·w (k = Σd·w / Σw²) rather than averaged: k must be 1 within 4 of its standard
    errors (two frames' noise, ≈19 DN per sample) plus 0.02 for the clip at Y = 1, and its
    standard error must be small enough (< 1/8) that an unchanged image (k = 0) fails. In the
    second field, still in both frames, the change must average to 0 within 4 standard errors."""
    want = cam.frame_dn(fields, noise=False) - cam.frame_dn(_static(45.0), noise=False)
    diff = moving.image.astype(float) - still.image.astype(float)
    d, w = diff[0::2][pol[0::2]], want[0::2][pol[0::2]]
    k = float(d @ w / (w @ w))
    k_sem = float((d - w).std() / math.sqrt(w @ w))
    assert k_sem < 1 / 8, k_sem
    assert abs(k - 1) < 4 * k_sem + 0.02, (k, k_sem)
    d2 = diff[1::2][pol[1::2]]
    assert abs(d2.mean()) < 4 * d2.std() / math.sqrt(d2.size), d2.mean()


@pytest.mark.slow
def test_a_frame_that_did_not_see_the_sweep_fails_the_change_check(glass_cart):
    # The check above once asserted only that two noisy frames differ, which any two do.
    cam = CameraSim(glass_cart.with_lux(0.05), seed=6)

    def sweep(t: np.ndarray) -> np.ndarray:
        return 45.0 * np.clip(t / 0.02, 0.0, 1.0)

    fields = [field_angles(sweep, 0.0), field_angles(sweep, 0.02)]
    pol = np.hypot(cam.A[1], cam.A[2]) > 0.05 * cam.A[0]
    a = cam.make_frame(seq=0, t0_s=0.0, angle_at=lambda _t: 45.0, host_t0_ns=0)
    b = cam.make_frame(seq=1, t0_s=0.0, angle_at=lambda _t: 45.0, host_t0_ns=0)
    with pytest.raises(AssertionError):
        _delivered_change_is_the_predicted_one(cam, a, b, fields, pol)


@pytest.mark.slow
def test_pixel_rays_project_back_onto_their_pixels(glass_cart):
    import cv2

    cam = CameraSim(glass_cart, seed=0)
    p = cam.params
    d_cam, _ = cam.pixel_rays()
    idx = np.arange(0, p.width * p.height, 37)
    uv, _ = cv2.projectPoints(d_cam[idx], np.zeros(3), np.zeros(3), p.camera_matrix,
                              np.asarray(p.dist))
    want = np.stack([idx % p.width, idx // p.width], axis=1).astype(float)
    # The iterative undistortion converges to 1e-10 in normalised units: < 1e-3 px.
    np.testing.assert_allclose(uv.reshape(-1, 2), want, atol=1e-3)


@pytest.mark.slow
def test_pane_transmission_is_weakly_polarizing_at_near_normal_incidence(glass_cart):
    cam = CameraSim(glass_cart, seed=0)
    t = cam.truth_arrays()
    through = (t["object_id"] == cam.names.index("pane"))
    cart = t["object_id_behind"] == cam.names.index("cart")
    open_scene, _ = make_scene("open-room", seed=3)
    cam_open = CameraSim(open_scene, seed=0)
    t_open = cam_open.truth_arrays()
    cart_open = t_open["object_id"] == cam_open.names.index("cart")
    both = cart & through & cart_open
    assert both.sum() > 1000
    # physics.md §6.2 check 2: a pane at < 15° adds DoP < 0.01 to what is seen through it
    # (the same cart pixels with and without the pane).
    added = np.abs(t["dop"][both] - t_open["dop"][both])
    assert np.median(added) < 0.01
    # Check 4: diffuse materials (albedo ≥ 0.3) at view angles < 60° stay at DoP ≤ 0.1.
    wall = np.isin(t["object_id"], [cam.names.index(n) for n in cam.names if "wall" in n])
    assert np.percentile(t["dop"][wall], 99) <= 0.1
    # The cart is seen through the glass with its visible electrons only: dimmer than in the
    # open room by about the NIR share (physics.md §3.4: ≈2.4×; here ρ differs per band).
    ratio = np.median(t_open["stokes_dn"][0][both] / t["stokes_dn"][0][both])
    assert 2.0 < ratio < 4.0


@pytest.mark.slow
def test_photon_transfer_gives_the_specs_gain_and_read_noise(glass_cart):
    # physics.md §6.1: the photon-transfer curve (temporal variance vs mean on a flat field)
    # must give g = 1.45 DN/e⁻ and σ_read·g = 17.4 DN within 10 %. The card's luma low-pass
    # scales white noise by Σw² (known), so var = Σw²·(g·mean + g²·(σ_r² + dark)) + ADC + 1/12.
    p = CameraParams(agc="fixed")  # a photon-transfer curve is taken at fixed gain
    w2 = float(np.sum(p.luma_kernel() ** 2))
    means, variances = [], []
    for k, lux in enumerate((0.02, 0.04, 0.06, 0.08)):  # 34–134 DN: clear of both clips
        cam = CameraSim(glass_cart.with_lux(lux), params=p, seed=20 + k)
        frames = np.stack([cam.frame_dn(_static(0.0)).astype(np.float64) for _ in range(16)])
        wall = cam.object_id == cam.names.index("wall_front_left")
        means.append(frames.mean(axis=0)[wall].mean() - p.black_dn)
        variances.append(frames.var(axis=0, ddof=1)[wall].mean())
    slope, intercept = np.polyfit(means, variances, 1)
    g = slope / w2
    read_dn = math.sqrt((intercept - p.adc_sigma_dn**2 - 1 / 12) / w2 - g**2 * p.dark_e)
    assert g == pytest.approx(1.45, rel=0.10)
    assert read_dn == pytest.approx(17.4, rel=0.10)


@pytest.mark.slow
def test_fixed_pattern_is_the_same_in_all_four_angle_images(glass_cart):
    # physics.md §1.4/§6.1: DSNU, hot pixels, PRNU and column offsets repeat in every image of a
    # capture, so in the dark the per-pixel temporal means of two angle images correlate by
    # ≈ FPN variance / (FPN variance + σ²/N).
    p = CameraParams()
    cam = CameraSim(glass_cart.with_lux(1e-6), params=p, seed=30)  # dark: FPN and noise only
    n = 16
    m0 = np.mean([cam.frame_dn(_static(0.0)).astype(float) for _ in range(n)], axis=0)
    m90 = np.mean([cam.frame_dn(_static(90.0)).astype(float) for _ in range(n)], axis=0)
    g = p.gain_dn_per_e
    w2 = float(np.sum(p.luma_kernel() ** 2))
    # FPN in the dark: the dark map's spread (DSNU incl. hot pixels) after the luma filter,
    # and the column offsets; noise: the temporal σ of one sample.
    dark = cam.dark_map_e
    fpn_var = w2 * g**2 * dark.var() + g**2 * p.column_e**2
    noise_var = w2 * g**2 * (p.dark_e + p.read_e**2) + p.adc_sigma_dn**2 + 1 / 12
    want = fpn_var / (fpn_var + noise_var / n)
    got = np.corrcoef(m0.ravel(), m90.ravel())[0, 1]
    # The clip at Y = 1 trims the noise a little; 0.02 absolute covers that and the draw.
    assert got == pytest.approx(want, abs=0.02)
    assert got > 0.01  # the pattern is there at all


@pytest.mark.slow
def test_dop_noise_floor_on_unpolarized_walls_follows_the_rayleigh_law(glass_cart):
    # physics.md §6.2 check 1 / §2.8: on unpolarized regions the measured DoP is noise, with
    # median 1.665·σ_I/S0 for four equal-noise images (Rayleigh), within 10 %.
    p = CameraParams()
    cam = CameraSim(glass_cart.with_lux(0.01), params=p, seed=40)
    n = 16
    means, var = {}, {}
    for a in ANGLES:
        frames = np.stack([cam.frame_dn(_static(a)).astype(np.float64) for _ in range(n)])
        means[a] = frames.mean(axis=0) - p.black_dn
        var[a] = frames.var(axis=0, ddof=1) / n
    S = _stokes(means)
    wall = cam.object_id == cam.names.index("wall_front_left")
    truth = cam.truth_arrays()
    assert np.percentile(truth["dop"][wall], 99) < 0.005  # really unpolarized there
    dop = np.hypot(S[1], S[2])[wall] / S[0][wall]
    sigma_i = np.sqrt(np.mean([v[wall] for v in var.values()], axis=0))
    want = 1.665 * np.median(sigma_i / S[0][wall])
    assert 0.05 < want < 0.3  # where the law holds (S0 itself well measured)
    assert np.median(dop) == pytest.approx(want, rel=0.10)


@pytest.mark.slow
def test_agc_rails_at_night_and_holds_the_level_in_bright_light(glass_cart):
    # physics.md §1.5: at 10⁻³ lx the automatic gain sits on its +24 dB ceiling (1.45 DN/e⁻);
    # in bright light it comes off the rail and holds the mean video level at its target.
    night = CameraSim(glass_cart, seed=0)
    assert night.gain_dn_per_e == pytest.approx(1.446, abs=1e-3)
    bright = CameraSim(glass_cart.with_lux(1.0), seed=0)
    assert bright.gain_dn_per_e < night.gain_dn_per_e / 10
    level = bright.frame_dn(_static(0.0), noise=False).mean()
    assert level == pytest.approx(bright.params.agc_target_dn, rel=1e-6)


@pytest.mark.parametrize("tabled", [False, True])
def test_fast_poisson_draws_follow_the_poisson_law(tabled):
    # The frame's shot noise comes from poisson_f32 (CDF inversion over the array; numpy for
    # means above 24), or from a PoissonCdf's table while the analyzer stands still (its second
    # draw here). Each mean's histogram must match the exact pmf within 5 binomial σ per
    # count, on means that exercise every path: the dense sum, the tail over few samples, the
    # boundary and numpy's sampler; and no draw beyond the pmf's 1e-9 tail (a float32 CDF that
    # never reaches its uniform once ran such a sample up to the iteration cap).
    from scipy.stats import poisson

    from sim.camera import PoissonCdf, poisson_f32

    rng = np.random.default_rng(0)
    means = np.array([0.0, 0.05, 0.7, 2.5, 4.0, 9.0, 23.9, 24.5, 180.0])
    n = 100_000
    lam = np.repeat(means, n).reshape(len(means), n).T.copy()  # interleaved, as in a frame
    if tabled:
        table = PoissonCdf(lam)
        table.draw(rng)
        k = table.draw(rng)
    else:
        k = poisson_f32(lam, rng)
    assert k.dtype == np.float32 and k.shape == lam.shape
    for j, m in enumerate(means):
        draws = k[:, j].astype(np.int64)
        assert np.all(draws == k[:, j])
        assert draws.max() <= poisson.ppf(1 - 1e-9, m)
        top = int(poisson.ppf(1 - 1e-6, m)) + 1
        counts = np.bincount(draws, minlength=top + 1)
        p = poisson.pmf(np.arange(counts.size), m)
        tol = 5 * np.sqrt(p * (1 - p) / n) + 2 / n
        assert np.all(np.abs(counts / n - p) <= tol), f"mean {m}"
        assert draws.mean() == pytest.approx(m, abs=5 * math.sqrt(max(m, 1e-3) / n) + 1e-9)


def test_fast_normal_draws_are_standard_normal():
    # The read and ADC noise come from normal_f32 (a table of the normal's quantiles). Moments and
    # the CDF at nine points against the standard normal, within 5 σ of their sampling noise.
    from sim.camera import normal_f32

    rng = np.random.default_rng(1)
    z = normal_f32((1001, 1001), rng).astype(np.float64).ravel()  # odd: the halves are trimmed
    n = z.size
    assert z.mean() == pytest.approx(0.0, abs=5 / math.sqrt(n))
    assert z.var() == pytest.approx(1.0, abs=5 * math.sqrt(2 / n))
    assert np.mean(z**4) == pytest.approx(3.0, abs=5 * math.sqrt(96 / n))
    for x in (-3.0, -2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 3.0):
        p = norm.cdf(x)
        assert np.mean(z <= x) == pytest.approx(p, abs=5 * math.sqrt(p * (1 - p) / n))
    # Draws n/2 apart are uncorrelated.
    assert abs(np.corrcoef(z[: n // 2], z[n // 2 : 2 * (n // 2)])[0, 1]) < 5 / math.sqrt(n / 2)


def test_moving_analyzer_draws_follow_the_poisson_law_of_their_angle():
    # A frame of a new analyzer state comes from PolarizedPart: a fixed floor from a table plus
    # thinned events. Per pixel kind (a dim and a bright mean, a hot pixel, one whose floor
    # clips at zero, an unpolarized one) and per field (even rows one angle, odd rows another),
    # the draws' histogram must match the Poisson pmf of max(B0 + c·B1 + s·B2, 0) within 5
    # binomial σ per count.
    from scipy.stats import poisson

    from sim.camera import PolarizedPart

    kinds = np.array([  # B0, B1, B2
        [0.7, 0.02, -0.01], [2.5, -0.03, 0.02], [30.0, 0.01, 0.01], [0.01, 0.02, 0.0],
        [1.0, 0.0, 0.0]])
    w = 20_000
    B = [np.tile(np.repeat(kinds[:, j], w // len(kinds)), (2, 1)).astype(np.float32)
         for j in range(3)]
    part = PolarizedPart.build(*B)
    assert part.sparse
    cs = ((0.6, -0.8), (-0.28, 0.96))  # on the unit circle: the analyzer standing in a field
    rng = np.random.default_rng(5)
    draws = np.stack([part.draw(cs, rng) for _ in range(50)])  # (50, 2, w)
    assert draws.dtype == np.float32
    n_per = 50 * (w // len(kinds))
    for parity, (c, s) in enumerate(cs):
        for i, (b0, b1, b2) in enumerate(kinds):
            lam = max(b0 + c * b1 + s * b2, 0.0)
            cols = slice(i * (w // len(kinds)), (i + 1) * (w // len(kinds)))
            k = draws[:, parity, cols].astype(np.int64).ravel()
            counts = np.bincount(k, minlength=int(poisson.ppf(1 - 1e-6, lam)) + 2)
            p = poisson.pmf(np.arange(counts.size), lam)
            tol = 5 * np.sqrt(p * (1 - p) / n_per) + 2 / n_per
            assert np.all(np.abs(counts / n_per - p) <= tol), (parity, i)


def test_fast_normal_tails_are_the_normals_own():
    # The outermost bins of normal_f32's table (beyond ±4.33 σ) are drawn from the exact tails:
    # the share beyond ±4.5 σ matches the normal's (a cut tail would give none), within 5 σ.
    from sim.camera import normal_f32

    rng = np.random.default_rng(2)
    n = 4_000_000
    z = normal_f32((n,), rng, scale=2.0).astype(np.float64) / 2.0
    for x in (4.5, 4.7):
        p = 2 * norm.sf(x)
        got = np.count_nonzero(np.abs(z) > x)
        assert got > 0 and abs(got - n * p) <= 5 * math.sqrt(n * p) + 1, (x, got, n * p)
    assert z.std() == pytest.approx(1.0, abs=5 * math.sqrt(2 / n))
