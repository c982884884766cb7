"""Defects a new user met in ``polar``, ``calibrate`` and ``camera intrinsics``: unbounded sizes,
degenerate and mirrored inputs, a full disk, existing outputs, messages naming no argument."""

from __future__ import annotations

import errno
import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.io_calib import write_pairs_csv
from fusion.pairs import Pairs
from tests.fusion.test_cli_fusion import _calib_inputs, _polarized_images, _write


def _run(args: list[str]) -> int:
    try:
        return main(args)
    except SystemExit as exc:
        return int(exc.code or 0)


@pytest.fixture
def polar_files(tmp_path: Path, rng) -> list[str]:
    return [_write(tmp_path / f"i{i}.png", im) for i, im in enumerate(_polarized_images(rng))]


@pytest.mark.parametrize(("options", "option"), [
    (["--filter", "gaussian", "--sigma-px", "10000"], "--sigma-px 10000"),
    (["--filter", "gaussian", "--sigma-px", "1000"], "--sigma-px 1000"),
    (["--filter", "guided", "--radius-px", "1000000000"], "--radius-px 1e+09"),
    (["--filter", "gaussian", "--sigma-px", "inf"], "--sigma-px must be finite"),
])
def test_filter_sizes_beyond_the_image_are_refused_at_once(polar_files, tmp_path: Path, capsys,
                                                          options, option):
    t0 = time.perf_counter()
    assert _run(["polar", *polar_files, *options, "--out", str(tmp_path / "o")]) == 2
    # Before: a segfault, a minute of smoothing, or 19 GB resident.
    assert time.perf_counter() - t0 < 2.0
    err = capsys.readouterr().err.strip()
    assert option in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o" / "S0.npy").exists()


def test_filter_radius_of_half_the_image_still_runs(polar_files, tmp_path: Path):
    # The 50 × 40 images: half the shorter side is 20 px, ⌈4σ⌉ = 20 at σ = 5.
    assert _run(["polar", *polar_files, "--filter", "gaussian", "--sigma-px", "5",
                 "--out", str(tmp_path / "o")]) == 0


def test_disk_full_leaves_no_half_written_array(polar_files, tmp_path: Path, capsys, monkeypatch):
    real_save = np.save

    def save_then_fill_the_disk(file, arr, *args, **kwargs):
        if isinstance(file, str | os.PathLike):
            file = open(file, "wb")  # noqa: SIM115 — as np.save opens a path itself
        file.write(b"\x93NUMPY")
        file.flush()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(np, "save", save_then_fill_the_disk)
    out = tmp_path / "o"
    assert _run(["polar", *polar_files, "--out", str(out)]) == 2
    monkeypatch.setattr(np, "save", real_save)
    err = capsys.readouterr().err.strip()
    assert f"{out / 'S0.npy'}: cannot write: No space left on device" in err, err
    assert len(err.splitlines()) == 1
    # Nothing under a final name, no temporary left beside it.
    assert list(out.iterdir()) == []


@pytest.mark.slow
def test_existing_outputs_are_refused_unless_overwrite(polar_files, tmp_path: Path, rng,
                                                       capsys):
    out = tmp_path / "o"
    assert _run(["polar", *polar_files, "--out", str(out)]) == 0
    before = (out / "S0.npy").read_bytes()
    capsys.readouterr()
    assert _run(["polar", *polar_files, "--black-level", "5", "--out", str(out)]) == 2
    assert "S0.npy: already exists (pass --overwrite" in capsys.readouterr().err
    assert (out / "S0.npy").read_bytes() == before
    assert _run(["polar", *polar_files, "--black-level", "5", "--out", str(out),
                 "--overwrite"]) == 0
    assert (out / "S0.npy").read_bytes() != before

    _, csv, _ = _calib_inputs(tmp_path, rng, n=30)
    calib = tmp_path / "CALIB.json"
    calib.write_text("keep")
    for args in (["calibrate", str(csv)], ["camera", "intrinsics", *polar_files]):
        capsys.readouterr()
        assert _run([*args, "--out", str(calib)]) == 2
        assert "CALIB.json: already exists" in capsys.readouterr().err
        assert calib.read_text() == "keep"
    assert _run(["calibrate", str(csv), "--out", str(calib), "--overwrite"]) == 0
    assert "K" in json.loads(calib.read_text())


def test_messages_name_the_argument_and_count_in_the_singular(polar_files, tmp_path: Path, rng,
                                                              capsys):
    _, csv, _ = _calib_inputs(tmp_path, rng, n=30)
    assert _run(["calibrate", str(csv), "--seed", "-1", "--out", str(tmp_path / "c.json")]) == 2
    assert "argument --seed: must be in 0..4294967295, got '-1'" in capsys.readouterr().err
    assert _run(["polar", polar_files[0], "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--angles: 1 image given" in err, err
    assert _run(["polar", polar_files[0], "--angles", "0", "45", "--out",
                 str(tmp_path / "o")]) == 2
    assert "--angles: 2 angles for 1 image" in capsys.readouterr().err


def test_mirrored_pairs_are_reported_poor(tmp_path: Path, capsys, caplog):
    # Seed 1's flipped set is one PnP still fits (on 6 % of the pairs); others are refused.
    scene, _, kjson = _calib_inputs(tmp_path, np.random.default_rng(1), n=100)
    p = scene.pairs
    mirrored = p.xyz_m * np.array([1.0, 1.0, -1.0])  # the LiDAR's Z axis flipped
    csv = tmp_path / "mirrored.csv"
    write_pairs_csv(csv, Pairs(p.uv_px, mirrored, p.sigma_px))
    out = tmp_path / "c.json"
    assert _run(["calibrate", str(csv), "--K", str(kjson), "--out", str(out), "--json"]) == 0
    doc = json.loads(out.read_text())
    assert doc["quality"]["grade"] == "poor" and doc["metrics"]["matching_rate"] < 0.5
    assert any("poor calibration" in r.message for r in caplog.records)
    good = tmp_path / "good.json"
    assert _run(["calibrate", str(tmp_path / "pairs.csv"), "--K", str(kjson), "--out",
                 str(good)]) == 0
    assert json.loads(good.read_text())["quality"]["grade"] == "good"


def test_one_view_three_times_is_refused(shared_data: Path, tmp_path: Path, capsys):
    view = str(shared_data / "opencv-calib-left14" / "left01.jpg")
    assert _run(["camera", "intrinsics", view, view, view, "--out",
                 str(tmp_path / "K.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "show the board from the same pose" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "K.json").exists()
