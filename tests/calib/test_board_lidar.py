"""The board found in rendered calib-board sessions' LiDAR clouds, against the truth."""

from __future__ import annotations

import numpy as np
import pytest

from tests.calib.conftest import board_truth_corners

pytestmark = pytest.mark.slow


# The sim's board: 10 x 7 squares of 8 cm reaching its edge, so the lines through the 9 x 6
# inner corners start one square in.
CHECKER = (0.08, 0.08, 9, 6)


def _board(session, *, checker=True):
    from app.fuse_inputs import read_session
    from fusion.board_lidar import Checker, find_board_lidar
    from fusion.cloud import accumulate

    fi = read_session(session)
    cloud = accumulate(fi.dirs_lidar, fi.range_m, fi.intensity, min_returns=3)
    return find_board_lidar(cloud, fi.dirs_lidar, width_m=0.8, height_m=0.56,
                            checker=Checker(*CHECKER) if checker else None)


@pytest.mark.parametrize(("checker", "bound_m"), [(True, 0.0015), (False, 0.005)],
                         ids=["edges+checker", "edges only"])
def test_lidar_corners_within_bounds_of_the_truth(board_sessions, checker, bound_m):
    """With the checker's lines in reflectivity 0.4–0.6 mm on these two poses (0.8 mm the
    worst mean of 3 seeds × 10 poses in make bench), edges only 2–3.5 mm."""
    errs, sigmas = [], []
    for session in board_sessions([0, 1]):
        board = _board(session, checker=checker)
        assert board is not None, session
        assert board.checker_used == checker
        # The walk fitted on the board's two greys is the simulator's −1.0 cm per decade.
        assert board.walk_m_per_decade == pytest.approx(-0.010, rel=0.05)
        err = np.linalg.norm(board.corners_lidar_m - board_truth_corners(session), axis=1)
        errs.append(err)
        sigmas.append(board.corner_sigma_m)
        # The frame: x to the right (LiDAR +X), y down (−Z), z away from the sensors (+Y).
        r = board.R_lidar_from_board
        assert r[0, 0] > 0.7 and r[2, 1] < -0.7 and r[1, 2] > 0.5
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
    err = np.concatenate(errs)
    assert err.mean() < bound_m, err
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


def test_two_levels_of_reflectivity_are_told_apart_and_one_grey_is_not(rng):
    from fusion.board_lidar import _two_levels

    bright = 37.0 * np.exp(rng.normal(0, 0.1, 600))
    dark = 4.4 * np.exp(rng.normal(0, 0.1, 400))
    got = _two_levels(np.concatenate([bright, dark]))
    assert got is not None
    assert (got[:600] == -1).all() and (got[600:] == 1).all()
    assert _two_levels(20.0 * np.exp(rng.normal(0, 0.2, 1000))) is None  # a grey board
    assert _two_levels(np.concatenate([bright, dark[:30]])) is None  # a few dark specks
