"""Fixtures every room's tests share."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def shared_data_dir() -> Path:
    """``../shared/data`` beside the repository, or ``$POLARFUSE_SHARED`` (its parent folder)."""
    root = os.environ.get("POLARFUSE_SHARED")
    base = Path(root) if root else REPO.parent / "shared"
    return base / "data"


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
