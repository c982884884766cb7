"""The image size a CALIB.json needs for export: from PAIRS.csv it comes from --size or the
K.json, and a calibration without it is refused by export with a line saying how to give it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main

K = np.array([[885.0, 0, 360], [0, 885.0, 288], [0, 0, 1]])
R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # LiDAR (Y forward) → camera (Z forward)
T = np.array([0.05, -0.1, 0.02])


def _run(args):
    try:
        return main(args)
    except SystemExit as exc:  # argparse's own refusals
        return int(exc.code or 0)


def _pairs_csv(path):
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(-1.5, 1.5, 80), rng.uniform(3, 8, 80),
                           rng.uniform(-1, 1, 80)])
    cam = xyz @ R.T + T
    uv = (cam @ K.T)[:, :2] / cam[:, 2:]
    rows = "\n".join(",".join(f"{x:.9f}" for x in row) for row in np.hstack([uv, xyz]))
    path.write_text("u,v,x,y,z\n" + rows + "\n")
    return path


@pytest.mark.slow  # two calibrations with 5-fold held out, three exports: ~4 s
def test_pairs_without_a_size_export_refused_naming_size_then_given(tmp_path, capsys, caplog):
    pairs = _pairs_csv(tmp_path / "pairs.csv")
    calib = tmp_path / "calib.json"
    assert main(["calibrate", str(pairs), "--out", str(calib)]) == 0
    assert "give --size WxH" in caplog.text
    kitti = tmp_path / "calib.txt"
    assert main(["export", str(calib), "--format", "kitti", "--out", str(kitti)]) == 2
    err = capsys.readouterr().err
    assert "'size': missing" in err and "--size WxH" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and not kitti.exists()
    assert main(["calibrate", str(pairs), "--size", "720x576", "--out", str(calib),
                 "--overwrite"]) == 0
    doc = json.loads(calib.read_text())
    assert doc["size"] == [720, 576]
    # The fit recovers the projection the pairs were made with (noise-free pairs).
    np.testing.assert_allclose(np.asarray(doc["R"]), R, atol=1e-6)
    for fmt in ("kitti", "ros", "koide3"):
        assert main(["export", str(calib), "--format", fmt, "--out",
                     str(tmp_path / f"out.{fmt}")]) == 0


def test_size_must_be_wxh_and_agree_with_the_k_json(tmp_path, capsys):
    pairs = _pairs_csv(tmp_path / "pairs.csv")
    k_json = tmp_path / "K.json"
    k_json.write_text(json.dumps({"K": K.tolist(), "dist": [0] * 5, "size": [720, 576]}))
    out = tmp_path / "calib.json"
    for bad in ("720", "0x576", "axb", "720x-5"):
        assert _run(["calibrate", str(pairs), "--size", bad, "--out", str(out)]) == 2
        assert "--size" in capsys.readouterr().err
    assert main(["calibrate", str(pairs), "--K", str(k_json), "--size", "640x480",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--size: 640x480, but K.json's size is 720x576" in err and not out.exists()
    assert main(["calibrate", str(pairs), "--K", str(k_json), "--out", str(out)]) == 0
    assert json.loads(out.read_text())["size"] == [720, 576]
