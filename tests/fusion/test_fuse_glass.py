"""The pane found in rendered sessions: normal within 1°, visible corners within 3 cm of truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.fuse_inputs import read_session
from fusion.cloud import accumulate
from fusion.glass import blind_zone, find_glass
from tests.fusion.fuse_sessions import fuse_session

__all__ = ["fuse_session"]


def _glass(session):
    inp = read_session(session, max_frames=10)
    cloud = accumulate(inp.dirs_lidar, inp.range_m, inp.intensity, min_returns=3)
    truth = json.loads((session / "truth.json").read_text())
    return inp, find_glass(cloud, inp.dirs_lidar), truth


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["glass-cart", "glass-cart-oblique", "glass-door"])
def test_pane_plane_and_visible_corners_match_truth(fuse_session, scene):
    session = fuse_session(scene, frames_per_angle=25 if scene != "glass-cart-oblique" else 1)
    _, glass, truth = _glass(session)
    assert glass is not None
    n_true = np.asarray(truth["glass"]["normal_lidar"])
    assert np.degrees(np.arccos(np.clip(glass.normal_lidar @ n_true, -1, 1))) < 1.0
    err = np.linalg.norm(glass.corners_lidar - np.asarray(truth["glass"]["visible_corners_lidar"]),
                         axis=1)
    assert np.all(err < 0.03), f"corner errors {np.round(err * 100, 1)} cm"
    # The blind zone is the beams whose true first surface is the pane (within the edge beams).
    arrays = np.load(session / "truth.npz")
    on_pane = arrays["lidar_object_id"] == truth["object_names"].index("pane")
    agree = np.mean(glass.blind_slots[on_pane])
    extra = np.sum(glass.blind_slots & ~on_pane) / on_pane.sum()
    assert agree > 0.97 and extra < 0.03


@pytest.mark.slow
def test_no_glass_in_the_open_room(fuse_session):
    _, glass, truth = _glass(fuse_session("open-room", frames_per_angle=1))
    assert truth["glass"] is None and glass is None


def test_blind_zone_is_the_beams_through_the_quadrilateral():
    # A 2 × 1 m pane 4 m ahead; beams at known angles in and out of it.
    plane = np.array([0.0, -1.0, 0.0, 4.0])
    corners = np.array([[-1.0, 4, -0.5], [1.0, 4, -0.5], [1.0, 4, 0.5], [-1.0, 4, 0.5]])
    targets = np.array([[0, 4, 0], [0.9, 4, 0.4], [1.1, 4, 0], [0, 4, -0.6], [0, -4, 0]], float)
    dirs = targets / np.linalg.norm(targets, axis=1, keepdims=True)
    assert blind_zone(dirs, plane, corners).tolist() == [True, True, False, False, False]


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["glass-cart", "glass-door"])
def test_camera_sees_through_the_pane_and_places_its_sides(fuse_session, scene):
    from fusion.glass_image import refine_outline
    from fusion.pipeline import polarization_maps
    from sim.score import truth_calibration

    session = fuse_session(scene)
    inp, glass, truth = _glass(session)
    c = truth_calibration(truth)
    s0 = polarization_maps({float(a): im for a, im in inp.images.items()})[0][0]
    cloud = accumulate(inp.dirs_lidar, inp.range_m, inp.intensity, min_returns=3)
    out = refine_outline(glass.corners_lidar, glass.plane, s0, cloud.drop_invalid().xyz_m,
                         K=np.asarray(c["K"]), dist=np.asarray(c["dist"]),
                         R=np.asarray(c["R"]), t=np.asarray(c["t"]))
    # The outline's left and right sides stand out in S0 (lit wall, dim view through glass).
    assert out.seen[1] and out.seen[3], out.as_json()
    vis = np.asarray(truth["glass"]["visible_corners_lidar"])
    err_cam = np.linalg.norm(out.corners_lidar - vis, axis=1)
    err_lidar = np.linalg.norm(glass.corners_lidar - vis, axis=1)
    assert np.all(err_cam < 0.03), f"corner errors {np.round(err_cam * 100, 1)} cm"
    assert err_cam.max() <= err_lidar.max() + 0.002
