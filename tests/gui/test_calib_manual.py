"""A manual calibration pair carries the DoP, AoP and reflectivity the board's own pairs carry
(paper-polar weighs pairs by them), read by the same functions."""

from __future__ import annotations

import numpy as np
import pytest

from tests.renders import rendered


@pytest.fixture(scope="module")
def view():
    from app.gui import calib_model as cm

    v = cm.load_pose(rendered("calib-board", seed=0, pose=0))
    assert v.ok, v.found
    return v


def test_a_manual_pair_has_the_polarization_and_reflectivity_of_its_pixel_and_slot(view):
    from app.calib_board import polarization_at, reflectivity_near
    from app.gui import calib_model as cm

    auto = view.found.pairs
    slot = int(view.cloud.slot[np.argmax(view.cloud.intensity)])  # a bright slot, not 0
    xyz = view.point_of_slot(slot)
    h, w = view.s0.shape
    for uv in (tuple(auto.uv_px[0]), (0.31 * w, 0.77 * h)):  # a board corner; off the board
        pair = cm.manual_pair(view, 0, uv, slot)
        assert pair is not None and pair.slot == slot and np.allclose(pair.xyz_m, xyz)
        dop, aop = polarization_at(view.images, np.array([uv]))
        assert (pair.dop, pair.aop_deg) == (dop[0], aop[0])
        assert pair.intensity == reflectivity_near(view.cloud, xyz[None])[0]
        # and that is the slot's own reflectivity, as the cloud holds it
        k = int(np.flatnonzero(view.cloud.slot == slot)[0])
        assert pair.intensity == pytest.approx(float(view.cloud.intensity[k]), abs=0)
        assert 0.0 <= pair.dop <= 1.0 and 0.0 <= pair.aop_deg < 180.0
    # picked on a board corner's pixel, its DoP and AoP are that automatic pair's
    on_corner = cm.manual_pair(view, 0, tuple(auto.uv_px[0]), slot)
    assert on_corner is not None
    assert (on_corner.dop, on_corner.aop_deg) == (auto.dop[0], auto.aop_deg[0])


def test_the_solved_pairs_keep_their_polarization_columns_with_a_manual_pair(view):
    from app.gui import calib_model as cm

    pair = cm.manual_pair(view, 0, (40.0, 30.0), int(view.cloud.slot[0]))
    assert pair is not None
    used, refs, _ = cm._pose_inputs([view], cm.Selection(manual=[pair]))
    (pp,) = used
    assert refs[-1] == cm.PairRef(0, 0, manual=True)
    n = len(view.found.pairs)
    for name, value in (("dop", pair.dop), ("aop_deg", pair.aop_deg),
                        ("intensity", pair.intensity)):
        col = getattr(pp.pairs, name)
        assert col is not None, name  # one pair without it would drop the column for all
        assert col[-1] == value
        assert np.array_equal(col[:n], getattr(view.found.pairs, name))
