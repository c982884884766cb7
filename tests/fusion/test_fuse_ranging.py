"""The hidden target ranged on cached renders, against the simulator's truth.

glass-door (contact in view) at 10⁻² lx, 25 frames per angle: range error ≤ 2 % of range, within
2σ, σ ≤ 2 %, lateral centre error ≤ 5 cm. glass-cart (the sill hides the contact): the bounds
interval holds the truth and is no wider than the geometric interval + 10 %. Synthetic: a foot
edge measured level off the image's centre is ranged as the line along the pane it is.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.fuse_inputs import read_calib, read_session
from fusion.fill import TargetBlob
from fusion.footedge import FootEdge
from fusion.pipeline import Camera, FuseError, fuse
from fusion.projection import project_points
from fusion.ranging import Floor, range_target, ray_plane
from sim.score import score, silhouette_width_m, truth_calibration
from tests.fusion.fuse_sessions import fuse_session

__all__ = ["fuse_session"]


def _fused(session, tmp_path):
    truth = json.loads((session / "truth.json").read_text())
    calib = tmp_path / "calib.json"
    calib.write_text(json.dumps(truth_calibration(truth)))
    cal = read_calib(calib)
    inp = read_session(session)
    res = fuse({float(a): im for a, im in inp.images.items()}, inp.dirs_lidar, inp.range_m,
               inp.intensity, Camera(cal.K, cal.dist, cal.R, cal.t, cal.size))
    return res, truth


@pytest.mark.slow
def test_contact_range_behind_a_glass_door(fuse_session, tmp_path):
    res, truth = _fused(fuse_session("glass-door"), tmp_path)
    t = res.target
    assert t is not None and t.case == "contact"
    (true_t,) = truth["targets"]
    r_true = true_t["footprint_range_m"]
    err = t.range_m - r_true
    assert abs(err) <= 0.02 * r_true
    assert abs(err) <= 2 * t.range_sigma_m and t.range_sigma_m <= 0.02 * r_true
    s = score(truth, {"glass": res.glass.as_json()}, {"targets": [t.as_json()]})
    assert s["targets"][0]["lateral_error_m"] <= 0.05
    # The image-derived points stand on the cart's front face: at its depth, inside its width.
    ic = res.image_cloud.xyz_m
    front_y = true_t["center_lidar"][1] - true_t["size_m"][2] / 2
    assert ic.shape[0] > 500
    assert np.median(np.abs(ic[:, 1] - front_y)) < 0.05
    assert np.all(np.abs(ic[:, 0] - true_t["center_lidar"][0]) < true_t["size_m"][0] / 2 + 0.05)


@pytest.mark.slow
def test_bounds_behind_a_window_hold_the_truth(fuse_session, tmp_path):
    res, truth = _fused(fuse_session("glass-cart"), tmp_path)
    t = res.target
    assert t is not None and t.case == "bounds" and t.range_m is None
    (true_t,) = truth["targets"]
    near, far = t.range_interval_m
    assert near <= true_t["footprint_range_m"] <= far
    g_near, g_far = true_t["range_interval_geometric_m"]
    assert far - near <= 1.1 * (g_far - g_near)
    assert t.as_json()["range_m"] is None
    _width_holds(t, true_t)


def _width_holds(t, true_t):
    """A bounds target claims no size, and its width interval holds the true silhouette's width
    across the line of sight, its ends within 3 cm: 5 pixels of the blob's edges at 5 m."""
    assert t.as_json()["size_m"] == [None, None, None]
    silhouette = silhouette_width_m(true_t)
    w_near, w_far = t.width_interval_m
    assert w_near - 0.03 <= silhouette <= w_far + 0.03, (t.width_interval_m, silhouette)


def test_ray_meets_the_floor_where_geometry_says():
    # From 1.32 m above the floor, 45° down: the floor 1.32 m ahead.
    plane = np.array([0.0, 0.0, 1.0, 1.2])
    d = np.array([[0.0, np.sqrt(0.5), -np.sqrt(0.5)]])
    p = ray_plane(np.array([0.0, 0.0, 0.12]), d, plane)
    assert np.allclose(p, [[0.0, 1.32, -1.2]])
    assert np.all(np.isnan(ray_plane(np.zeros(3), -d, plane)))


def test_fuse_refuses_a_cloud_without_a_pane():
    dirs = np.array([[0.0, 1.0, 0.0]] * 50)
    img = np.zeros((40, 60))  # large enough for the default Stokes filter's window
    cam = Camera(np.eye(3), np.zeros(5), np.eye(3), np.zeros(3), (60, 40))
    with pytest.raises(FuseError, match="no pane"):
        fuse({a: img for a in (0.0, 45.0, 90.0, 135.0)}, dirs, np.full((3, 50), 5.0),
             np.full((3, 50), 30.0), cam)
    with pytest.raises(ValueError, match="the calibration's image 60 × 50"):
        fuse({a: img for a in (0.0, 45.0, 90.0, 135.0)}, dirs, np.full((3, 50), 5.0),
             np.full((3, 50), 30.0), Camera(np.eye(3), np.zeros(5), np.eye(3), np.zeros(3),
                                            (60, 50)))


def _level_edge_blob(v_mid: float, u_range: tuple[int, int]) -> TargetBlob:
    """A blob whose lowest edge was measured level at row ``v_mid`` (its slope too noisy to
    keep: the edge's covariance holds no slope)."""
    cov = np.zeros((2, 2))
    cov[1, 1] = 0.3 ** 2
    line = np.array([0.0, v_mid])
    edge = FootEdge(line, cov, u_range, np.array(u_range, float), np.full(2, v_mid), 0.3,
                    np.ones(3), 10.0)
    mask = np.zeros((576, 720), bool)
    return TargetBlob(mask, mask, line, u_range, 0.3, 8, False, v_mid - 100, 10.0, edge)


def test_a_level_edge_off_the_centre_is_taken_along_the_pane():
    # A camera rolled 1°, 1.32 m above the floor; the cart's foot 4.73 m away, x 0.25–0.95 m,
    # along the pane (y = 3.55 m). Off the image's centre that line is not level: a level line
    # through its middle row puts the nearest end too far.
    roll = np.deg2rad(1.0)
    base = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # camera z along LiDAR y
    rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
    R = rz @ base
    centre = np.array([0.03, 0.05, 0.12])
    t = -R @ centre
    K = np.array([[600.0, 0, 360], [0, 600.0, 288], [0, 0, 1]])
    dist = np.zeros(5)
    floor = Floor(np.array([0.0, 0.0, 1.0, 1.2]), 0.002, 1000)
    pane = np.array([0.0, 1.0, 0.0, -3.55])
    xs = np.linspace(0.25, 0.95, 101)
    foot = np.column_stack([xs, np.full(xs.size, 4.73), np.full(xs.size, -1.2)])
    uv, _ = project_points(foot, K, dist, R, t)
    span = uv[-1, 0] - uv[0, 0]
    u_range = (int(uv[0, 0] + 0.1 * span), int(uv[-1, 0] - 0.1 * span))
    inner = (uv[:, 0] >= u_range[0]) & (uv[:, 0] <= u_range[1])
    blob = _level_edge_blob(float(np.mean(uv[inner, 1])), u_range)
    got = range_target(blob, floor, pane, K=K, dist=dist, R=R, t=t)
    assert got is not None and got.case == "contact"
    # The nearest point of the inner 80 % (x ≈ 0.32 m) is what can be ranged.
    r_inner = float(np.hypot(0.25 + 0.1 * 0.7, 4.73))
    assert abs(got.range_m - r_inner) <= 0.002 * r_inner
