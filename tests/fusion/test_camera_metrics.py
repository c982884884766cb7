"""Camera model against OpenCV and the real OpenCV chessboard set; metrics on hand-made cases."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.io_calib import read_camera_json
from fusion.camera import (
    Camera,
    backproject,
    calibrate_chessboard,
    project,
    undistort_points,
)
from fusion.metrics import errors_mm, match_metrics, reprojection_errors

CAM = Camera(
    K=np.array([[640.0, 0.0, 330.0], [0.0, 610.0, 250.0], [0.0, 0.0, 1.0]]),
    dist=np.array([-0.26, 0.08, 0.0015, -0.0008, -0.01]),
    size=(640, 480),
)


def _points(rng: np.random.Generator, n: int = 500) -> np.ndarray:
    z = rng.uniform(1.0, 10.0, n)
    xy = rng.uniform(-0.45, 0.45, (n, 2)) * z[:, None]
    return np.column_stack([xy, z])


def test_project_matches_opencv(rng):
    import cv2

    p = _points(rng)
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), CAM.K, CAM.dist)
    # Same polynomial in float64: agreement to rounding.
    np.testing.assert_allclose(project(p, CAM), ref.reshape(-1, 2), atol=1e-9)


def test_points_behind_the_camera_do_not_project():
    uv = project(np.array([[0.0, 0.0, -1.0], [0.1, 0.0, 2.0]]), CAM)
    assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()


def test_backproject_is_the_inverse_of_project(rng):
    p = _points(rng)
    uv = project(p, CAM)
    rays = backproject(uv, CAM)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    # The iterative undistortion stops at 1e-10 in normalised units: ≤ 1e-6 px after projecting.
    np.testing.assert_allclose(project(rays * 3.7, CAM), uv, atol=1e-6)
    np.testing.assert_allclose(rays, p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-8)


def test_undistort_points_equals_projection_without_distortion(rng):
    p = _points(rng)
    ideal = project(p, Camera(K=CAM.K))
    np.testing.assert_allclose(undistort_points(project(p, CAM), CAM), ideal, atol=1e-6)


def test_camera_json_round_trip_and_errors(tmp_path: Path):
    path = tmp_path / "K.json"
    path.write_text(json.dumps(CAM.to_dict()))
    cam = read_camera_json(path)
    np.testing.assert_array_equal(cam.K, CAM.K)
    np.testing.assert_array_equal(cam.dist, CAM.dist)
    assert cam.size == (640, 480)
    path.write_text('{"K": [[1, 0], [0, 1]]}')
    with pytest.raises(ValueError, match=r"K\.json.*3x3"):
        read_camera_json(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match=r"K\.json: line 1"):
        read_camera_json(path)
    with pytest.raises(FileNotFoundError, match=r"nope\.json"):
        read_camera_json(tmp_path / "nope.json")


def test_chessboard_intrinsics_match_opencvs_reference(shared_data: Path):
    from app.io_images import read_gray

    folder = shared_data / "opencv-calib-left14"
    images = [read_gray(p) for p in sorted(folder.glob("left*.jpg"))]
    assert len(images) == 13
    result = calibrate_chessboard(images, pattern=(9, 6), square_m=0.025, fix_aspect_ratio=True)
    assert result.used == list(range(13))
    k = result.camera.K
    # OpenCV's published left_intrinsics.yml: fx = fy = 535.9157, cx = 342.2832, cy = 235.5708,
    # RMS 0.3926. Corner refinement differs between OpenCV releases by a few tenths of a pixel
    # (SOURCE.md measured fx 536.10 with 5.1.0): 1 px on f (0.2 %) and 1.5 px on the centre.
    assert k[0, 0] == pytest.approx(535.9157, abs=1.0)
    assert k[1, 1] == pytest.approx(k[0, 0], abs=1e-6)
    assert k[0, 2] == pytest.approx(342.2832, abs=1.5)
    assert k[1, 2] == pytest.approx(235.5708, abs=1.5)
    assert result.camera.dist[0] == pytest.approx(-0.26637, abs=0.01)
    assert result.rms_px < 0.45
    assert result.per_view_rms_px.shape == (13,)


def test_chessboard_needs_three_views():
    blank = np.zeros((48, 64), np.uint8)
    with pytest.raises(ValueError, match="found in 0 images"):
        calibrate_chessboard([blank, blank, blank])


def test_matching_rate_counts_errors_at_tau_as_correct():
    r = np.array([0.0, 1.0, 3.0, 3.0001, 5.0])
    e = np.array([0.0, 10.0, 30.0, 30.0, 50.0])
    m = match_metrics(r, e, tau_px=3.0)
    assert m.matching_rate == pytest.approx(3 / 5)
    assert m.tau_px == 3.0
    assert m.e_avg_px == pytest.approx(r.mean())
    assert m.e_max_px == 5.0 and m.e_max_mm == 50.0 and m.e_avg_mm == pytest.approx(24.0)


def test_unprojectable_pairs_count_as_incorrect():
    m = match_metrics(np.array([1.0, np.nan]), np.array([5.0, np.nan]))
    assert m.matching_rate == 0.5 and m.n_unprojected == 1 and m.e_max_px == 1.0


def test_metric_error_is_pixel_error_scaled_at_the_points_depth():
    cam = Camera(K=np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]))
    point = np.array([[0.0, 0.0, 5.0]])
    labelled = np.array([[321.0, 240.0]])  # one pixel right of where the point projects
    # At 5 m one pixel of a 500 px focal length spans 5/500 m = 10 mm.
    assert errors_mm(labelled, point, cam)[0] == pytest.approx(10.0, rel=1e-9)
    assert reprojection_errors(labelled, project(point, cam))[0] == pytest.approx(1.0)
    assert np.isnan(errors_mm(labelled, np.array([[0.0, 0.0, -5.0]]), cam)[0])


def test_tau_must_be_positive():
    with pytest.raises(ValueError, match="tau_px"):
        match_metrics(np.ones(3), np.ones(3), tau_px=0)


def test_undistort_image_moves_content_to_the_ideal_pixels():
    from fusion.camera import undistort_image

    w, h = CAM.size or (640, 480)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    # Each distorted pixel holds the column it would have without distortion; undistorting
    # the image must then leave every pixel holding its own column.
    ideal = undistort_points(np.column_stack([uu.ravel(), vv.ravel()]), CAM)
    image = ideal[:, 0].reshape(h, w).astype(np.float32)
    out = undistort_image(image, CAM)
    inner = (slice(60, h - 60), slice(80, w - 80))  # away from where the map leaves the frame
    # Bilinear sampling of a smooth field, and OpenCV's fixed-point map (1/32 px): 0.05 px.
    np.testing.assert_allclose(out[inner], uu[inner], atol=0.05)


def test_transposed_k_in_k_json_is_refused_not_used_wrong(tmp_path: Path):
    path = tmp_path / "K.json"
    path.write_text(json.dumps({"K": CAM.K.T.tolist(), "dist": [0, 0, 0, 0, 0]}))
    with pytest.raises(ValueError, match=r"K\.json: K must be \[\[fx, s, cx\].*transposed"):
        read_camera_json(path)
    scaled = (2.0 * CAM.K).tolist()  # a homogeneous multiple is not a K either
    path.write_text(json.dumps({"K": scaled}))
    with pytest.raises(ValueError, match=r"K\.json: K must be"):
        read_camera_json(path)
