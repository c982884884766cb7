"""The sim against real recordings, with physics.md §6's tolerances where the sim meets them.

The full table (including the figures the sim misses, and by how much) is ``sim/REALISM.md``,
printed by ``python -m tests.sim.realism``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.sim import realism


@pytest.fixture(scope="module")
def lidar(shared_data):
    return (realism.lidar_stats(realism.real_lidar_frames(shared_data)),
            realism.lidar_stats(realism.sim_lidar_frames(shared_data, seed=0)))


@pytest.mark.slow
def test_range_noise_at_bench_ranges_within_15pct_of_the_real_ml30s(lidar):
    real, sim = lidar
    # physics.md §6.3: median per-slot temporal σ at 1.5–5 m, ±15 %.
    assert real["sigma_cm_1.5_5m"] == pytest.approx(0.675, abs=0.05)  # the spec's 0.61–0.70
    assert sim["sigma_cm_1.5_5m"] == pytest.approx(real["sigma_cm_1.5_5m"], rel=0.15)
    # Same-slot Δr between consecutive frames (|Δr| < 0.2 m) at the same ranges, ±15 %. (Over
    # all ranges the real 1.9 cm is dominated by its far returns, which the room lacks.)
    assert sim["rms_dr_cm_1.5_5m"] == pytest.approx(real["rms_dr_cm_1.5_5m"], rel=0.15)


@pytest.mark.slow
def test_measurement_code_reproduces_the_specs_polarization_figures(shared_data):
    real = realism.real_polarization(shared_data)
    # physics.md §6.2 (measured there with the same procedure): carps 0.553, p90 0.80, AoLP
    # 168° (R 0.89); fruits 0.079; window scene 0.025–0.032. Our masks differ a little.
    assert real["carps_dolp_median"] == pytest.approx(0.553, rel=0.10)
    assert real["carps_dolp_p90"] == pytest.approx(0.80, abs=0.03)
    assert abs((real["carps_aolp_mean_deg"] - 168 + 90) % 180 - 90) < 5
    assert real["fruits_dolp_median"] == pytest.approx(0.079, abs=0.01)
    assert 0.02 < real["window_scene_dolp_median"] < 0.035


@pytest.mark.slow
def test_sim_polarization_checks_of_the_spec():
    sim = realism.sim_polarization(seed=0)
    # (2) a frontal pane adds < 0.01 (the real window scene, its own polarization included,
    # reads 0.026); (3) a horizontal dielectric reflects with AoP within ±15° of horizontal;
    # (4) diffuse walls stay far below 0.1.
    assert sim["pane_frontal_dop_median"] < 0.01
    assert abs((sim["floor_aop_mean_deg"] + 90) % 180 - 90) < 15
    assert 0.02 < sim["floor_dop_median"] < 0.3
    assert sim["walls_dop_median"] < 0.1
    # An oblique pane is visibly more polarized than a frontal one (§2.4).
    assert sim["pane_oblique35_dop_median"] > 5 * sim["pane_frontal_dop_median"]


@pytest.mark.slow
def test_sim_low_light_frames_are_noisier_than_the_processed_real_ones(shared_data):
    import cv2

    d = shared_data / "lowlight-lol-lime" / "lol_eval_low"
    real = [realism.block_noise_dn(realism.luma(cv2.imread(str(p), cv2.IMREAD_COLOR)))
            for p in sorted(d.glob("*.png"))]
    real_sigma = np.nanmax(real)
    single = realism.block_noise_dn(realism.sim_lowlight_frame(frames=1, seed=1))
    mean25 = realism.block_noise_dn(realism.sim_lowlight_frame(frames=25, seed=1))
    # physics.md §6.1: the LOL cameras read 0.7–1.6 DN after in-camera processing; a raw
    # WAT-902H2 frame at 10⁻³ lx is read-noise bound, and even a 25-frame mean must not claim
    # less than the 0.7 DN floor.
    assert min(v for v in single if math.isfinite(v)) > 4 * real_sigma
    assert min(v for v in mean25 if math.isfinite(v)) > 0.7
