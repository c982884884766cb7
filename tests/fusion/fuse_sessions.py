"""Rendered sessions shared by the fusion tests: each rendered once per test run, on demand.

A test asks for ``fuse_session(scene, seed, lux, frames_per_angle)`` and gets the folder; the
same arguments give the same folder for the whole run.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from drivers.fileio import shared_data_dir

SessionFactory = Callable[..., Path]


@pytest.fixture(scope="session")
def fuse_session(tmp_path_factory: pytest.TempPathFactory) -> SessionFactory:
    from app.simrender import render_session

    cache: dict[tuple[str, int, float, int], Path] = {}
    cal = shared_data_dir() / "ml30s" / "ML30S_A1_Default.cal"

    def get(scene: str, *, seed: int = 0, lux: float = 1e-2, frames_per_angle: int = 25
            ) -> Path:
        key = (scene, seed, lux, frames_per_angle)
        if key not in cache:
            out = tmp_path_factory.mktemp(f"{Path(scene).stem}-{seed}")
            render_session(out / "session", scene=scene, seed=seed, lux=lux,
                           frames_per_angle=frames_per_angle, cal=cal)
            cache[key] = out / "session"
        return cache[key]

    return get
