"""The paper-polar depth model (``fusion.paperpolar``): its regression on synthetic data with a
known law, and what it measures on glass-door against the simulator's truth and beside the
geometry (floor-contact) model.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from app.cli import main
from fusion.paperpolar import PAPER_POLAR, fit_polar_depth
from fusion.pipeline import GEOMETRY
from sim.score import score
from tests.fusion.fuse_sessions import fuse_session
from tests.fusion.test_fuse_ranging import _fused

__all__ = ["fuse_session"]


def _around_pane(n: int, rng: np.random.Generator, law: np.ndarray, noise_m: float):
    """n LiDAR points seen around a pane whose depth from the camera follows ``law`` on
    [1, DoP, AoP/180, S0/255] plus normal noise; returns the fit's arguments and the features."""
    h, w = 200, 300
    footprint = np.zeros((h, w), bool)
    footprint[60:140, 100:200] = True
    uv = np.column_stack([rng.uniform(40, 260, n), rng.uniform(10, 190, n)])
    dop, aop, s0 = rng.uniform(0, 0.4, n), rng.uniform(0, 180, n), rng.uniform(5, 200, n)
    F = np.column_stack([np.ones(n), dop, aop / 180, s0 / 255])
    depth = F @ law + rng.normal(0, noise_m, n)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = np.array([0.03, 0.05, 0.12])
    xyz = origin + dirs * depth[:, None]
    return (xyz, uv, np.ones(n, bool), dop, aop, s0), dict(
        camera_origin=origin, footprint=footprint, exclude=np.zeros(n, bool)), F


def test_regression_recovers_a_linear_law_and_its_sigma_covers_new_points():
    rng = np.random.default_rng(3)
    law = np.array([3.0, -1.5, 0.4, 0.8])
    args, kw, _ = _around_pane(3000, rng, law, 0.05)
    model = fit_polar_depth(*args, **kw, reach_px=40)
    assert model is not None
    # Only the points within 40 px of the footprint are used.
    uv = args[1]
    near = (uv[:, 0] >= 60) & (uv[:, 0] < 240) & (uv[:, 1] >= 20) & (uv[:, 1] < 180)
    assert abs(model.n_points - int(near.sum())) <= 0.02 * near.sum()
    assert abs(model.sigma_m - 0.05) < 0.005
    # The coefficients within 4 standard errors of the law (each from (FᵀF)⁻¹·s²).
    se = model.sigma_m * np.sqrt(np.diag(model.inv_gram))
    assert np.all(np.abs(model.coef - law) <= 4 * se)
    # On fresh points of the same law, ±2σ holds about 95 % of the depths.
    _, _, F_new = _around_pane(2000, rng, law, 0.05)
    depth_new = F_new @ law + rng.normal(0, 0.05, len(F_new))
    pred, sig = model.predict(F_new)
    inside = float(np.mean(np.abs(pred - depth_new) <= 2 * sig))
    assert 0.93 <= inside <= 0.97


def test_too_few_points_around_the_pane_give_no_model():
    rng = np.random.default_rng(0)
    args, kw, _ = _around_pane(30, rng, np.array([3.0, 0, 0, 0]), 0.05)
    assert fit_polar_depth(*args, **kw) is None


@pytest.mark.slow
def test_paper_polar_answers_the_surround_depth_and_geometry_beats_it(fuse_session, tmp_path):
    """What the paper's reading measures behind a glass door (10⁻² lx, 25 frames per angle):
    a depth learnt from the wall and floor around the pane, whose features barely tell depths
    apart, answers a depth inside what it learnt — short of the cart standing behind the pane.
    Measured on seeds 0–9 (``make bench``'s sweep): −25.9 … −31.6 % with σ 4.4–5.2 %; the
    geometry model −0.26 … +0.09 %."""
    res, truth = _fused(fuse_session("glass-door"), tmp_path)
    r_true = truth["targets"][0]["footprint_range_m"]
    pp, geo = res.targets_by_model[PAPER_POLAR], res.targets_by_model[GEOMETRY]
    fit = res.polar_depth
    assert pp is not None and geo is not None and fit is not None
    assert pp.case == PAPER_POLAR and res.target is geo  # the default stays geometry
    # The features explain little of the depth around the pane...
    assert fit.r2 < 0.2 and fit.n_points > 500
    # ...so the answer lies inside the depths learnt (the camera's distance, ± 2 residual σ;
    # the horizontal range is at most the camera distance) and the truth beyond them.
    lo, hi = fit.depth_span_m
    assert lo - 2 * fit.sigma_m <= pp.range_m <= hi + 2 * fit.sigma_m
    assert r_true > hi + 2 * fit.sigma_m
    # Its own 2σ does not cover the truth; the geometry's error is ≥ 20 × smaller and covered.
    err_pp, err_geo = pp.range_m - r_true, geo.range_m - r_true
    assert err_pp < 0 and abs(err_pp) > 2 * pp.range_sigma_m
    assert abs(err_geo) <= 2 * geo.range_sigma_m and 20 * abs(err_geo) < abs(err_pp)
    # Scored as any ranged target: the same error, and along the same rays the centre's lateral
    # error stays small.
    s = score(truth, {"glass": res.glass.as_json()}, {"targets": [pp.as_json()]})["targets"][0]
    assert s["range_error_m"] == pytest.approx(err_pp, abs=1e-3)
    assert not s["within_2_sigma"] and s["lateral_error_m"] <= 0.05


@pytest.mark.slow
def test_fuse_with_paper_polar_writes_its_points_and_scores_both(fuse_session, tmp_path, capsys):
    s = tmp_path / "session"
    shutil.copytree(fuse_session("glass-door"), s)
    assert main(["sim", "truth-calib", str(s), "--out", str(s / "calibration.json")]) == 0
    assert main(["fuse", str(s), "--depth-model", "paper-polar"]) == 0
    assert "(paper-polar)" in capsys.readouterr().out
    out = s / "fusion"
    (t,) = json.loads((out / "target.json").read_text())["targets"]
    m = json.loads((out / "metrics.json").read_text())
    assert t["case"] == PAPER_POLAR and m["depth_model"] == PAPER_POLAR
    assert m["depth_models"][PAPER_POLAR] == t
    assert m["depth_models"][GEOMETRY]["case"] == "contact"
    from drivers.cloudio import read_cloud

    cloud = read_cloud(out / "fused.ply")
    img = cloud.fields["source"] == 1
    # The image-derived points stand at the paper-polar range (the median of their own).
    horiz = np.hypot(cloud.xyz[img, 0], cloud.xyz[img, 1])
    assert abs(float(np.median(horiz)) - t["range_m"]) < 1e-3
    assert main(["sim", "score", str(s)]) == 0
    sc = json.loads((out / "score.json").read_text())
    both = sc["depth_models"]
    assert abs(both[GEOMETRY]["range_error_pct"]) <= 2
    assert both[PAPER_POLAR]["range_error_m"] == pytest.approx(
        sc["targets"][0]["range_error_m"])
    assert "depth model paper-polar" in (out / "report.html").read_text()
    with pytest.raises(SystemExit) as exc:  # a model it does not know: a usage error
        main(["fuse", str(s), "--depth-model", "nosuch", "--overwrite"])
    assert exc.value.code == 2
