"""The simulated shaft against physics.md §5, with step trains built by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.polarizer_protocol import DEG_PER_USTEP
from sim.shaft import Shaft, ShaftParams


def trapezoid_step_times(n_steps: int, v_usteps_s: float, a_usteps_s2: float) -> np.ndarray:
    """Step k at the time a trapezoid reaches position k (PROTOCOL.md §5), seconds."""
    k = np.arange(1, n_steps + 1, dtype=float)
    t_total = n_steps / v_usteps_s + v_usteps_s / a_usteps_s2
    accel = 2 * a_usteps_s2 * k < v_usteps_s**2
    decel = 2 * a_usteps_s2 * (n_steps - k) < v_usteps_s**2
    t = k / v_usteps_s + v_usteps_s / (2 * a_usteps_s2)
    t = np.where(accel, np.sqrt(2 * k / a_usteps_s2), t)
    return np.where(decel, t_total - np.sqrt(2 * (n_steps - k) / a_usteps_s2), t)


def brute_force_angle(params: ShaftParams, start: int, t_k: np.ndarray, d_k: np.ndarray,
                      t: np.ndarray) -> np.ndarray:
    """Superposition of one step response per step, summed directly (no recursion)."""
    w = 2 * math.pi * params.natural_freq_hz
    z = params.damping_ratio
    wd = w * math.sqrt(1 - z * z)
    tau = t[:, None] - t_k[None, :]
    h = 1 - np.exp(-z * w * tau) * (np.cos(wd * tau) + z / math.sqrt(1 - z * z) * np.sin(wd * tau))
    theta = (start + np.sum(np.where(tau >= 0, d_k * h, 0.0), axis=1)) * DEG_PER_USTEP
    ph = 2 * math.pi * theta / params.electrical_cycle_deg
    a1, a2 = params.microstep_err_deg
    theta = theta + a1 * np.sin(ph) + a2 * np.sin(2 * ph)
    last = np.searchsorted(t_k, t, side="right") - 1
    theta -= params.friction_offset_deg * np.where(last >= 0, d_k[np.maximum(last, 0)], 0)
    return params.zero_offset_deg + params.handedness * theta


@pytest.mark.parametrize("handedness", [1, -1])
def test_true_angle_matches_direct_superposition(handedness: int, rng: np.random.Generator):
    params = ShaftParams(zero_offset_deg=float(rng.uniform(-2, 2)), handedness=handedness)
    t_k = trapezoid_step_times(1600, 3200.0, 160_000.0)
    t_k = np.concatenate([t_k, 0.9 + t_k[:400]])  # and a second move back, 400 steps
    d_k = np.concatenate([np.ones(1600), -np.ones(400)]).astype(np.int8)
    shaft = Shaft(params, start_usteps=37)
    # Fed in uneven batches, as the controller drains its step log.
    cuts = np.sort(rng.choice(t_k.size, 7, replace=False))
    for t_part, d_part in zip(np.split(t_k, cuts), np.split(d_k, cuts), strict=True):
        shaft.add_steps(t_part, d_part)
    t = np.sort(rng.uniform(0, 2.0, 500))
    want = brute_force_angle(params, 37, t_k, d_k.astype(float), t)
    # Both are exact closed forms of the same sum in float64; 1e-9 deg is rounding, far below
    # the 0.028° microstep.
    np.testing.assert_allclose(shaft.true_angle_deg(t), want, atol=1e-9)


def test_settled_angle_is_target_plus_static_errors():
    params = ShaftParams()
    shaft = Shaft(params)
    t_k = trapezoid_step_times(1600, 3200.0, 160_000.0)
    shaft.add_steps(t_k, np.ones(t_k.size))
    settled = shaft.true_angle_deg(t_k[-1] + 0.5)
    # At 45°: 6.25 electrical cycles, so e = 0.04·sin(π/2) + 0.02·sin(π) = 0.04°, and friction
    # leaves the rotor 0.02° short of a + approach.
    assert settled == pytest.approx(45.0 + 0.04 - 0.02, abs=1e-9)
    # §5.1: the ringing after a 45° move is of the order of 0.01°, and gone 2 % after ~51 ms.
    ring = shaft.true_angle_deg(t_k[-1] + np.linspace(0, 0.3, 3001)) - settled
    assert 0.003 < np.abs(ring).max() < 0.05
    assert np.abs(ring[np.searchsorted(np.linspace(0, 0.3, 3001), 0.06):]).max() < 0.02 * 0.05


def test_step_train_past_pullout_speed_loses_steps():
    params = ShaftParams(max_speed_dps=180.0)
    shaft = Shaft(params)
    slow = np.arange(1, 201) / 3200.0  # 90 °/s: follows
    assert shaft.add_steps(slow, np.ones(200)) == 0
    fast = slow[-1] + np.arange(1, 401) / 12_800.0  # 360 °/s: twice the pull-out speed
    lost = shaft.add_steps(fast, np.ones(400))
    assert lost >= 390  # all but the first few of the window, which still average below 180 °/s
    assert shaft.position_usteps == 600 - lost


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="handedness"):
        ShaftParams(handedness=0)
    shaft = Shaft()
    shaft.add_steps(np.array([1.0]), np.array([1]))
    with pytest.raises(ValueError, match="t_s"):
        shaft.add_steps(np.array([0.5]), np.array([1]))
