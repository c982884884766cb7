"""Exports read back through the other tools' own formulas."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusion.calibration import read_calibration
from fusion.exports import (
    export_text,
    kitti_calib_text,
    kitti_project,
    kitti_to_calibration,
    koide3_doc,
    parse_kitti_calib,
    ros_yaml_text,
    t_lidar_camera,
)


@pytest.mark.parametrize("frame", ["000000", "000001"])
def test_kitti_export_reprojects_the_factory_projection(shared_data, frame):
    root = shared_data / "kitti-object-3frames"
    factory = parse_kitti_calib((root / "calib" / f"{frame}.txt").read_text())
    pts = np.fromfile(root / "velodyne" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    uv_factory = kitti_project(factory, pts)
    seen = np.isfinite(uv_factory).all(axis=1)
    seen &= (uv_factory[:, 0] >= 0) & (uv_factory[:, 0] < 1242) & (uv_factory[:, 1] >= 0)
    seen &= uv_factory[:, 1] < 375
    assert seen.sum() > 15000
    calib = read_calibration(kitti_to_calibration(factory, (1242, 375)))
    ours = parse_kitti_calib(kitti_calib_text(calib), source="export")
    uv = kitti_project(ours, pts[seen])
    err = np.linalg.norm(uv - uv_factory[seen], axis=1)
    assert err.max() < 0.01, err.max()
    # And the calibration itself projects there (our pinhole, no distortion).
    np.testing.assert_allclose(calib.project(pts[seen]), uv_factory[seen], atol=0.01)


def _calib():
    a = np.radians(7.0)
    r = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    r = r @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # LiDAR (Y forward) → camera
    return read_calibration({"K": [[885.0, 0, 360], [0, 964, 288], [0, 0, 1]],
                             "dist": [-0.2, 0.05, 0.001, -0.002, 0.0], "R": r.tolist(),
                             "t": [-0.03, 0.12, -0.05], "size": [720, 576]})


def test_t_lidar_camera_and_its_quaternion_invert_the_extrinsics():
    cal = _calib()
    x = np.array([[0.3, 2.0, 0.1], [-1.0, 5.0, -0.5]])
    cam = cal.to_camera_frame(x)
    back = (t_lidar_camera(cal) @ np.column_stack([cam, np.ones(2)]).T).T[:, :3]
    np.testing.assert_allclose(back, x, atol=1e-12)
    pose = koide3_doc(cal)["results"]["T_lidar_camera"]
    qx, qy, qz, qw = pose[3:]
    rq = np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                   [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                   [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]])
    np.testing.assert_allclose(rq, cal.R.T, atol=1e-12)
    np.testing.assert_allclose(pose[:3], -cal.R.T @ cal.t, atol=1e-12)


def _yaml(text: str) -> dict:
    """The block-mapping YAML subset camera_info files use (PyYAML is not a dependency):
    nested mappings by two-space indent, scalars, and [a, b, …] lists of numbers."""
    root: dict = {}
    stack = [(-1, root)]
    for line in text.splitlines():
        indent = len(line) - len(line.lstrip())
        key, _, value = line.strip().partition(":")
        while stack[-1][0] >= indent:
            stack.pop()
        node = stack[-1][1]
        value = value.strip()
        if not value:
            node[key] = {}
            stack.append((indent, node[key]))
        elif value.startswith("["):
            node[key] = [float(v) for v in value.strip("[]").split(",")]
        else:
            try:
                node[key] = int(value)
            except ValueError:
                node[key] = value
    return root


def test_ros_yaml_and_koide3_json_carry_the_intrinsics():
    cal = _calib()
    doc = _yaml(ros_yaml_text(cal))
    assert (doc["image_width"], doc["image_height"]) == (720, 576)
    np.testing.assert_allclose(np.reshape(doc["camera_matrix"]["data"], (3, 3)), cal.K)
    np.testing.assert_allclose(doc["distortion_coefficients"]["data"], cal.dist)
    assert doc["distortion_model"] == "plumb_bob"
    np.testing.assert_allclose(np.reshape(doc["T_lidar_camera"]["matrix"]["data"], (4, 4)),
                               t_lidar_camera(cal), atol=1e-11)
    k3 = json.loads(export_text(cal, "koide3"))
    assert k3["camera"]["intrinsics"] == [885.0, 964.0, 360.0, 288.0]
    with pytest.raises(ValueError, match="--format"):
        export_text(cal, "matlab")


def test_a_malformed_kitti_file_names_the_line():
    with pytest.raises(ValueError, match="line 2: P2 has 3 numbers"):
        parse_kitti_calib("P0: 1 2 3 4 5 6 7 8 9 10 11 12\nP2: 1 2 3\n")
    with pytest.raises(ValueError, match="no R0_rect"):
        parse_kitti_calib("P2: 1 2 3 4 5 6 7 8 9 10 11 12\n")
