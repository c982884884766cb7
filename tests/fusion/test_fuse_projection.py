"""Projection with occlusion, against the sim's truth of what the camera sees.

``sim/scenes/pillar-wall.json``: a pillar 2 m ahead of a wall at 4 m, the camera 25 cm right of
the LiDAR, so the pillar hides from the camera a band of wall the LiDAR sees (≈ 55 px wide).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fusion.cloud import accumulate
from fusion.projection import (
    colour_points,
    edge_strength,
    polar_rgb,
    project_points,
    splat_for,
)

SCENE = Path(__file__).resolve().parents[2] / "sim" / "scenes" / "pillar-wall.json"


@pytest.fixture(scope="module")
def pillar(shared_data):
    import cv2

    from sim.camera import CameraParams
    from sim.lidar import LidarSim
    from sim.ml30s_wire import read_angle_table
    from sim.raycast import Tracer
    from sim.scene import load_scene

    scene = load_scene(SCENE)
    table = read_angle_table(shared_data / "ml30s" / "ML30S_A1_Default.cal")
    lid = LidarSim(scene, table, seed=4)
    shots = [lid.frame() for _ in range(6)]
    az, el = table.slot_angles_deg()
    from sim.ml30s_wire import directions

    dirs = directions(az, el).astype(np.float64)
    cloud = accumulate(dirs, np.stack([s.distance_m for s in shots]),
                       np.stack([s.reflectivity for s in shots]).astype(float), min_returns=3)
    cam = CameraParams()
    R, t = scene.R_cam_from_lidar, scene.t_cam_from_lidar_m
    origin = -R.T @ t
    tracer = Tracer(scene)
    # Truth: the slot's true beam to the true surface it reported (at a depth edge a beam's
    # footprint may report the nearer surface while its centre ray meets the farther one; of
    # the frames' true ranges, the one nearest the accumulated range), seen from the camera.
    r_true = np.stack([s.range_true_m for s in shots])[:, cloud.slot]
    pick = np.nanargmin(np.abs(np.nan_to_num(r_true, nan=1e9) - cloud.range_m), axis=0)
    true_pts = lid.dirs[cloud.slot] * r_true[pick, np.arange(cloud.n), None]
    seen = tracer.visible_from(origin, true_pts, tol_m=0.01)
    # The camera's true depth image, for the 2-px band at depth edges.
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    und = cv2.undistortPoints(np.stack([u.ravel(), v.ravel()], 1)[:, None, :], cam.camera_matrix,
                              np.asarray(cam.dist)).reshape(-1, 2)
    d_cam = np.column_stack([und, np.ones(len(und))])
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    depth = (tracer.cast(origin, d_cam @ R).t_m * d_cam[:, 2]).reshape(cam.height, cam.width)
    return dict(scene=scene, cloud=cloud, cam=cam, R=R, t=t, seen=seen, depth=depth,
                true_pts=true_pts, dirs=dirs)


def _band(depth: np.ndarray, px: int = 2) -> np.ndarray:
    import cv2

    d = np.nan_to_num(depth, posinf=1e3)
    jump = np.zeros(d.shape, bool)
    jump[:, 1:] |= np.abs(np.diff(d, axis=1)) > 0.05 * d[:, 1:]
    jump[1:, :] |= np.abs(np.diff(d, axis=0)) > 0.05 * d[1:, :]
    return cv2.dilate(jump.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0


@pytest.mark.slow
def test_hidden_points_get_no_colour_and_seen_ones_do(pillar):
    from fusion.glass import beam_spacing_rad

    p = pillar
    cam, cloud = p["cam"], p["cloud"]
    h, w = cam.height, cam.width
    ramp = np.tile(np.linspace(1, 2, w), (h, 1))
    maps = {"s0": ramp, "dop": ramp * 0, "aop_deg": ramp * 0, "edge": ramp * 0}
    splat = splat_for(beam_spacing_rad(p["dirs"]), cam.camera_matrix)
    proj = colour_points(cloud.xyz_m, K=cam.camera_matrix, dist=np.asarray(cam.dist), R=p["R"],
                         t=p["t"], size=(w, h), maps=maps, splat_px=splat)
    uv_true, _ = project_points(p["true_pts"], cam.camera_matrix, np.asarray(cam.dist), p["R"],
                                p["t"])
    inside = np.all(np.isfinite(uv_true), axis=1) & (uv_true[:, 0] >= 0) & (uv_true[:, 0] < w) \
        & (uv_true[:, 1] >= 0) & (uv_true[:, 1] < h)
    hidden = inside & ~p["seen"]
    assert hidden.sum() > 200, "the scene must hide part of the wall from the camera"
    assert not np.any(proj.visible & hidden)
    assert np.all(np.isnan(proj.s0[hidden]))
    ui = np.clip(np.round(np.nan_to_num(uv_true[:, 0])).astype(int), 0, w - 1)
    vi = np.clip(np.round(np.nan_to_num(uv_true[:, 1])).astype(int), 0, h - 1)
    judged = inside & p["seen"] & ~_band(p["depth"])[vi, ui]
    assert np.mean(proj.visible[judged]) >= 0.95
    # A coloured point carries the image's value at its pixel.
    got = proj.s0[proj.visible]
    assert np.allclose(got, ramp[0, np.floor(proj.uv_px[proj.visible, 0] + 0.5).astype(int)])


def test_transparent_points_neither_hide_nor_take_colour():
    K = np.array([[500.0, 0, 50], [0, 500, 50], [0, 0, 1]])
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # LiDAR (X, Y fwd, Z up) → camera
    pts = np.array([[0.0, 2.0, 0.0], [0.0, 4.0, 0.0], [0.1, 4.0, 0.0]])
    maps = {k: np.ones((100, 100)) for k in ("s0", "dop", "aop_deg", "edge")}
    opaque = colour_points(pts, K=K, dist=np.zeros(5), R=R, t=np.zeros(3), size=(100, 100),
                           maps=maps, splat_px=3)
    assert opaque.visible.tolist() == [True, False, True]  # the far point right behind is hidden
    glass = colour_points(pts, K=K, dist=np.zeros(5), R=R, t=np.zeros(3), size=(100, 100),
                          maps=maps, splat_px=3, transparent=np.array([True, False, False]))
    assert glass.visible.tolist() == [False, True, True]
    with pytest.raises(ValueError, match="image is 90"):
        colour_points(pts, K=K, dist=np.zeros(5), R=R, t=np.zeros(3), size=(100, 90),
                      maps=maps, splat_px=3)


def test_pseudo_colour_hue_follows_aop_and_edges_sit_on_a_step():
    import cv2

    s0 = np.ones((40, 60))
    s0[:, 30:] = 3.0
    aop = np.full((40, 60), 90.0)
    rgb = polar_rgb(s0, np.full((40, 60), 0.3), aop)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    assert abs(int(hsv[5, 45, 0]) - 90) <= 1 and hsv[5, 45, 1] == 255
    e = edge_strength(s0)
    cols = np.flatnonzero(e.any(axis=0))
    assert cols.size and np.all(np.abs(cols - 29.5) <= 2)
