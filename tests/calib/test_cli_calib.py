"""The calibration room's commands as a stranger runs them: panorama, export, --board."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main

pytestmark = pytest.mark.slow


def test_panorama_map_names_the_pixel_of_every_slot(board_sessions, tmp_path):
    import cv2

    session = board_sessions([0])[0]
    out = tmp_path / "pano.png"
    assert main(["lidar", "panorama", str(session), "--out", str(out)]) == 0
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    table = np.loadtxt(out.with_suffix(".slots.csv"), delimiter=",", skiprows=1)
    slot, u, v, az, el, refl = table.T
    assert len(slot) == 51200
    # Where one slot alone lands on a pixel, the pixel holds its reflectivity.
    key = v.astype(int) * img.shape[1] + u.astype(int)
    uniq, counts = np.unique(key, return_counts=True)
    alone = np.isin(key, uniq[counts == 1])
    assert alone.sum() > 20000
    np.testing.assert_array_equal(img[v[alone].astype(int), u[alone].astype(int)],
                                  np.clip(np.round(refl[alone]), 0, 255))
    # Left is −70°, top the highest beam.
    assert az[u == 0].min() == pytest.approx(az.min()) and el[v == 0].max() == el.max()
    assert main(["lidar", "panorama", str(session), "--out", str(out)]) == 2  # exists


def _true_k_json(session: Path, tmp_path: Path) -> Path:
    """The sim's true intrinsics of ``session`` as a K.json (the bench camera known)."""
    k_json = tmp_path / "K.json"
    k_json.write_text(json.dumps(json.loads((session / "truth.json").read_text())["intrinsics"]))
    return k_json


def test_board_calibrate_then_export(board_sessions, tmp_path, capsys):
    from fusion.exports import kitti_project, parse_kitti_calib

    sessions = board_sessions([0, 1, 2])
    k_json = _true_k_json(sessions[0], tmp_path)
    calib = tmp_path / "calib.json"
    args = ["calibrate", "--board", *map(str, sessions), "--K", str(k_json), "--out", str(calib)]
    assert main(args) == 0
    doc = json.loads(calib.read_text())
    assert doc["metrics"]["heldout"]["scheme"] == "leave-one-pose-out"
    assert calib.with_suffix(".png").is_file()
    assert main(args) == 2  # an existing output is refused
    assert main(["calibrate", "--board", str(sessions[0]), "--out", str(tmp_path / "x.json")]) == 2
    assert "need 3" in capsys.readouterr().err
    kitti = tmp_path / "calib.txt"
    assert main(["export", str(calib), "--format", "kitti", "--out", str(kitti)]) == 0
    mats = parse_kitti_calib(kitti.read_text())
    x = np.array([[0.1, 2.0, 0.2]])
    r, t, k = np.asarray(doc["R"]), np.asarray(doc["t"]), np.asarray(doc["K"])
    p = k @ (r @ x[0] + t)
    np.testing.assert_allclose(kitti_project(mats, x)[0], p[:2] / p[2], atol=1e-6)
    assert main(["export", str(tmp_path / "none.json"), "--format", "ros", "--out",
                 str(tmp_path / "r.yaml")]) == 2


def test_table4_prints_a_row_per_method_beside_the_paper(board_sessions, tmp_path, capsys):
    sessions = board_sessions([0, 1, 2])
    k_json = _true_k_json(sessions[0], tmp_path)
    out = tmp_path / "table4.json"
    assert main(["calibrate", "--table4", *map(str, sessions), "--K", str(k_json),
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for name, paper in (("original", "52.14%"), ("icp", "60.37%"), ("paper-polar", "74.82%"),
                        ("ours", "—")):
        line = next(ln for ln in text.splitlines() if ln.startswith(name + " "))
        assert line.split("|")[-1].strip().startswith(paper)
    rows = {r["method"]: r for r in json.loads(out.read_text())["rows"]}
    assert rows["ours"]["heldout"]["matching_rate"] >= 0.98
    # The plain least squares (no K, every pair) is the worst of them on held-out poses.
    assert rows["original"]["heldout"]["e_avg_px"] > rows["ours"]["heldout"]["e_avg_px"]
    assert out.with_suffix(".png").is_file()


def test_board_calibrate_without_k_records_the_size_and_exports(board_sessions, tmp_path):
    from fusion.exports import parse_kitti_calib

    sessions = board_sessions([0, 1, 2])
    truth = json.loads((sessions[0] / "truth.json").read_text())
    calib = tmp_path / "calib.json"
    assert main(["calibrate", "--board", *map(str, sessions), "--out", str(calib)]) == 0
    # The sessions' S0 gives the image size; the simulator's K.json holds the true one.
    assert json.loads(calib.read_text())["size"] == truth["intrinsics"]["size"]
    for fmt in ("kitti", "ros", "koide3"):
        assert main(["export", str(calib), "--format", fmt, "--out",
                     str(tmp_path / f"out.{fmt}")]) == 0
    assert "P2" in parse_kitti_calib((tmp_path / "out.kitti").read_text())
