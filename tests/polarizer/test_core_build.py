"""The simulated controller builds the firmware core's host library when missing or stale."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from sim.core import FIRMWARE_DIR, FirmwareCore, build_core


def test_core_is_built_when_missing_and_rebuilt_when_stale(tmp_path: Path):
    fw = tmp_path / "firmware"
    shutil.copytree(FIRMWARE_DIR, fw, ignore=shutil.ignore_patterns("build"))
    lib = build_core(firmware_dir=fw)
    assert lib == fw / "build" / "host" / "libpolarcore.so" and lib.is_file()
    built_ns = lib.stat().st_mtime_ns
    assert build_core(firmware_dir=fw).stat().st_mtime_ns == built_ns  # fresh: left alone
    source = next((fw / "core").glob("*.c"))
    later = built_ns / 1e9 + 10
    os.utime(source, (later, later))  # a source edited after the build
    assert build_core(firmware_dir=fw).stat().st_mtime_ns > built_ns
    core = FirmwareCore(lib)  # and what was built is the core: it boots and says who it is
    core.init(1, 3)
    core.step(1000)
    banner = core.tx()
    assert banner.startswith(b"POLCTL fw=") and b" boot=3 " in banner
    core.close()
