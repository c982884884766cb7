"""Fixtures every room's tests share."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.fileio import shared_data_dir

__all__ = ["shared_data_dir"]

REPO = Path(__file__).resolve().parent.parent

# Tests that keep to wall-clock time (devices live on their wires, a UDP line rate, a Ctrl-C
# landing mid-move, the GUI's bench and Xvfb) carry the ``realtime`` marker: ``make test`` runs
# them in one process after the others, as a busy second xdist worker made them miss their
# deadlines. Under xdist they also share one group, and so do the tests that run make in
# firmware/ (two makes at once would share its build folder); every other module is a group of
# its own, so a module-scoped fixture is built once.
REALTIME = (
    "tests/acquire/test_live.py", "tests/drivers/test_reader.py",
    "tests/gui/test_capture_page.py", "tests/gui/test_controllers.py",
    "tests/gui/test_devices_page.py", "tests/gui/test_fusion_page.py", "tests/gui/test_gl.py",
    "tests/gui/test_sessions_page.py", "tests/gui/test_unplug.py",
    "tests/lidar/test_cli_lidar.py", "tests/lidar/test_cli_refusals.py",
    "tests/lidar/test_live.py", "tests/polarizer/test_cli.py", "tests/polarizer/test_pty.py",
    # The rest of test_bench.py renders in the sim's virtual time, which no load can upset.
    "tests/sim/test_bench.py::test_serve_puts_the_devices_on_their_wires",
    "tests/sim/test_bench.py::test_served_lidar_frames_decode_live_and_complete",
    "tests/sim/test_bench.py::test_sim_serve_command_prints_its_connection_line",
    "tests/sim/test_replay.py", "tests/sim/test_serve.py", "tests/sim/test_wires.py",
)
FIRMWARE_MAKE = ("tests/firmware/test_firmware.py", "tests/flash/")


def xdist_group_of(rel: str, nodeid: str = "") -> str:
    """The xdist group of a test: ``rel`` is its module's repo-relative POSIX path, ``nodeid``
    its pytest id (REALTIME names modules, or single tests as ``module::test``)."""
    if is_realtime(rel, nodeid):
        return "realtime"
    if rel.startswith(FIRMWARE_MAKE):
        return "firmware-make"
    return rel


def is_realtime(rel: str, nodeid: str = "") -> bool:
    """Whether the test keeps to wall-clock time (see REALTIME)."""
    return rel.startswith(tuple(r for r in REALTIME if "::" not in r)) or any(
        nodeid == r or nodeid.startswith((r + "[", r + "::")) for r in REALTIME if "::" in r)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "realtime: keeps to wall-clock time; make test runs it "
                            "alone, after the parallel part")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    xdist = config.pluginmanager.hasplugin("xdist")
    for item in items:
        rel = item.path.resolve().relative_to(REPO).as_posix()
        if is_realtime(rel, item.nodeid):
            item.add_marker(pytest.mark.realtime)
        if xdist:
            item.add_marker(pytest.mark.xdist_group(xdist_group_of(rel, item.nodeid)))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real recordings. A test that needs them fails, never skips, when they are absent."""
    path = shared_data_dir()
    if not path.is_dir():
        pytest.fail(f"shared data not found at {path} (set POLARFUSE_SHARED)", pytrace=False)
    return path


@pytest.fixture
def rng(request: pytest.FixtureRequest):
    """A per-test seeded generator, so a failure reproduces."""
    import zlib

    import numpy as np

    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))


@pytest.fixture(scope="session", autouse=True)
def _render_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Where ``tests.renders.rendered`` keeps this run's sessions (one folder for all workers)."""
    from tests import renders

    renders.use_root(renders.shared_root(tmp_path_factory))
