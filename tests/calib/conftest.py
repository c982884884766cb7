"""Rendered calib-board sessions shared by the calibration tests: each pose rendered once per
test run, on demand, through ``tests.renders`` (a pose costs several seconds; ``make test`` uses
few)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from tests.renders import rendered

BoardSessions = Callable[..., list[Path]]


@pytest.fixture(scope="session")
def board_sessions() -> BoardSessions:
    """``get(poses, seed=0)``: the calib-board session of each pose (shared: copy to change)."""

    def get(poses: list[int], *, seed: int = 0) -> list[Path]:
        return [rendered("calib-board", seed=seed, pose=pose) for pose in poses]

    return get


def board_truth_corners(session: Path):
    """The board's outer corners (4, 3), metres, LiDAR frame, from the session's truth: the
    face toward the sensors (the box is 2 cm thick), top-left, top-right, bottom-right,
    bottom-left as the sensors see it."""
    import json

    import numpy as np

    truth = json.loads((session / "truth.json").read_text())
    board = truth["board"]
    pose = board["poses"][board["pose_index"]]
    r = np.asarray(pose["R_lidar_from_board"])
    c = np.asarray(pose["center_lidar"])
    w, t, h = board["size_m"]
    local = np.array([[-w / 2, -t / 2, h / 2], [w / 2, -t / 2, h / 2], [w / 2, -t / 2, -h / 2],
                      [-w / 2, -t / 2, -h / 2]])
    return c + local @ r.T
