"""The simulated controller builds the firmware core once per source version, into the cache.

The library lives in ``$XDG_CACHE_HOME/polarfuse`` under a hash of its sources: built on first
use, reused while the sources are unchanged, rebuilt when one changes; two processes building at
once both get a whole library; a killed process leaves nothing in ``/tmp`` or the cache.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from drivers.errors import DriverError
from sim.core import FIRMWARE_DIR, CoreBuildError, FirmwareCore, build_core, source_digest

REPO = Path(__file__).resolve().parents[2]


def _boots(lib: Path) -> bytes:
    core = FirmwareCore(lib)
    core.init(1, 3)
    core.step(1000)
    banner = core.tx()
    core.close()
    return banner


@pytest.fixture
def firmware(tmp_path: Path) -> Path:
    fw = tmp_path / "firmware"
    shutil.copytree(FIRMWARE_DIR, fw, ignore=shutil.ignore_patterns("build", "tests"))
    return fw


@pytest.mark.slow
def test_core_is_built_once_per_source_version(firmware: Path, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    lib = build_core(firmware_dir=firmware, cache=cache)
    assert lib == cache / f"libpolarcore-{source_digest(firmware)}.so" and lib.is_file()
    assert not (firmware / "build").exists()  # the source folder is only read
    built_ns = lib.stat().st_mtime_ns
    assert build_core(firmware_dir=firmware, cache=cache).stat().st_mtime_ns == built_ns
    source = next((firmware / "core").glob("*.c"))
    source.write_text(source.read_text() + "\n/* edited */\n")  # a source edited after the build
    rebuilt = build_core(firmware_dir=firmware, cache=cache)
    assert rebuilt != lib and rebuilt.is_file() and lib.stat().st_mtime_ns == built_ns
    # and what was built is the core: it boots and says who it is
    banner = _boots(rebuilt)
    assert banner.startswith(b"POLCTL fw=") and b" boot=3 " in banner
    # nothing but the libraries and the lock remain: no build folder, no private copy
    assert sorted(p.name for p in cache.iterdir()) == sorted([".lock", lib.name, rebuilt.name])


def test_digest_follows_what_the_host_build_reads(firmware: Path) -> None:
    before = source_digest(firmware)
    (firmware / "README.md").write_text("not a source of the host build\n")
    (firmware / "ch32" / "usb_cdc.c").write_text("/* chip only */\n")
    assert source_digest(firmware) == before
    header = firmware / "core" / "pf_core.h"
    header.write_text(header.read_text() + "\n")
    assert source_digest(firmware) != before


@pytest.mark.slow
def test_a_failed_build_names_the_command_and_leaves_nothing(firmware: Path, tmp_path: Path):
    broken = firmware / "core" / "pf_ring.c"
    broken.write_text(broken.read_text() + "\nthis is not C;\n")
    cache = tmp_path / "cache"
    with pytest.raises(CoreBuildError, match=r"make -s -C .* host failed:\n.*pf_ring\.c") as err:
        build_core(firmware_dir=firmware, cache=cache)
    assert isinstance(err.value, DriverError)  # the command line: one line, exit 3
    assert [p.name for p in cache.iterdir()] == [".lock"]


def test_a_missing_firmware_folder_is_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"firmware/Makefile: no firmware"):
        build_core(firmware_dir=tmp_path / "firmware", cache=tmp_path / "cache")


_BUILD_AND_HOLD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from sim.core import FirmwareCore, build_core
    lib = build_core(firmware_dir=Path(sys.argv[1]), cache=Path(sys.argv[2]))
    core = FirmwareCore(lib)
    core.init(7, 1)
    print(lib, flush=True)
    time.sleep(60)
    """
)


@pytest.mark.slow
def test_two_processes_build_at_once_and_a_kill_leaves_nothing(firmware: Path, tmp_path: Path):
    cache, tmp = tmp_path / "cache", tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp), "XDG_CACHE_HOME": str(tmp_path / "xdg")}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _BUILD_AND_HOLD, str(firmware), str(cache)],
            cwd=REPO, env=env, stdout=subprocess.PIPE, text=True,
        )
        for _ in range(2)
    ]
    try:
        libs = {p.stdout.readline().strip() for p in procs if p.stdout}
    finally:
        for p in procs:
            p.send_signal(signal.SIGKILL)
            p.wait(10)
    assert libs == {str(cache / f"libpolarcore-{source_digest(firmware)}.so")}
    assert sorted(p.name for p in cache.iterdir()) == [".lock", Path(libs.pop()).name]
    assert list(tmp.iterdir()) == []  # no /tmp/polarcore-*/libpolarcore.so after a kill -9
    assert list((tmp_path / "xdg" / "polarfuse").iterdir()) == []  # the private copies: unlinked


@pytest.mark.slow
def test_an_unusable_cache_falls_back_to_a_per_user_folder_in_tmp(firmware, tmp_path, monkeypatch):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    lib = build_core(firmware_dir=firmware, cache=blocker / "polarfuse")
    assert lib.parent == tmp_path / f"polarfuse-{os.getuid()}" and lib.is_file()
