"""The dispatcher's own contract: help, unknown commands, exit codes."""

from __future__ import annotations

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
