"""``polarfuse session info|verify``: the exit codes on whole, cut and broken sessions."""

from __future__ import annotations

import json
import shutil

import pytest

from app.cli import main

pytestmark = pytest.mark.slow


def test_info_summarises_a_session(rendered, capsys) -> None:
    assert main(["session", "info", str(rendered), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["complete"] is True
    assert info["frames_kept"] == {"0": 8, "45": 8, "90": 8, "135": 8}
    assert info["timing"]["exposure_s"] == pytest.approx(0.040)


def test_a_flipped_byte_in_a_frame_is_a_corrupt_session(rendered, tmp_path, capsys) -> None:
    s = tmp_path / "s"
    shutil.copytree(rendered, s)
    png = sorted((s / "streams" / "camera").glob("*.png"))[5]
    data = bytearray(png.read_bytes())
    data[-20] ^= 0xFF
    png.write_bytes(bytes(data))
    assert main(["session", "verify", str(s)]) == 2
    assert f"streams/camera/{png.name}: sha256 differs" in capsys.readouterr().err


def test_a_missing_product_is_a_corrupt_session(rendered, tmp_path, capsys) -> None:
    s = tmp_path / "s"
    shutil.copytree(rendered, s)
    (s / "capture" / "I090.tiff").unlink()
    assert main(["session", "verify", str(s)]) == 2
    assert "capture/I090.tiff" in capsys.readouterr().err


def test_what_is_not_a_session_is_said_so(tmp_path, capsys) -> None:
    assert main(["session", "verify", str(tmp_path)]) == 2
    assert "no session manifest" in capsys.readouterr().err
    (tmp_path / "session.json").write_text("{not json")
    assert main(["session", "verify", str(tmp_path)]) == 2
    assert "not JSON" in capsys.readouterr().err
    (tmp_path / "session.json").write_text(json.dumps({"schema": "other/9"}))
    assert main(["session", "verify", str(tmp_path), "--json"]) == 2
    assert "'other/9'" in json.loads(capsys.readouterr().out)["problems"][0]
