"""Inputs a stranger gives the calibration commands that they refuse before any work, each
with exit 2 and one line naming the argument or file (no renders needed)."""

from __future__ import annotations

import pytest

from app.cli import main


@pytest.fixture()
def folders(tmp_path):
    a, b = tmp_path / "pose-a", tmp_path / "pose-b"
    a.mkdir()
    b.mkdir()
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("u,v,x,y,z\n")
    return tmp_path, a, b, pairs


def _refused(capsys, args, named):
    assert main(args) == 2, args
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err, (args, err)
    assert len(err.strip().splitlines()) == 1, err


def test_one_input_at_a_time_and_each_pose_once(folders, capsys):
    tmp, a, b, pairs = folders
    out = str(tmp / "cal.json")
    _refused(capsys, ["calibrate", str(pairs), "--board", str(a), "--out", out],
             "PAIRS.csv and --board: give one of them")
    _refused(capsys, ["calibrate", "--board", str(a), "--table4", str(b), "--out", out],
             "--board and --table4: give one of them")
    _refused(capsys, ["calibrate", "--board", str(a), str(b), f"{a}/", "--out", out],
             f"{a}: given twice")
    _refused(capsys, ["calibrate", "--table4", str(a), str(a)], "given twice")
    _refused(capsys, ["camera", "intrinsics", "--board", str(a), str(b), str(a), "--out", out],
             "given twice")
    assert not (tmp / "cal.json").exists()


def test_a_folder_where_a_file_is_read_is_named_as_a_folder(folders, capsys):
    tmp, a, _, _ = folders
    _refused(capsys, ["calibrate", str(a), "--out", str(tmp / "cal.json")],
             f"{a}: is a folder, not a CSV file")
    _refused(capsys, ["export", str(a), "--format", "kitti", "--out", str(tmp / "k.txt")],
             f"{a}: is a folder, not a JSON file")
    _refused(capsys, ["export", str(tmp / "none.json"), "--format", "ros", "--out",
                      str(tmp / "r.yaml")], "none.json: no such file")
