"""Rendered sessions shared by the fusion tests: each rendered once per test run, on demand.

A test asks for ``fuse_session(scene, seed, lux, frames_per_angle)`` and gets the folder; the
same arguments give the same folder for the whole run, in every xdist worker
(``tests.renders.rendered``). The folder is shared: copy it before writing into it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from tests.renders import rendered

SessionFactory = Callable[..., Path]


@pytest.fixture(scope="session")
def fuse_session() -> SessionFactory:
    def get(scene: str, *, seed: int = 0, lux: float = 1e-2, frames_per_angle: int = 25
            ) -> Path:
        return rendered(scene, seed=seed, lux=lux, frames_per_angle=frames_per_angle)

    return get
