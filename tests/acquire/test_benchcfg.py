"""The bench file, and the capture's exit code when a device cannot be reached."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.benchcfg import load_bench_config
from app.cli import main


def test_a_bench_file_is_read_with_paths_beside_it(tmp_path: Path) -> None:
    f = tmp_path / "bench.toml"
    f.write_text('[polarizer]\nport = "/dev/polarizer"\nzero_offset_deg = -1\n'
                 '[camera]\nurl = "/dev/video0"\nlatency_s = 0.02\n'
                 '[lidar]\nsource = "udp://0.0.0.0:2368"\ncal = "tables/A1.cal"\n'
                 '[calibration]\nK = "K.json"\n')
    cfg = load_bench_config(f)
    assert cfg.polarizer.port == "/dev/polarizer" and cfg.polarizer.zero_offset_deg == -1.0
    assert cfg.camera.latency_s == 0.02 and cfg.camera.exposure_s == 0.040  # default kept
    assert cfg.lidar.cal == (tmp_path / "tables" / "A1.cal").resolve()
    assert (tmp_path / "K.json").resolve() == cfg.calibration.K
    assert cfg.as_dict()["lidar"]["source"] == "udp://0.0.0.0:2368"


@pytest.mark.parametrize(("text", "says"), [
    ("[polarizer]\nprot = 'x'\n", "[polarizer] prot: unknown key"),
    ("[camera]\nlatency_s = 'soon'\n", "[camera] latency_s: expected float"),
    ("[camera]\nfield_order = 'sideways'\n", None),
    ("[lense]\n", "[lense]: unknown table"),
    ("[camera\n", "not a TOML bench file"),
])
def test_a_bad_bench_file_is_refused_naming_file_and_key(tmp_path: Path, text: str,
                                                          says: str | None) -> None:
    f = tmp_path / "bench.toml"
    f.write_text(text)
    if says is None:  # accepted here, refused by the timing model that uses it
        from app.acquire import CameraTiming

        with pytest.raises(ValueError, match="field_order"):
            CameraTiming(field_order=load_bench_config(f).camera.field_order)
        return
    with pytest.raises(ValueError) as exc:
        load_bench_config(f)
    assert str(f) in str(exc.value) and says in str(exc.value)


def test_a_named_bench_file_that_is_missing_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such bench file"):
        load_bench_config(tmp_path / "none.toml")


def test_an_unreachable_polarizer_is_exit_3_naming_it(tmp_path: Path, capsys) -> None:
    out = tmp_path / "S"
    rc = main(["capture", "--out", str(out), "--polarizer", str(tmp_path / "no-tty"),
               "--camera", "tcp://127.0.0.1:9", "--bench", str(_empty(tmp_path))])
    err = capsys.readouterr().err
    assert rc == 3 and "polarizer" in err and "no-tty" in err


def _empty(tmp_path: Path) -> Path:
    f = tmp_path / "empty.toml"
    f.write_text("")
    return f
