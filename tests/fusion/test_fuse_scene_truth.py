"""The sim's truth for fusion: the pane's visible corners, footprint range, the sight interval."""

from __future__ import annotations

import numpy as np
import pytest

from sim.scene import Box, footprint_range_m, make_scene, rotation_deg


def _ray_plane(p: np.ndarray, center: np.ndarray, normal: np.ndarray) -> np.ndarray:
    return p * (center @ normal) / (p @ normal)


def test_frontal_pane_is_seen_whole():
    _, truth = make_scene("glass-cart", seed=0)
    g = truth["glass"]
    assert np.allclose(g["visible_corners_lidar"], g["corners_lidar"], atol=0.005)


def test_oblique_pane_is_seen_through_the_opening_only():
    # The opening's far edges (y = 3.6, x = ±0.6, z −0.7…0.3) projected from the LiDAR onto
    # the yawed pane's plane are its visible corners; the pane itself is larger.
    _, truth = make_scene("glass-cart-oblique", seed=0)
    g = truth["glass"]
    n = np.asarray(g["normal_lidar"])
    c = np.mean(g["corners_lidar"], axis=0)
    opening = np.array([[-0.6, 3.6, -0.7], [0.6, 3.6, -0.7], [0.6, 3.6, 0.3], [-0.6, 3.6, 0.3]])
    expect = np.array([_ray_plane(p, c, n) for p in opening])
    assert np.allclose(g["visible_corners_lidar"], expect, atol=0.01)
    assert not np.allclose(g["visible_corners_lidar"], g["corners_lidar"], atol=0.1)


def test_footprint_range_is_the_nearest_floor_point_of_a_turned_box():
    # A 1 × 1 box turned 45° about Z, centred 5 m ahead: its nearest corner is 5 − √2/2 away.
    b = Box("t", np.array([0.0, 5.0, 0.0]), np.array([1.0, 1.0, 1.0]), "wood",
            rotation_deg(0, 0, 45), target=True)
    assert footprint_range_m(b) == pytest.approx(5 - np.sqrt(0.5), abs=1e-9)
    b0 = Box("t", np.array([2.0, 5.0, 0.0]), np.array([1.0, 1.0, 1.0]), "wood")
    assert footprint_range_m(b0) == pytest.approx(np.hypot(1.5, 4.5), abs=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_door_shows_the_contact_and_window_hides_it(seed):
    _, door = make_scene("glass-door", seed=seed)
    _, window = make_scene("glass-cart", seed=seed)
    (td,), (tw,) = door["targets"], window["targets"]
    assert td["contact_visible"] and not tw["contact_visible"]
    near, far = tw["range_interval_geometric_m"]
    assert near < tw["footprint_range_m"] < far
    # Behind the door the lowest seen point is on the floor, at the footprint's front edge.
    assert td["range_interval_geometric_m"][1] == pytest.approx(td["footprint_range_m"], abs=0.03)
