"""Scenes: the file format, the built-ins, and truth that agrees with what the sensors see."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from sim.camera import CameraSim
from sim.lidar import LidarSim
from sim.ml30s_wire import read_angle_table
from sim.raycast import Tracer
from sim.scene import load_scene, make_scene, scene_dict


@pytest.fixture(scope="module")
def table(shared_data):
    return read_angle_table(shared_data / "ml30s" / "ML30S_A1_Default.cal")


def test_a_scene_file_reads_like_the_builtin(tmp_path):
    d = scene_dict("glass-cart", seed=5)
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(d))
    from_file = load_scene(path)
    builtin, _ = make_scene("glass-cart", seed=5)
    assert [b.name for b in from_file.boxes] == [b.name for b in builtin.boxes]
    np.testing.assert_array_equal(from_file.R_cam_from_lidar, builtin.R_cam_from_lidar)
    np.testing.assert_array_equal(from_file.panes[0].corners, builtin.panes[0].corners)


def test_bad_scene_files_name_the_file_and_field(tmp_path):
    d = scene_dict("open-room", seed=0)
    d["boxes"][2]["material"] = "unobtainium"
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"bad.json: boxes\[2\]: unknown material 'unobtainium'"):
        load_scene(path)
    path.write_text('{"boxes": [\n  {"name": "x",}\n]}')
    with pytest.raises(ValueError, match=r"bad.json: line 2"):
        load_scene(path)
    with pytest.raises(ValueError, match="unknown scene"):
        make_scene("no-such-scene")


@pytest.mark.slow
def test_seeds_move_the_cart_but_keep_it_behind_the_pane():
    centres = []
    for seed in range(4):
        _, truth = make_scene("glass-cart", seed=seed)
        (cart,) = truth["targets"]
        centres.append(cart["center_lidar"])
        pane_y = np.mean(np.asarray(truth["glass"]["corners_lidar"])[:, 1])
        # 1–2 m behind the glass (the issue), measured to the cart's front face.
        depth = cart["size_m"][2]  # [w, h, d]: d along the boresight
        assert 1.0 <= cart["center_lidar"][1] - depth / 2 - pane_y <= 2.0
    assert len({tuple(c) for c in centres}) == 4


@pytest.mark.slow
def test_truth_extrinsics_project_lidar_points_onto_what_the_camera_renders():
    scene, truth = make_scene("glass-cart", seed=2)
    cam = CameraSim(scene, seed=2)
    R, t = np.asarray(truth["extrinsics"]["R"]), np.asarray(truth["extrinsics"]["t"])
    K = np.asarray(cam.intrinsics()["K"])
    dist = np.asarray(cam.intrinsics()["dist"])
    # Points on the pane (inside its corners) and on the wall above it, in the LiDAR frame.
    c = np.asarray(truth["glass"]["corners_lidar"])
    pts = {"pane": [c.mean(axis=0), 0.7 * c[0] + 0.3 * c[2], 0.3 * c[1] + 0.7 * c[3]],
           "wall_front_above": [np.array([0.1, 3.5, 0.7]), np.array([-0.4, 3.5, 0.5])]}
    for name, ps in pts.items():
        x_cam = (R @ np.asarray(ps).T).T + t
        uv, _ = cv2.projectPoints(x_cam, np.zeros(3), np.zeros(3), K, dist)
        for u, v in uv.reshape(-1, 2):
            assert cam.names[cam.object_id[round(v), round(u)]] == name
    # And the rendered depth there is that point's camera z (to the pixel's footprint, 1 cm).
    z = ((R @ c.mean(axis=0)) + t)[2]
    uv, _ = cv2.projectPoints(((R @ c.mean(axis=0)) + t)[None], np.zeros(3), np.zeros(3), K, dist)
    u, v = uv.reshape(2)
    assert cam.depth_m[round(v), round(u)] == pytest.approx(z, abs=0.01)


@pytest.mark.slow
def test_calibration_board_poses_are_seen_by_both_sensors(table):
    scene, truth = make_scene("calib-board", seed=0)
    assert len(truth["board"]["poses"]) >= 10
    cam = CameraSim(scene, seed=0)  # for the intrinsics only
    K, dist = np.asarray(cam.intrinsics()["K"]), np.asarray(cam.intrinsics()["dist"])
    lid = LidarSim(scene, table, seed=0)
    w, h = truth["board"]["size_m"][0], truth["board"]["size_m"][2]
    local = np.array([[-w / 2, 0, -h / 2], [w / 2, 0, -h / 2], [w / 2, 0, h / 2],
                      [-w / 2, 0, h / 2]])
    R, t = scene.R_cam_from_lidar, scene.t_cam_from_lidar_m
    glass_y = np.min(np.asarray(truth["glass"]["corners_lidar"])[:, 1])
    for i in range(len(scene.board_poses)):
        posed = scene.with_pose(i)
        board = next(b for b in posed.boxes if b.name == "board")
        corners = local @ board.R_lidar_from_box.T + board.center_m
        assert corners[:, 1].max() < glass_y  # in front of the glass
        uv, _ = cv2.projectPoints(corners @ R.T + t, np.zeros(3), np.zeros(3), K, dist)
        uv = uv.reshape(-1, 2)
        assert np.all((uv > 0) & (uv < [720, 576])), f"pose {i}: board leaves the image"
        hits = Tracer(posed).cast(np.zeros(3), lid.dirs)
        on_board = hits.obj == [b.name for b in posed.boxes].index("board")
        assert on_board.sum() > 300, f"pose {i}: {on_board.sum()} LiDAR fires on the board"


@pytest.mark.slow
def test_oblique_pane_fills_the_opening_and_polarizes_more(table):
    scene, truth = make_scene("glass-cart-oblique", seed=0)
    n = np.asarray(truth["glass"]["normal_lidar"])
    assert np.degrees(np.arccos(-n[1])) == pytest.approx(35.0)
    lid = LidarSim(scene, table, seed=0)
    # Through the opening only pane or wall: nothing from behind leaks past its ends.
    names = lid.tracer.names
    first = np.asarray([names[i] for i in lid.first.obj])
    assert not np.isin(first, ["cart", "wall_far"]).any()
    assert (first == "pane").sum() > 1000


@pytest.mark.slow
def test_target_size_is_width_height_depth_in_the_lidar_frame():
    # The contract's size_m is [w, h, d]; it once held the extents in X, Y, Z order, which
    # read as a 0.5 m tall, 1.0 m deep cart. The cart is 0.7 m wide (X), 1.0 m tall (Z) and
    # 0.5 m deep (Y), standing on the floor.
    scene, truth = make_scene("glass-cart", seed=0)
    (cart,) = truth["targets"]
    assert cart["size_m"] == pytest.approx([0.7, 1.0, 0.5], abs=1e-12)
    floor = next(b for b in scene.boxes if b.name == "floor")
    floor_top = floor.center_m[2] + floor.size_m[2] / 2
    assert cart["center_lidar"][2] - cart["size_m"][1] / 2 == pytest.approx(floor_top)
    # A rotated target: the board turned 90° about Z shows its 0.02 m thickness as width and
    # its 0.8 m length as depth.
    d = scene_dict("calib-board", seed=0)
    d["board_poses"] = [{"center_m": [0, 2, 0], "rotation_deg": [0, 0, 90]}]
    from sim.scene import scene_from_dict, scene_truth

    (board,) = [t for t in scene_truth(scene_from_dict(d))["targets"] if t["name"] == "board"]
    assert board["size_m"] == pytest.approx([0.02, 0.56, 0.8], abs=1e-12)


@pytest.mark.slow
def test_objects_in_front_of_the_glass_are_seen_by_both_sensors(table):
    # The glass-cart has "a few objects in front of the glass"; the desk and the bin
    # once stood outside the camera's view, which then saw only the wall, the pane and the cart.
    scene, truth = make_scene("glass-cart", seed=0)
    pane_y = np.min(np.asarray(truth["glass"]["corners_lidar"])[:, 1])
    room = {"floor", "ceiling", "pane", "cart"} | {b.name for b in scene.boxes if "wall" in b.name}
    front = [b.name for b in scene.boxes if b.name not in room and b.center_m[1] < pane_y]
    assert len(front) >= 3
    cam = CameraSim(scene, seed=0)
    lid = LidarSim(scene, table, seed=0)
    seen_cam = {n: int((cam.object_id == cam.names.index(n)).sum()) for n in front}
    seen_lidar = {n: int((lid.first.obj == lid.tracer.names.index(n)).sum()) for n in front}
    # A few thousand pixels (a 0.4 m face at 2.6 m is ≈140 px wide) and a hundred fires
    # (0.2° spacing) make an object usable for projection checks.
    both = [n for n in front if seen_cam[n] > 5000 and seen_lidar[n] > 100]
    assert both, (seen_cam, seen_lidar)
    # And none of them hides any of the pane from either sensor: the pane's share of fires
    # and of pixels is the same with them removed.
    import dataclasses

    bare = dataclasses.replace(scene, boxes=tuple(b for b in scene.boxes if b.name not in front))
    pane_bare = len(bare.boxes)  # panes follow the boxes in the tracer's object list
    hits = Tracer(bare).cast(np.zeros(3), lid.dirs)
    pane_lidar, pane_cam = lid.tracer.names.index("pane"), cam.names.index("pane")
    assert (hits.obj == pane_bare).sum() == (lid.first.obj == pane_lidar).sum()
    cam_bare = CameraSim(bare, seed=0)
    assert (cam_bare.object_id == pane_bare).sum() == (cam.object_id == pane_cam).sum()


@pytest.mark.parametrize(("text", "message"), [
    ('{"materials": {"x": 5}}', r"'materials' must be an object of objects"),
    ('{"materials": {"x": {"rho": [0.5, 0.5, "a"], "rho_905": 0.5}}}',
     r"materials\.x: 'rho' must be 3 finite numbers"),
    ('{"materials": {"x": {"rho": [0.5, 0.5, 1.5], "rho_905": 0.5}}}',
     r"materials\.x: 'rho' must be 3 reflectances in 0\.\.1"),
    ('{"boxes": [5]}', r"'boxes' must be a list of objects"),
    ('{"boxes": [{"material": "wood", "center_m": [0, 2, 0], "size_m": [1, 1, 1], '
     '"rotation_deg": "a"}]}', r"boxes\[0\]: 'rotation_deg' must be 3 finite numbers"),
    ('{"boxes": [{"material": "wood", "center_m": [0, 2, 0], "size_m": [1, 1, 1], '
     '"checker_m": -0.1, "checker_dark": "wood"}]}', r"boxes\[0\]: 'checker_m' must not be"),
    ('{"panes": [{"center_m": [0, 3, 0], "width_m": -1.2, "height_m": 1}]}',
     r"panes\[0\]: 'width_m' must be positive"),
    ('{"panes": [{"center_m": [0, 3, 0], "width_m": 1.2, "height_m": 1, "t_905": 2}]}',
     r"panes\[0\]: 't_905' must be in 0\.\.1"),
    ('{"panes": [{"center_m": [0, 3, 0], "width_m": 1.2, "height_m": 1, '
     '"t_cam": [0.9, 0, 0.1]}]}', r"panes\[0\]: 't_cam' must be 3 numbers in \(0, 1\]"),
    ('{"camera": [0, 0, 0]}', r"'camera' must be an object"),
])
def test_malformed_scene_files_are_refused_naming_the_field(tmp_path, text, message):
    # These once ended in AttributeError tracebacks, an unnamed float() error, or (a negative
    # pane width) a pane whose corners ran clockwise with its normal facing away.
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=r"bad\.json: " + message):
        load_scene(path)


def test_a_scene_file_with_no_boxes_is_refused_naming_the_file(tmp_path) -> None:
    """issue 10 item 3: ``{"name": "x"}`` was an IndexError traceback deep in the ray caster."""
    from app.cli import main

    path = tmp_path / "s.json"
    path.write_text('{"name": "x"}')
    with pytest.raises(ValueError, match=r"s\.json: 'boxes' is missing or empty"):
        load_scene(path)
    assert main(["sim", "render", "--scene", str(path), "--out", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()
