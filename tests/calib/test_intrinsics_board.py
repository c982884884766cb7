"""``polarfuse camera intrinsics --board SESSION…``: the bench camera's K.json from the board
captures, against the simulator's true intrinsics, and the inputs a stranger gives it."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from app.cli import main

pytestmark = pytest.mark.slow


def _blank(session, root):
    """A copy of ``session`` whose camera saw a flat grey field."""
    import cv2

    blank = root / "blank"
    shutil.copytree(session, blank)
    for a in (0, 45, 90, 135):
        path = blank / "capture" / f"I{a:03d}.tiff"
        cv2.imwrite(str(path), np.full_like(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), 40))
    return blank


def test_k_json_from_three_board_sessions_is_the_sims_camera(board_sessions, tmp_path):
    sessions = board_sessions([0, 1, 2])
    out = tmp_path / "K.json"
    assert main(["camera", "intrinsics", "--board", *map(str, sessions), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    truth = json.loads((sessions[0] / "truth.json").read_text())["intrinsics"]
    k, k_true = np.asarray(doc["K"]), np.asarray(truth["K"])
    # Three poses (make test's budget) measured fx −5.4, fy −4.0, cx +0.6, cy −3.4 px, k1
    # +0.03 on seed 0; ten poses hold fx, fy within 1 % and cx, cy within 5 px over five
    # seeds (make bench). Bounds for three: 1.5 % and 10 px.
    assert abs(k[0, 0] - k_true[0, 0]) < 0.015 * k_true[0, 0]
    assert abs(k[1, 1] - k_true[1, 1]) < 0.015 * k_true[1, 1]
    assert abs(k[0, 2] - k_true[0, 2]) < 10 and abs(k[1, 2] - k_true[1, 2]) < 10
    assert abs(doc["dist"][0] - truth["dist"][0]) < 0.06
    assert doc["dist"][4] == 0.0  # k3 held
    assert doc["size"] == truth["size"]
    # The checker's corners sit within 0.25 px of truth (make bench): the fit's RMS says so.
    assert doc["rms_px"] < 0.4
    assert len(doc["per_view_rms_px"]) == 3 and doc["views"] == [str(s) for s in sessions]
    assert doc["quality"]["grade"] in ("good", "poor") and "focal_std_px" in doc["quality"]
    # The K.json is what calibrate --K reads.
    from app.io_calib import read_camera_json

    assert read_camera_json(out).K[0, 0] == pytest.approx(k[0, 0])


def test_a_session_without_the_board_is_named_and_too_few_is_exit_2(board_sessions, tmp_path,
                                                                    caplog, capsys):
    sessions = board_sessions([0, 1, 2])
    blank = _blank(sessions[0], tmp_path)
    out = tmp_path / "K.json"
    assert main(["camera", "intrinsics", "--board", *map(str, sessions), str(blank),
                 "--out", str(out)]) == 0
    assert f"{blank}: board not found in the camera" in caplog.text
    assert str(blank) not in json.loads(out.read_text())["views"]
    capsys.readouterr()
    out2 = tmp_path / "K2.json"
    assert main(["camera", "intrinsics", "--board", str(sessions[0]), str(sessions[1]),
                 str(blank), "--out", str(out2)]) == 2
    err = capsys.readouterr().err
    assert "found in 2 of 3 sessions, need 3" in err and str(blank) in err
    assert not out2.exists()


def test_bad_board_arguments_exit_2_naming_them(board_sessions, tmp_path, capsys):
    session = str(board_sessions([0])[0])
    out = str(tmp_path / "K.json")
    not_a_session = tmp_path / "empty"
    not_a_session.mkdir()
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    cases = [
        (["--board", str(a_file)], f"{a_file}: not a session folder"),
        (["--board", str(not_a_session)], str(not_a_session)),
        (["view.png", "--board", session], "not both"),
        ([], "give chessboard images, or --board"),
    ]
    for args, named in cases:
        assert main(["camera", "intrinsics", *args, "--out", out]) == 2, args
        err = capsys.readouterr().err
        assert named in err and "Traceback" not in err, (args, err)
    assert main(["camera", "intrinsics", "--board", session, "--out", str(tmp_path)]) == 2
    assert "Traceback" not in capsys.readouterr().err
