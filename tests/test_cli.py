"""The dispatcher's own contract: help, unknown commands, exit codes."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from app.cli import main


def test_no_command_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "usage: polarfuse" in capsys.readouterr().err


def test_unknown_command_exits_2() -> None:
    with pytest.raises(SystemExit) as exc:
        main(["no-such-command"])
    assert exc.value.code == 2


@pytest.mark.slow
def test_console_script_runs() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.startswith("polarfuse ")


@pytest.mark.parametrize(
    ("kind", "bounds", "text", "message"),
    [
        (int, {"lo": 0, "hi": 65535}, "65536", "must be in 0..65535, got '65536'"),
        (int, {"lo": 1}, "0", "must be >= 1, got '0'"),
        (int, {"lo": 1}, "1.5", "not an integer: '1.5'"),
        (float, {"lo": 0, "lo_open": True}, "0", "must be > 0, got '0'"),
        (float, {"lo": 0, "hi": 360, "hi_open": True}, "360", "must be in [0, 360), got '360'"),
        (float, {"lo": 0, "hi": 360, "hi_open": True}, "nan", "must be in [0, 360), got 'nan'"),
        (float, {"hi": 1}, "x", "not a number: 'x'"),
    ],
)
def test_number_arg_refuses_out_of_bounds_and_nan(kind, bounds, text, message) -> None:
    import argparse

    from app.common import number_arg

    with pytest.raises(argparse.ArgumentTypeError, match=re.escape(message)):
        number_arg(kind, **bounds)(text)


def test_number_arg_keeps_the_edges_it_includes() -> None:
    from app.common import number_arg

    assert number_arg(int, lo=0, hi=65535)("65535") == 65535
    assert number_arg(float, lo=0, hi=360, hi_open=True)("0") == 0.0
    assert number_arg(float, lo=0, lo_open=True)("1e-9") == 1e-9


A1 = "ml30s/ML30S_A1_Default.pcap"


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True,
                          text=True, timeout=120)  # fmt: skip


@pytest.mark.slow
def test_json_and_log_level_before_the_verb_are_honoured(shared_data) -> None:
    # Both used to be undone by the verb's own defaults: text came out, and no debug lines.
    path = str(shared_data / A1)
    out = _cli("--json", "--log-level", "debug", "lidar", "info", path)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["frames"] == 10
    after = _cli("lidar", "info", path, "--json")
    assert json.loads(after.stdout) == json.loads(out.stdout)
    # The dispatcher logs an expected failure's traceback at debug level: seen only when asked,
    # before the verb as after it.
    missing = str(shared_data / "no-such.pcap")
    for args in (("--log-level", "debug", "lidar", "info", missing),
                 ("lidar", "info", missing, "--log-level", "debug")):
        assert "DEBUG polarfuse: bad input" in _cli(*args).stderr
    assert "DEBUG" not in _cli("lidar", "info", missing).stderr


@pytest.mark.slow
def test_with_json_a_failure_is_a_document_on_stdout(tmp_path) -> None:
    out = _cli("--json", "lidar", "info", str(tmp_path / "none.pcap"))
    assert out.returncode == 2 and out.stderr.count("\n") == 1
    assert json.loads(out.stdout) == {"error": f"{tmp_path / 'none.pcap'}: no such capture file",
                                      "exit": 2}  # fmt: skip
    out = _cli("lidar", "info", "--json")  # a usage error argparse reports
    assert out.returncode == 2 and "usage:" in out.stderr
    doc = json.loads(out.stdout)
    assert doc["exit"] == 2 and "FILE.pcap" in doc["error"]


@pytest.mark.slow
def test_the_help_lists_the_common_flags_at_every_level() -> None:
    for args in ((), ("lidar",), ("lidar", "info")):
        out = _cli(*args, "--help")
        assert "--json" in out.stdout and "--log-level" in out.stdout
