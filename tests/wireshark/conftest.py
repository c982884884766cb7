"""Running tshark with the project's dissector, and reading its field output."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LUA = REPO / "drivers" / "wireshark" / "zvision.lua"


def tshark_command(capture: Path, fields: list[str]) -> list[str]:
    """tshark on ``capture`` with the dissector, one tab-separated line of ``fields`` a packet
    (repeated fields joined by commas)."""
    exe = shutil.which("tshark")
    if exe is None:
        pytest.fail("tshark not found: sh .ci/system-deps tshark (make test installs it)",
                    pytrace=False)
    cmd = [exe, "-n", "-X", f"lua_script:{LUA}", "-r", str(capture), "-T", "fields",
           "-E", "separator=/t", "-E", "occurrence=a", "-E", "aggregator=,", "-E", "quote=n"]
    for name in fields:
        cmd += ["-e", name]
    return cmd


def parse_fields(stdout: str, fields: list[str]) -> list[dict[str, list[str]]]:
    """One dict per packet: field name → its values (empty list when absent)."""
    rows = []
    for line in stdout.splitlines():
        cells = line.split("\t")
        cells += [""] * (len(fields) - len(cells))
        rows.append({name: (cell.split(",") if cell else []) for name, cell in
                     zip(fields, cells, strict=True)})
    return rows


def run_tshark(capture: Path, fields: list[str]) -> list[dict[str, list[str]]]:
    out = subprocess.run(tshark_command(capture, fields), capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    assert "Lua" not in out.stderr and "rror" not in out.stderr, out.stderr
    return parse_fields(out.stdout, fields)
