"""Rendered sessions shared by the acquisition tests (each rendered once per test run)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.renders import rendered as shared_render

SEED = 11
FRAMES = 8


@pytest.fixture(scope="session")
def rendered() -> Path:
    """The glass-cart session of seed 11 at 8 frames per angle (``sim render --scene glass-cart
    --frames-per-angle 8 --seed 11``), shared: copy it before writing into it."""
    return shared_render("glass-cart", seed=SEED, frames_per_angle=FRAMES)
