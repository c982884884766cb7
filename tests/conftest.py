"""Fixtures every room's tests share."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.fileio import shared_data_dir

__all__ = ["shared_data_dir"]

REPO = Path(__file__).resolve().parent.parent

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
