"""The session folder: write → read round trips, sha256, atomic and incremental writes, schema."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drivers.session import SCHEMA, SessionWriter, open_session, verify


def test_round_trip_lists_every_file_with_its_sha256(tmp_path, rng):
    img = rng.integers(0, 256, (12, 20), dtype=np.uint8)
    mean = rng.normal(20.0, 3.0, (12, 20)).astype(np.float32)
    xyz = rng.normal(0, 3, (50, 3)).astype(np.float32)
    inten = rng.integers(0, 256, 50).astype(np.uint8)
    with SessionWriter(tmp_path / "s") as w:
        w.write_image("streams/camera/000000.png", img)
        w.write_image("capture/I000.tiff", mean)
        w.write_ply("capture/cloud.ply", xyz, inten)
        w.write_json("truth.json", {"a": np.float64(1.5), "b": np.arange(3)})
        w.write_npz("truth.npz", depth=mean)
        w.append_jsonl("streams/polarizer.jsonl", {"t_ns": 1, "dir": "tx", "data": "HELLO\n"})
        w.update(frames_per_angle=4, angles_reached_deg={"0": 0.01})
    s = open_session(tmp_path / "s")
    assert s.manifest["schema"] == SCHEMA
    assert set(s.files) == {"streams/camera/000000.png", "capture/I000.tiff", "capture/cloud.ply",
                            "truth.json", "truth.npz", "streams/polarizer.jsonl"}
    assert verify(s) == []
    np.testing.assert_array_equal(s.read_image("streams/camera/000000.png"), img)
    back = s.read_image("capture/I000.tiff")
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, mean)
    cloud = s.read_ply("capture/cloud.ply")
    np.testing.assert_array_equal(cloud.xyz, xyz)
    assert cloud.intensity.dtype == np.float32  # one layout: the same as lidar export's
    np.testing.assert_array_equal(cloud.intensity, inten)
    assert s.read_json("truth.json") == {"a": 1.5, "b": [0, 1, 2]}
    np.testing.assert_array_equal(s.read_npz("truth.npz")["depth"], mean)
    assert s.manifest["frames_per_angle"] == 4
    # No temporary file is left behind by the atomic writes.
    assert not list((tmp_path / "s").rglob("*.tmp"))


def test_a_changed_file_is_reported(tmp_path):
    with SessionWriter(tmp_path / "s") as w:
        w.write_json("truth.json", {"x": 1})
    (tmp_path / "s" / "truth.json").write_text('{"x": 2}\n')
    assert verify(open_session(tmp_path / "s")) == ["truth.json: sha256 differs from the manifest"]


def test_session_readable_mid_capture_with_every_line_written(tmp_path):
    # A crash: the writer is never closed. Every line appended so far is on disk and listed.
    w = SessionWriter(tmp_path / "s")
    for i in range(5):
        w.append_line("streams/camera/index.csv", f"{i},{1000 + i}")
    s = open_session(tmp_path / "s")
    assert "streams/camera/index.csv" in s.files
    lines = s.path("streams/camera/index.csv").read_text().splitlines()
    assert lines == [f"{i},{1000 + i}" for i in range(5)]
    # Said as what it is, not as a changed file.
    assert verify(s) == ["streams/camera/index.csv: stream never closed, no sha256 recorded"]
    w.close()
    assert verify(open_session(tmp_path / "s")) == []


def test_other_schema_is_refused_naming_its_version(tmp_path):
    (tmp_path / "session.json").write_text(json.dumps({"schema": "polarfuse.session/0"}))
    with pytest.raises(ValueError, match=r"'polarfuse.session/0' is not supported"):
        open_session(tmp_path)
    (tmp_path / "session.json").write_text(json.dumps({"schema": "polarfuse.session/2"}))
    with pytest.raises(ValueError, match=r"session\.json: session schema 'polarfuse.session/2'"):
        open_session(tmp_path)


def test_existing_session_is_not_overwritten_silently(tmp_path):
    SessionWriter(tmp_path / "s").close()
    with pytest.raises(ValueError, match="a session already exists"):
        SessionWriter(tmp_path / "s")


def test_paths_outside_the_session_are_refused(tmp_path):
    with SessionWriter(tmp_path / "s") as w, pytest.raises(ValueError, match="inside the session"):
        w.write_bytes("../escape.txt", b"x")


def test_overwrite_does_not_append_to_the_old_sessions_streams(tmp_path):
    # A second render with --overwrite once appended its index rows to the first one's (two
    # headers, stale rows) and left the first one's extra frames on disk, unlisted.
    with SessionWriter(tmp_path / "s") as w:
        w.append_line("streams/camera/index.csv", "seq,file")
        for i in range(3):
            w.write_image(f"streams/camera/{i:06d}.png", np.zeros((2, 2), np.uint8))
            w.append_line("streams/camera/index.csv", f"{i},{i:06d}.png")
    with SessionWriter(tmp_path / "s", overwrite=True) as w:
        w.append_line("streams/camera/index.csv", "seq,file")
        w.write_image("streams/camera/000000.png", np.ones((2, 2), np.uint8))
        w.append_line("streams/camera/index.csv", "0,000000.png")
    s = open_session(tmp_path / "s")
    assert s.path("streams/camera/index.csv").read_text().splitlines() == ["seq,file",
                                                                           "0,000000.png"]
    assert sorted(p.name for p in s.path("streams/camera").glob("*.png")) == ["000000.png"]
    assert verify(s) == []


def test_overwrite_refuses_a_folder_whose_manifest_is_not_one(tmp_path):
    (tmp_path / "session.json").write_text("[1, 2]")
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(ValueError, match=r"session\.json: not a session manifest"):
        SessionWriter(tmp_path, overwrite=True)
    assert (tmp_path / "keep.txt").exists()


def test_session_cloud_reads_through_open3d_tensor_reader_with_its_intensity(tmp_path) -> None:
    """issue 10 item 18: the session's cloud.ply is the project's one layout, float intensity."""
    import open3d as o3d

    xyz = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], np.float32)
    with SessionWriter(tmp_path / "s") as w:
        w.write_ply("capture/cloud.ply", xyz, np.array([7, 250], np.uint8))
    pcd = o3d.t.io.read_point_cloud(str(tmp_path / "s" / "capture" / "cloud.ply"))
    np.testing.assert_array_equal(pcd.point.positions.numpy(), xyz)
    np.testing.assert_array_equal(pcd.point.intensity.numpy().ravel(), [7.0, 250.0])
