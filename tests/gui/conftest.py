"""GUI test setup: widgets on the offscreen platform (set before any QApplication exists),
the simulated bench once per session, a built window per test, and a screenshot folder."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
os.environ.setdefault("XDG_RUNTIME_DIR", tempfile.mkdtemp(prefix="xdg-"))

import pytest

from app.gui.simbench import Endpoints, SimBench
from sim.bench import default_cal_path


@pytest.fixture(scope="session")
def screenshots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the tests save page screenshots: ``$POLARFUSE_SCREENSHOTS`` or a temp folder."""
    env = os.environ.get("POLARFUSE_SCREENSHOTS")
    path = Path(env) if env else tmp_path_factory.mktemp("screenshots")
    path.mkdir(parents=True, exist_ok=True)
    return path


@pytest.fixture(scope="session")
def sim_bench() -> Iterator[SimBench]:
    """``polarfuse sim serve`` (glass-cart) as a child process for the whole session."""
    bench = SimBench(scene="glass-cart", seed=0)
    bench.start()
    yield bench
    bench.stop()


@pytest.fixture(scope="session")
def cal_path() -> str:
    return str(default_cal_path())


@pytest.fixture
def gui(qtbot, sim_bench: SimBench, cal_path: str, tmp_path: Path):
    """The whole app on the sim bench, connected, shown; closed after the test."""
    from app.gui.app import build

    assert isinstance(sim_bench.endpoints, Endpoints)
    g = build(sim_bench.endpoints, cal=cal_path, sessions_dir=tmp_path)
    qtbot.addWidget(g.window)
    g.window.show()
    yield g
    g.close()
