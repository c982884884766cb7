"""A plain ``pip install .`` (not editable) into a fresh venv runs the simulated bench.

The project is installed from a copy of the source tree and run from a folder outside it, so
every import comes from site-packages: the simulated controller builds the firmware core from the
installed sources into the user's cache, the polarizer driver reads the installed ``errors.csv``,
and ``lidar info`` reads a real capture exactly as the source tree does. Build isolation fetches
setuptools from PyPI (pip's cache keeps it after the first run); the project's own dependencies
come from the running interpreter's site-packages.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import site
import subprocess
import sys
import venv
from pathlib import Path

import pytest

from sim.core import source_digest

REPO = Path(__file__).resolve().parents[2]
_NOT_SHIPPED = shutil.ignore_patterns(
    ".git", ".venv", "build", "__pycache__", "*.egg-info", ".*_cache", "tests", "out")
CAPTURE = "ml30s/ML30S_A1_Default.pcap"


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A venv with the project installed non-editable; returns the venv's folder."""
    root = tmp_path_factory.mktemp("install")
    src = root / "src"
    shutil.copytree(REPO, src, ignore=_NOT_SHIPPED)
    env_dir = root / "venv"
    venv.create(env_dir, with_pip=False)  # pip too comes from the running interpreter
    py = env_dir / "bin" / "python"
    purelib = Path(subprocess.check_output(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        text=True).strip())
    # the dependencies as plain path entries: no .pth of theirs runs (no editable finder)
    deps = [*site.getsitepackages(), site.getusersitepackages()]
    (purelib / "deps.pth").write_text("\n".join(deps) + "\n")
    out = subprocess.run(
        [str(py), "-m", "pip", "install", "-q", "--no-deps", "--disable-pip-version-check",
         str(src)], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stdout + out.stderr
    shutil.rmtree(src)  # nothing may still point into the copy
    return env_dir


def _env(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return {**env, "XDG_CACHE_HOME": str(tmp_path / "cache"), "TMPDIR": str(tmp_path)}


@pytest.mark.slow
def test_imports_come_from_site_packages(installed: Path, tmp_path: Path) -> None:
    code = ("import json, app.cli, sim.core, drivers.polarizer_protocol as p; "
            "print(json.dumps([app.cli.__file__, sim.core.__file__, str(sim.core.FIRMWARE_DIR),"
            " str(p.ERRORS_CSV)]))")
    out = subprocess.run([str(installed / "bin" / "python"), "-c", code], cwd=tmp_path,
                         env=_env(tmp_path), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    paths = [Path(p) for p in json.loads(out.stdout)]
    site_dir = next(installed.glob("lib/python*/site-packages"))
    assert all(p.is_relative_to(site_dir) for p in paths), paths
    assert paths[-1].is_file()  # errors.csv shipped
    assert (site_dir / "drivers" / "wireshark" / "zvision.lua").is_file()  # and the dissector


@pytest.mark.slow
def test_sim_controller_and_identify_from_a_plain_install(installed: Path, tmp_path: Path):
    cli = str(installed / "bin" / "polarfuse")
    env = _env(tmp_path)
    link = tmp_path / "polarizer"
    server = subprocess.Popen([cli, "sim", "controller", "--link", str(link)], cwd=tmp_path,
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert server.stdout is not None
        line = server.stdout.readline()
        why = server.stderr.read() if server.stderr and not line else ""
        assert json.loads(line) == {"port": str(link)}, why
        out = subprocess.run([cli, "polarizer", "--port", str(link), "identify", "--json"],
                             cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    finally:
        server.send_signal(signal.SIGTERM)
        assert server.wait(20) == 0
    assert out.returncode == 0, out.stderr
    ident = json.loads(out.stdout)
    version = (REPO / "firmware/core/pf_core.h").read_text().split('PF_FW_VERSION "')[1]
    assert ident["firmware"] == version.split('"')[0] and ident["protocol"] == 1
    # the core was built from the installed sources, into the cache, under their hash
    installed_fw = next(installed.glob("lib/python*/site-packages/firmware"))
    assert source_digest(installed_fw) == source_digest(REPO / "firmware")
    cache = tmp_path / "cache" / "polarfuse"
    assert sorted(p.name for p in cache.iterdir()) == [
        ".lock", f"libpolarcore-{source_digest(installed_fw)}.so"]
    assert not list(tmp_path.glob("polarcore-*"))


@pytest.mark.slow
def test_lidar_info_from_a_plain_install_matches_the_source_tree(
    installed: Path, tmp_path: Path, shared_data: Path
) -> None:
    capture = str(shared_data / CAPTURE)
    plain = subprocess.run([str(installed / "bin" / "polarfuse"), "lidar", "info", capture,
                            "--json"], cwd=tmp_path, env=_env(tmp_path), capture_output=True,
                           text=True, timeout=120)
    source = subprocess.run([sys.executable, "-m", "app.cli", "lidar", "info", capture, "--json"],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert plain.returncode == 0 == source.returncode, plain.stderr + source.stderr
    info = json.loads(plain.stdout)
    assert info == json.loads(source.stdout)
    assert info["frames"] == 10  # the A1 default capture: ten frames (PROVENANCE.md)
