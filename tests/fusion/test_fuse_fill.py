"""The target segmented behind the pane, against a synthetic truth: a target as wide as most of
the pane's footprint is found whole (the row background does not assume it is a minority of
the row), and what stands in front of the pane is taken out of the footprint."""

from __future__ import annotations

import numpy as np

from fusion.fill import less_nearer, segment_target

H, W = 200, 260


def _wide_scene(rng: np.random.Generator, *, noise: float) -> tuple[np.ndarray, np.ndarray,
                                                                    np.ndarray]:
    """(S0 (H, W), footprint, the target's true mask): a far wall above row 110, a floor
    below, both tilted and dimmed toward the sides as a lens does; a target darker than both
    over columns 40–219 (82 % of the footprint's 220) and rows 60–149."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    fall = 1.0 - 4e-6 * (u - 100.0) ** 2 + 5e-4 * (u - 130.0)
    s0 = np.where(v < 110, 3.0, 2.0) * fall
    truth = np.zeros((H, W), bool)
    truth[60:150, 40:220] = True
    s0 = np.where(truth, 1.0, s0) + noise * rng.standard_normal((H, W))
    fp = np.zeros((H, W), bool)
    fp[5:195, 20:240] = True
    return s0.astype(np.float32), fp, truth


def test_a_target_wider_than_half_the_pane_is_found_whole():
    rng = np.random.default_rng(3)
    for _ in range(3):
        s0, fp, truth = _wide_scene(rng, noise=0.3)
        blob = segment_target(s0, fp, sigma_px=3.0)
        assert blob is not None
        iou = (blob.mask & truth).sum() / (blob.mask | truth).sum()
        assert iou >= 0.9, iou
        u_mid = 0.5 * (blob.u_range[0] + blob.u_range[1])
        # The lowest edge: the last target row is 149, the first floor row 150.
        assert abs(float(np.polyval(blob.bottom_line, u_mid)) - 149.5) <= 1.0
        assert not blob.touches_bottom


def test_what_stands_in_front_of_the_pane_leaves_the_footprint():
    fp = np.zeros((100, 100), bool)
    fp[10:90, 10:90] = True
    z = np.full((100, 100), np.inf)
    z[50:100, 70:100] = 2.0  # a cabinet 1.5 m in front of the pane
    z[10:90, 10:13] = 3.45  # the wall around the pane's frame, 5 cm in front: kept
    out = less_nearer(fp, z, 3.5, grow_px=3)
    hidden = np.zeros((100, 100), bool)
    hidden[47:100, 67:100] = True
    assert np.array_equal(out, fp & ~hidden)
    assert less_nearer(fp, np.full((100, 100), np.inf), 3.5) is fp
