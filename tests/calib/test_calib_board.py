"""Pairs from rendered board sessions and the calibration scored leave-one-pose-out, against
the simulator's truth; a session whose board is not found is named with its sensor."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def _camera(session):
    from fusion.camera import camera_from_dict

    # K.json as `polarfuse camera intrinsics` gives it; here the simulator's own.
    return camera_from_dict(json.loads((session / "truth.json").read_text())["intrinsics"])


def test_three_poses_calibrate_within_the_targets_held_out(board_sessions):
    from app.calib_board import calibrate_boards
    from fusion.calibration import rotation_angle_deg

    sessions = board_sessions([0, 1, 2])
    run = calibrate_boards(sessions, camera=_camera(sessions[0]))
    held = run.run.heldout
    assert held is not None and held.n == len(run.group) == 3 * 59
    assert held.matching_rate >= 0.98
    assert held.e_avg_mm <= 5.0 and held.e_max_mm <= 15.0
    truth = json.loads((sessions[0] / "truth.json").read_text())["extrinsics"]
    cal = run.run.calibration
    # Three poses only (make test's budget): 0.023°, 2.0 mm on seed 0 (0.077°, 2.5 mm the
    # worst of seeds 0–2); the 0.1°/1 cm target is for ten poses, over seeds in make bench.
    assert rotation_angle_deg(cal.R, np.asarray(truth["R"])) < 0.15
    assert np.linalg.norm(cal.t - np.asarray(truth["t"])) < 0.005
    doc = run.record()
    assert doc["metrics"]["heldout"]["folds"] == 3
    assert [p["pairs"] for p in doc["board"]["poses"]] == [59, 59, 59]


def test_a_pose_without_the_board_in_the_image_is_named_and_left_out(board_sessions, tmp_path,
                                                                     caplog):
    import cv2

    from app.calib_board import calibrate_boards

    sessions = board_sessions([0, 1, 2])
    blank = tmp_path / "blank"
    shutil.copytree(sessions[0], blank)
    for a in (0, 45, 90, 135):  # the camera saw a flat grey field
        path = blank / "capture" / f"I{a:03d}.tiff"
        cv2.imwrite(str(path), np.full_like(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), 40))
    run = calibrate_boards([*sessions, blank], camera=_camera(sessions[0]))
    assert [m.session for m in run.missed] == [str(blank)]
    assert run.missed[0].sensor == "camera"
    assert f"{blank}: board not found in the camera" in caplog.text
    with pytest.raises(ValueError, match=rf"1 of 2 sessions.*{blank}: not in the camera"):
        calibrate_boards([sessions[0], blank], camera=_camera(sessions[0]))
