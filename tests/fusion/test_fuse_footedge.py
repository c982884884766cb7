"""The target's foot measured on all Stokes planes: unbiased, and its σ honest.

Synthetic: a dark target standing on a brighter, polarizing floor, with white noise of known
σ, drawn many times. Renders: glass-door at 10⁻³ lx, 100 frames per angle (range error ≤ 2 %,
within 2σ) and 25 (the edge's σ covers the truth; the pipeline either ranges within 2σ or says
why not). Behind an empty door (``sim/scenes/door-empty.json``) no target is reported. The
seed sweeps (coverage over seeds 0–9, false targets behind the empty door) are in
``make bench``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fusion.fill import find_target, footprint_mask, segment_target
from fusion.footedge import foot_edge, step_fit
from tests.fusion.fuse_sessions import fuse_session

__all__ = ["fuse_session"]

H, W = 160, 220


def _scene(rng: np.random.Generator, v_edge: float, *, noise: float, s1_floor: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stokes (3, H, W), footprint, blob mask): a target over columns 60–160, from row 30
    down to ``v_edge`` (the pixel it crosses shared by area), on a floor 0.5 DN brighter in
    S0 and ``s1_floor`` DN in S1."""
    rows = np.arange(H, dtype=float)[:, None]
    above = np.clip(v_edge - (rows - 0.5), 0.0, 1.0)  # share of each pixel above the edge
    inside = np.zeros((H, W))
    inside[30:, 60:161] = 1.0
    target = inside * above
    s0 = 2.0 - 0.5 * target - 0.004 * (rows - 80)  # the floor darkens toward the far wall
    s1 = s1_floor * (1 - target)
    s = np.stack([s0, s1, np.zeros((H, W))]) + noise * rng.standard_normal((3, H, W))
    fp = np.zeros((H, W), bool)
    fp[5:155, 10:210] = True
    mask = np.zeros((H, W), bool)
    mask[30:int(v_edge) - 15, 62:159] = True  # an outline that falls short of the foot
    return s.astype(np.float32), fp, mask


def test_foot_edge_is_unbiased_and_its_sigma_covers_the_truth():
    rng = np.random.default_rng(4)
    errs, sig = [], []
    for _ in range(40):
        v_true = 100.0 + rng.uniform(0, 1)
        s, fp, mask = _scene(rng, v_true, noise=1.2, s1_floor=0.2)
        e = foot_edge(s, fp, mask, v_true - 15)
        assert e is not None
        u = 0.5 * (e.u_range[0] + e.u_range[1])
        errs.append(float(np.polyval(e.line, u)) - v_true)
        sig.append(e.sigma_v_px(u))
    errs_a, sig_a = np.asarray(errs), np.asarray(sig)
    assert abs(np.mean(errs_a)) < 0.3  # px, unbiased
    assert np.mean(np.abs(errs_a) <= 2 * sig_a) >= 0.9
    # The σ is no blanket: it is within a factor 2.5 of the errors' own spread.
    assert np.median(sig_a) < 2.5 * np.std(errs_a)


def test_step_fit_keeps_to_the_step_of_the_sense_asked():
    # A step down at row 50 (the rows above brighter, as the foot's weighted profile is) in a
    # window that also holds a larger step up at row 30 (at 10⁻³ lx a half-width's profile
    # has such dips): with the sense free the larger wins; asked for a step down, the fit
    # finds row 50 (within a pixel: the other step's tail leans on the linear trend).
    r = np.arange(100, dtype=float)
    blur = 2.5

    def above(e: float) -> np.ndarray:
        return 1.0 / (1 + np.exp(-1.702 * (e - r) / blur))

    prof = above(50) - 2.0 * above(30) + 0.01 * np.random.default_rng(0).standard_normal(100)
    free, down, up = (step_fit(prof, 46.0, reach_px=24, blur_px=blur, sign=s) for s in (0, 1, -1))
    assert free is not None and down is not None and up is not None
    assert abs(free[0] - 30.0) < 0.5 and abs(up[0] - 30.0) < 0.5
    assert abs(down[0] - 50.0) < 1.5


