"""The cloud type: accumulation noise, verbs, plane fit, Open3D round trip (hand-made arrays)."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.cloud import Cloud, accumulate


def _grid_dirs(n_az: int = 60, n_el: int = 40) -> np.ndarray:
    az, el = np.meshgrid(np.radians(np.linspace(-30, 30, n_az)),
                         np.radians(np.linspace(-20, 20, n_el)))
    d = np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=-1)
    return d.reshape(-1, 3)


def _wall_ranges(dirs: np.ndarray, y_m: float = 3.0) -> np.ndarray:
    return y_m / dirs[:, 1]


@pytest.mark.parametrize("K", [4, 16])
def test_accumulated_noise_falls_as_one_over_sqrt_k(rng, K):
    dirs = _grid_dirs()
    r_true = _wall_ranges(dirs)
    sigma = 0.01
    one = accumulate(dirs, r_true + rng.normal(0, sigma, r_true.shape), np.full(r_true.shape, 20))
    many = accumulate(dirs, r_true + rng.normal(0, sigma, (K, r_true.size)),
                      np.full((K, r_true.size), 20))
    e1 = np.std(one.range_m - r_true[one.slot])
    eK = np.std(many.range_m - r_true[many.slot])
    assert e1 == pytest.approx(sigma, rel=0.1)
    assert eK == pytest.approx(sigma / np.sqrt(K), rel=0.15)
    # The standard error each point carries says the same.
    assert np.nanmedian(many.range_sigma_m) == pytest.approx(sigma / np.sqrt(K), rel=0.25)


def test_accumulate_drops_outlier_returns_and_empty_slots(rng):
    dirs = _grid_dirs(10, 10)
    r_true = _wall_ranges(dirs)
    R = np.tile(r_true, (8, 1)) + rng.normal(0, 0.005, (8, r_true.size))
    R[3, :] += 1.5  # a mixed-pixel echo in every slot of one frame
    R[:, :7] = 0.0  # seven slots never return
    R[:6, 7] = np.nan  # one slot returns twice only
    c = accumulate(dirs, R, np.full(R.shape, 10), min_returns=3)
    assert 7 not in c.slot and c.n == r_true.size - 8
    assert np.max(np.abs(c.range_m - r_true[c.slot])) < 0.02
    assert np.all(c.n_returns == 7)
    img = c.to_slots(c.range_m)
    assert img.shape == (r_true.size,) and np.all(np.isnan(img[:8]))
    assert np.allclose(img[c.slot], c.range_m)


def test_verbs_return_new_clouds_with_their_slots():
    xyz = np.array([[1.0, 1.0, 1.0], [0.0, 5.0, 0.0], [np.nan, 1.0, 0.0], [0.0, 0.0, 0.0],
                    [0.5, 2.0, -0.5]])
    c = Cloud.from_points(xyz, slot=np.arange(5), n_slots=5)
    v = c.drop_invalid()
    assert list(v.slot) == [0, 1, 4] and c.n == 5
    assert list(v.range_gate(0.0, 3.0).slot) == [0, 4]
    assert list(v.crop_box([0, 0, 0], [1, 2, 1]).slot) == [0]
    with pytest.raises(ValueError, match="range_gate"):
        v.range_gate(3.0, 1.0)
    with pytest.raises(ValueError, match="crop_box"):
        v.crop_box([1, 1, 1], [0, 0, 0])


def test_segment_plane_finds_the_floor_under_clutter(rng):
    n = 3000
    floor = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(0.5, 4, n),
                             -1.2 + rng.normal(0, 0.005, n)])
    clutter = rng.uniform([-2, 0.5, -1.2], [2, 4, 1.0], (1000, 3))
    c = Cloud.from_points(np.concatenate([floor, clutter]))
    plane, inl = c.segment_plane(distance_m=0.02, normal_hint=np.array([0, 0, 1.0]),
                                 max_angle_deg=10, seed=1)
    assert np.degrees(np.arccos(abs(plane[2]))) < 0.5
    assert plane[3] == pytest.approx(1.2, abs=0.005)  # z = −1.2, normal up toward the origin
    assert np.mean(inl < n) > 0.97 and inl.size > 0.95 * n


def test_statistical_outliers_removed_and_open3d_round_trip(rng):
    pts = rng.normal(0, 0.05, (500, 3)) + np.array([0.0, 3.0, 0.0])
    stray = np.array([[5.0, 9.0, 5.0], [-4.0, 1.0, 3.0]])
    c = Cloud.from_points(np.concatenate([pts, stray]), intensity=np.arange(502) % 256)
    kept, idx = c.remove_statistical_outlier(nb_neighbors=10, std_ratio=3.0)
    assert 500 not in idx and 501 not in idx and kept.n > 480
    back = Cloud.from_open3d(c.to_open3d())
    assert np.allclose(back.xyz_m, c.xyz_m)
    assert np.allclose(back.intensity, c.intensity, atol=1e-3)
