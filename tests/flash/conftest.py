"""The firmware's own flash image, built once for the flasher's tests."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
BIN = FIRMWARE / "build" / "ch32" / "polarctl.bin"


def build_image() -> bytes:
    """``make -C firmware`` (the cross build) and the .bin it leaves."""
    out = subprocess.run(["make", "-s", "--no-print-directory", "-C", str(FIRMWARE), "all"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return BIN.read_bytes()


@pytest.fixture(scope="session")
def firmware_bin() -> bytes:
    return build_image()