def test_polarized_floor_sharpens_the_foot():
    # The same S0 contrast: a floor that also polarizes gives a better-known edge.
    spread = {}
    for s1 in (0.0, 0.6):
        rng = np.random.default_rng(9)
        e = [foot_edge(*_scene(rng, 100.4, noise=1.2, s1_floor=s1), 85.0) for _ in range(25)]
        spread[s1] = float(np.std([np.polyval(x.line, 110) for x in e if x is not None]))
    assert spread[0.6] < 0.8 * spread[0.0]


def test_foot_edge_refuses_noise_only():
    rng = np.random.default_rng(1)
    s = rng.standard_normal((3, H, W)).astype(np.float32)
    fp = np.zeros((H, W), bool)
    fp[5:155, 10:210] = True
    mask = np.zeros((H, W), bool)
    mask[30:85, 62:159] = True
    found = find_target(s, fp)
    assert found is None
    with pytest.raises(ValueError, match="stokes"):
        foot_edge(s[:2], fp, mask, 85.0)


def _true_foot_row(session, u: float) -> float:
    z = np.load(session / "truth.npz")
    cart = z["object_id_behind"] == json.loads((session / "truth.json").read_text())[
        "object_names"].index("cart")
    return float(np.flatnonzero(cart[:, int(u)])[-1]) + 0.5  # below the lowest pixel


def _fuse(session, tmp_path):
    from tests.fusion.test_fuse_ranging import _fused

    return _fused(session, tmp_path)


@pytest.mark.slow
def test_contact_range_at_a_thousandth_of_a_lux(fuse_session, tmp_path):
    res, truth = _fuse(fuse_session("glass-door", lux=1e-3, frames_per_angle=100), tmp_path)
    t = res.target
    assert t is not None and t.case == "contact", res.target_notes
    r_true = truth["targets"][0]["footprint_range_m"]
    err = t.range_m - r_true
    assert abs(err) <= 0.02 * r_true
    assert abs(err) <= 2 * t.range_sigma_m and t.range_sigma_m <= 0.02 * r_true


@pytest.mark.slow
def test_foot_sigma_honest_at_25_frames(fuse_session, tmp_path):
    session = fuse_session("glass-door", lux=1e-3, frames_per_angle=25)
    res, truth = _fuse(session, tmp_path)
    r_true = truth["targets"][0]["footprint_range_m"]
    if res.target is not None:
        assert abs(res.target.range_m - r_true) <= 2 * res.target.range_sigma_m
    else:
        assert res.target_notes and "foot" in res.target_notes[-1]
    # The foot measured anyway, on the outline the pipeline tried last: its σ covers the
    # truth even where it is too wide to range with.
    fp = footprint_mask(res.corners_uv, (res.stokes.shape[2], res.stokes.shape[1]))
    from fusion.pipeline import polarization_maps

    inp_images = _images(session)
    s_raw = polarization_maps(inp_images)[3]
    blob = segment_target(s_raw[0], fp, sigma_px=10.0)
    assert blob is not None
    e = foot_edge(s_raw, fp, blob.mask, float(np.polyval(blob.bottom_line,
                                                           0.5 * sum(blob.u_range))))
    assert e is not None
    u = 0.5 * (e.u_range[0] + e.u_range[1])
    assert abs(float(np.polyval(e.line, u)) - _true_foot_row(session, u)) <= 2 * e.sigma_v_px(u)


def _images(session):
    from app.fuse_inputs import read_session

    return {float(a): im for a, im in read_session(session).images.items()}


@pytest.mark.slow
def test_no_target_behind_an_empty_door(fuse_session, tmp_path):
    # The empty room's nearest miss: at 10⁻² lx seed 2 a 3.05 σ blob over a real step.
    scene = Path(__file__).resolve().parents[2] / "sim" / "scenes" / "door-empty.json"
    res, truth = _fuse(fuse_session(str(scene), seed=2, lux=1e-2, frames_per_angle=25),
                       tmp_path)
    assert not truth["targets"]
    assert res.target is None and res.target_notes
