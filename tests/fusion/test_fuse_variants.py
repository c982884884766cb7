"""Scene variants read from ``sim/scenes/*.json`` (the cart's distance, size and yaw, a cart as
wide as most of the door; the door's place, one moved right until the cabinet in front of it
hides part of it, and one where a low cabinet hides the cart's foot; a window with the cart
close behind it), rendered at 10⁻² lx, 25 frames per angle: the range holds (contact: error
≤ 2 % of range and within 2σ, lateral ≤ 5 cm) and so do the bounds (the interval holds the
truth, no wider than the geometric one + 10 %). The wide cart is ranged at 10⁻³ lx too.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.score import score
from tests.fusion.fuse_sessions import fuse_session
from tests.fusion.test_fuse_ranging import _fused, _width_holds

__all__ = ["fuse_session"]

SCENES = Path(__file__).resolve().parents[2] / "sim" / "scenes"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["door-cart-near", "door-cart-yawed", "door-shifted",
                                  "door-cart-wide", "door-behind-cabinet"])
def test_contact_range_holds_on_variants(fuse_session, tmp_path, name):
    res, truth = _fused(fuse_session(str(SCENES / f"{name}.json")), tmp_path)
    t = res.target
    assert t is not None and t.case == "contact", res.target_notes
    r_true = truth["targets"][0]["footprint_range_m"]
    err = t.range_m - r_true
    assert abs(err) <= 0.02 * r_true and abs(err) <= 2 * t.range_sigma_m, (t.range_m, r_true)
    s = score(truth, {"glass": res.glass.as_json()}, {"targets": [t.as_json()]})
    assert s["targets"][0]["lateral_error_m"] <= 0.05


@pytest.mark.slow
@pytest.mark.parametrize("name", ["window-cart-near", "door-cart-behind-cabinet"])
def test_bounds_hold_where_the_contact_is_hidden(fuse_session, tmp_path, name):
    # Behind a window's sill, and behind a door whose lower part a low cabinet in front hides
    # (the cart's top seen above it, its foot not).
    res, truth = _fused(fuse_session(str(SCENES / f"{name}.json")), tmp_path)
    t = res.target
    assert t is not None and t.case == "bounds", res.target_notes
    (true_t,) = truth["targets"]
    near, far = t.range_interval_m
    assert near <= true_t["footprint_range_m"] <= far
    g_near, g_far = true_t["range_interval_geometric_m"]
    assert far - near <= 1.1 * (g_far - g_near)
    _width_holds(t, true_t)


@pytest.mark.slow
def test_wide_cart_ranged_at_a_thousandth_of_a_lux(fuse_session, tmp_path):
    # The cart covers over a third of the door's footprint and stands ~15 px clear of its
    # frame: at 10⁻³ lx, 25 frames per angle its rows' background must still come from the row
    # ends and its contrast from the residual beside it (seeds 0-2 ranged within 0.4 %, seed 3
    # refused).
    res, truth = _fused(fuse_session(str(SCENES / "door-cart-wide.json"), lux=1e-3), tmp_path)
    t = res.target
    assert t is not None and t.case == "contact", res.target_notes
    r_true = truth["targets"][0]["footprint_range_m"]
    err = t.range_m - r_true
    assert abs(err) <= 0.02 * r_true and abs(err) <= 2 * t.range_sigma_m, (t.range_m, r_true)
