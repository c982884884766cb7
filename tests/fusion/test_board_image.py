"""The board in synthetic S0 images rendered through a known homography: corners, outer corners
and their σ against the truth."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.board_image import BoardGeometry, find_board, fit_board

GEOM = BoardGeometry(cols=9, rows=6, square_m=0.06, margin_m=0.04)
H_TRUE = np.array([[700.0, 80.0, 120.0], [-40.0, 680.0, 110.0], [0.10, 0.15, 1.0]])


def _render(h: np.ndarray, *, size=(640, 480), level_dn=40.0, ss=4) -> np.ndarray:
    """S0 of the board on a dark wall: each pixel the mean of ss × ss samples mapped back to
    the board plane (white margin, black and white squares, first square black)."""
    w, ht = size
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(w)[None, :, None, None] + offs[None, None, None, :])
    v = (np.arange(ht)[:, None, None, None] + offs[None, None, :, None])
    u, v = np.broadcast_arrays(u, v)
    hi = np.linalg.inv(h)
    den = hi[2, 0] * u + hi[2, 1] * v + hi[2, 2]
    x = (hi[0, 0] * u + hi[0, 1] * v + hi[0, 2]) / den
    y = (hi[1, 0] * u + hi[1, 1] * v + hi[1, 2]) / den
    sq, m = GEOM.square_m, GEOM.margin_m
    w_m, h_m = (GEOM.cols - 1) * sq, (GEOM.rows - 1) * sq
    on_board = (x >= -sq - m) & (x <= w_m + sq + m) & (y >= -sq - m) & (y <= h_m + sq + m)
    in_checker = (x >= -sq) & (x < w_m + sq) & (y >= -sq) & (y < h_m + sq)
    parity = (np.floor(x / sq) + np.floor(y / sq)) % 2 == 1
    value = np.where(on_board, np.where(in_checker, np.where(parity, 1.0, 0.05), 1.0), 0.15)
    return (level_dn * value.mean(axis=(2, 3))).astype(np.float32)


def _truth(xy: np.ndarray) -> np.ndarray:
    p = np.column_stack([xy, np.ones(len(xy))]) @ H_TRUE.T
    return p[:, :2] / p[:, 2:]


@pytest.fixture(scope="module")
def clean() -> np.ndarray:
    return _render(H_TRUE)


def test_corners_and_outer_corners_of_a_noisy_dim_board(clean):
    rng = np.random.default_rng(3)
    # 40 DN of S0 at the scene's light, 3 DN of noise.
    s0 = clean + rng.normal(0.0, 3.0, clean.shape).astype(np.float32)
    board = find_board(s0, GEOM)
    assert board is not None
    err = board.corners_px - _truth(GEOM.inner_xy_m())
    rms_axis = float(np.sqrt(np.mean(err**2)))
    assert rms_axis < 0.15
    # The fit's σ describes the corners' scatter about the plane's homography: within a factor
    # of two of the scatter about the truth (their mean offset the fit absorbs is small).
    assert 0.5 * rms_axis < board.corner_sigma_px < 2.0 * rms_axis + 0.02
    outer_err = np.linalg.norm(board.outer_px - _truth(GEOM.outer_xy_m()), axis=1)
    # Per coordinate σ, so the 2-D error's 99 % bound is 3.03 σ; the corners' own bias on a
    # noise-free rendering (the renderer's 4 × 4 samples, the detector) is about 0.01 px.
    assert (outer_err < 3.03 * board.outer_sigma_px + 0.02).all(), (outer_err,
                                                                    board.outer_sigma_px)
    assert (board.outer_sigma_px > 0.01).all() and (board.outer_sigma_px < 0.2).all()


def test_sigma_follows_the_noise(clean):
    rng = np.random.default_rng(4)
    sig = []
    for noise in (0.5, 4.0):
        board = find_board(clean + rng.normal(0, noise, clean.shape).astype(np.float32), GEOM)
        assert board is not None
        sig.append(board.corner_sigma_px)
    assert sig[1] > 2.0 * sig[0]


def test_fit_recovers_an_exact_homography_and_its_outer_corners():
    uv = _truth(GEOM.inner_xy_m())
    board = fit_board(uv, GEOM)
    np.testing.assert_allclose(board.H, H_TRUE / H_TRUE[2, 2], rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(board.outer_px, _truth(GEOM.outer_xy_m()), atol=1e-6)
    assert board.corner_sigma_px < 1e-6
    with pytest.raises(ValueError, match="50 corners for a 9x6 board"):
        fit_board(uv[:50], GEOM)


def test_no_board_no_result():
    flat = np.full((240, 320), 30.0, np.float32)
    assert find_board(flat, GEOM) is None
    with pytest.raises(ValueError, match="3x3"):
        BoardGeometry(cols=2, rows=6, square_m=0.05, margin_m=0.0)
