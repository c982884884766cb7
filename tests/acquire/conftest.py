"""Rendered sessions shared by the acquisition tests (each rendered once per test run)."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import main

SEED = 11
FRAMES = 8


@pytest.fixture(scope="session")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``polarfuse sim render --scene glass-cart --frames-per-angle 8 --out R`` (seed 11)."""
    out = tmp_path_factory.mktemp("acq") / "R"
    rc = main(["sim", "render", "--scene", "glass-cart", "--frames-per-angle", str(FRAMES),
               "--seed", str(SEED), "--out", str(out)])
    assert rc == 0
    return out
