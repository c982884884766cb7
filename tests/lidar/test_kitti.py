"""KITTI-style ``.bin`` frames, and one file per frame, from a recording and from a session."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from drivers.cloudio import read_cloud, read_kitti_bin
from drivers.ml30s import PcapSource, load_calibration

from .conftest import Capture


def _frames(capture: Capture) -> list:
    return list(PcapSource(capture.pcap, cal=load_calibration(capture.cal)))


def _check_bins(folder: Path, ref: list, ids: range) -> None:
    assert sorted(p.name for p in folder.iterdir()) == [f"{k:06d}.bin" for k in ids]
    for k in ids:
        f = ref[k]
        flat = np.fromfile(folder / f"{k:06d}.bin", dtype="<f4").reshape(-1, 4)  # as KITTI reads
        back = read_kitti_bin(folder / f"{k:06d}.bin")
        keep = f.valid
        np.testing.assert_array_equal(flat[:, :3], f.xyz[keep])
        np.testing.assert_array_equal(back.xyz, f.xyz[keep])
        # Reflectance on KITTI's 0–1 scale, the byte recovered exactly.
        assert flat[:, 3].min() >= 0 and flat[:, 3].max() <= 1
        byte = np.rint(flat[:, 3] * 255).astype(np.uint8)
        np.testing.assert_array_equal(byte, f.reflectivity[keep])


def test_export_per_frame_kitti_bins_hold_the_drivers_values(a1: Capture, tmp_path, capsys):
    out = tmp_path / "velodyne"
    argv = ["lidar", "export", str(a1.pcap), "--cal", str(a1.cal), "--frames", "3:6",
            "--per-frame", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    ref = _frames(a1)
    _check_bins(out, ref, range(3, 6))
    assert main(argv) == 2  # the frames are there: not replaced silently
    assert "--overwrite" in capsys.readouterr().err
    assert main([*argv, "--overwrite"]) == 0


@pytest.mark.parametrize("fmt", ["ply", "pcd"])
def test_export_per_frame_clouds(a1: Capture, tmp_path, fmt) -> None:
    out = tmp_path / "frames"
    argv = ["lidar", "export", str(a1.pcap), "--cal", str(a1.cal), "--frames", "8:",
            "--per-frame", "--format", fmt, "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    ref = _frames(a1)
    for k in (8, 9):
        got = read_cloud(out / f"{k:06d}.{fmt}")
        keep = ref[k].valid
        np.testing.assert_array_equal(got.xyz, ref[k].xyz[keep])
        np.testing.assert_array_equal(got.fields["point_index"], ref[k].point_index[keep])
        assert (got.fields["frame"] == k).all()


def test_a_sessions_lidar_exports_with_its_own_table(a1: Capture, tmp_path, capsys) -> None:
    from drivers.session import SessionWriter

    session = tmp_path / "session"
    with SessionWriter(session) as w:
        w.write_bytes("streams/lidar.pcap", a1.pcap.read_bytes())
        w.write_bytes("streams/lidar.cal", a1.cal.read_bytes())
    out = tmp_path / "velodyne"
    assert main(["lidar", "export", str(session), "--per-frame", "--out", str(out)]) == 0
    _check_bins(out, _frames(a1), range(10))
    capsys.readouterr()
    assert main(["lidar", "info", str(session), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["complete_frames"] == 10


def test_bin_without_per_frame_and_pcap_without_cal_are_refused(a1: Capture, tmp_path, capsys):
    out = str(tmp_path / "x.bin")
    assert main(["lidar", "export", str(a1.pcap), "--cal", str(a1.cal), "--out", out]) == 2
    assert "--per-frame" in capsys.readouterr().err
    assert main(["lidar", "export", str(a1.pcap), "--out", str(tmp_path / "x.npz")]) == 2
    assert "--cal" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
