"""``polarfuse fuse`` and the sim's truth verbs, end to end on a cached render, as a user would."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from app.cli import main
from tests.fusion.fuse_sessions import fuse_session

__all__ = ["fuse_session"]


@pytest.fixture(scope="module")
def door(fuse_session, tmp_path_factory):
    """A copy of the glass-door session with its true calibration, fused once."""
    src = fuse_session("glass-door")
    s = tmp_path_factory.mktemp("door") / "session"
    shutil.copytree(src, s)
    assert main(["sim", "truth-calib", str(s), "--out", str(s / "calibration.json")]) == 0
    assert main(["fuse", str(s)]) == 0
    return s


@pytest.mark.slow
def test_fuse_writes_its_files_in_their_schemas(door):
    out = door / "fusion"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["fused.ply", "glass.json", "target.json", "metrics.json", "report.html"])
    g = json.loads((out / "glass.json").read_text())["glass"]
    assert np.asarray(g["corners_lidar"]).shape == (4, 3) and len(g["normal_lidar"]) == 3
    (t,) = json.loads((out / "target.json").read_text())["targets"]
    assert set(t) == {"range_m", "range_sigma_m", "range_interval_m", "case", "center_lidar",
                      "size_m", "width_interval_m"}
    assert t["case"] == "contact" and len(t["size_m"]) == 3 and t["width_interval_m"] is None
    from drivers.cloudio import read_cloud

    cloud = read_cloud(out / "fused.ply")
    for name in ("dop", "aop", "edge", "source", "visible", "point_index", "s0",
                 "edge_strength"):
        assert name in cloud.fields, name
    image = cloud.fields["source"] == 1
    assert image.sum() > 500 and np.all(cloud.fields["visible"][image] == 1)
    assert np.all(cloud.fields["point_index"][image] == -1)
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 12 and "<script" not in page


@pytest.mark.slow
def test_score_rates_the_fusion_against_the_truth(door, capsys):
    assert main(["sim", "score", str(door)]) == 0
    s = json.loads((door / "fusion" / "score.json").read_text())
    assert s["glass"]["normal_error_deg"] < 1.0 and s["glass"]["corner_error_max_m"] < 0.03
    (t,) = s["targets"]
    assert abs(t["range_error_pct"]) <= 2.0 and t["within_2_sigma"]
    assert "Against the simulator's truth" in (door / "fusion" / "report.html").read_text()
    assert "range" in capsys.readouterr().out


@pytest.mark.slow
def test_existing_outputs_are_refused_without_overwrite(door, capsys):
    before = (door / "fusion" / "target.json").stat().st_mtime_ns
    assert main(["fuse", str(door)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (door / "fusion" / "target.json").stat().st_mtime_ns == before


@pytest.mark.slow
@pytest.mark.parametrize("breakage, says", [
    ("no_lidar", "lidar.pcap"),
    ("no_exposure", "I090.tiff: missing exposure"),
    ("other_size", "made for 640 × 480"),
    ("no_calib", "no calibration file"),
])
def test_bad_input_exits_2_naming_it_and_writes_nothing(door, tmp_path, capsys, breakage, says):
    s = tmp_path / "s"
    shutil.copytree(door, s, ignore=shutil.ignore_patterns("fusion"))
    if breakage == "no_lidar":
        (s / "streams" / "lidar.pcap").write_bytes(b"")
    elif breakage == "no_exposure":
        (s / "capture" / "I090.tiff").unlink()
    elif breakage == "other_size":
        cal = json.loads((s / "calibration.json").read_text())
        cal["size"] = [640, 480]
        (s / "calibration.json").write_text(json.dumps(cal))
    else:
        (s / "calibration.json").unlink()
    assert main(["fuse", str(s)]) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (s / "fusion").exists()


@pytest.mark.slow
def test_a_room_without_glass_is_refused(fuse_session, tmp_path, capsys):
    s = tmp_path / "open"
    shutil.copytree(fuse_session("open-room", frames_per_angle=1), s)
    assert main(["sim", "truth-calib", str(s), "--out", str(s / "calibration.json")]) == 0
    assert main(["fuse", str(s)]) == 2
    assert "no pane" in capsys.readouterr().err
    assert not (s / "fusion").exists()


@pytest.mark.slow
def test_report_opens_in_headless_chromium_with_its_images(door, tmp_path):
    import subprocess
    import tempfile

    import cv2

    shot = tmp_path / "report.png"
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run(
            ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={profile}", "--hide-scrollbars", "--window-size=1280,2400",
             f"--screenshot={shot}", (door / "fusion" / "report.html").as_uri()],
            check=True, timeout=120, capture_output=True)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2400, 1280)
    # Loaded figures fill the page with colour maps; broken images leave it white with icons.
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    assert np.mean(img.min(axis=2) < 235) > 0.35
    assert np.mean(hsv[..., 1] > 120) > 0.08
