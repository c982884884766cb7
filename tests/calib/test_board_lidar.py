"""The board found in rendered calib-board sessions' LiDAR clouds, against the truth."""

from __future__ import annotations

import numpy as np
import pytest

from tests.calib.conftest import board_truth_corners

pytestmark = pytest.mark.slow


def _board(session):
    from app.fuse_inputs import read_session
    from fusion.board_lidar import find_board_lidar
    from fusion.cloud import accumulate

    fi = read_session(session)
    cloud = accumulate(fi.dirs_lidar, fi.range_m, fi.intensity, min_returns=3)
    return find_board_lidar(cloud, fi.dirs_lidar, width_m=0.8, height_m=0.56)


def test_lidar_corners_within_5_mm_of_the_truth(board_sessions):
    errs, sigmas = [], []
    for session in board_sessions([0, 1]):
        board = _board(session)
        assert board is not None, session
        err = np.linalg.norm(board.corners_lidar_m - board_truth_corners(session), axis=1)
        errs.append(err)
        sigmas.append(board.corner_sigma_m)
        # The frame: x to the right (LiDAR +X), y down (−Z), z away from the sensors (+Y).
        r = board.R_lidar_from_board
        assert r[0, 0] > 0.7 and r[2, 1] < -0.7 and r[1, 2] > 0.5
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
    err = np.concatenate(errs)
    assert err.mean() < 0.005, err
    # σ per coordinate, so a 3-D error's typical size is √3·σ: the stated σ is of the order
    # of the errors (within a factor of three either way).
    ratio = err.mean() / (np.sqrt(3) * np.concatenate(sigmas).mean())
    assert 1 / 3 < ratio < 3, ratio


def test_a_cloud_without_the_board_gives_none(board_sessions):
    from app.fuse_inputs import read_session
    from fusion.board_lidar import find_board_lidar
    from fusion.cloud import accumulate

    fi = read_session(board_sessions([0])[0])
    cloud = accumulate(fi.dirs_lidar, fi.range_m, fi.intensity, min_returns=3)
    # A board of twice the size is nowhere in the room's furniture.
    assert find_board_lidar(cloud, fi.dirs_lidar, width_m=1.6, height_m=1.12) is None
    with pytest.raises(ValueError, match="width_m"):
        find_board_lidar(cloud, fi.dirs_lidar, width_m=0.0, height_m=0.5)
