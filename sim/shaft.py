"""The simulated polarizer shaft: where the film's transmission axis really is over time.

The controller's step pulses are the input; the output is the TRUE optical angle the camera sees
(``../shared/specs/physics.md`` §5). Three effects sit between a step count and that angle:

Dynamics (§5.1). Near an equilibrium a hybrid stepper is a torsional spring, so the rotor follows
the commanded microstep position through a damped second-order system of natural frequency
``f_n`` and damping ratio ``ζ``. Each step of size Δ at time t_k adds Δ·h(t − t_k) to the angle,
where h is the unit step response

    h(τ) = 1 − e^{−ζωτ} [cos(ω_d τ) + ζ/√(1−ζ²) sin(ω_d τ)],   ω = 2π f_n,  ω_d = ω √(1−ζ²).

So the rotor lags the count while moving and rings after a move. Written with λ = −ζω + iω_d, the
sum over all steps is one complex state S carried from step to step (no window, no per-query sum);
its residue older than ``settled_after_s`` (25 decay times) is below 1e-10 of a microstep.

Static errors (§5.2). On top of the dynamic angle θ: the microstep non-linearity
e(θ) = a₁ sin(2πθ/7.2°) + a₂ sin(4πθ/7.2°), and a friction offset of fixed size that lags the last
direction of motion (the rotor stops short of the commanded position).

Mounting (§0). θ_axis = θ₀ + s·θ_shaft, with the mechanical zero offset θ₀ and handedness s.

Pull-out (speed and acceleration limits). A step train faster than ``max_speed_dps`` or changing
speed faster than ``max_accel_dps2`` (both estimated over a window of steps, so the timer
quantisation of single intervals does not count) exceeds the motor's torque: those steps are lost,
the rotor does not follow them and the controller's count no longer matches the shaft.

The shaft coordinate is microsteps from the home flag (which trips at 0), in the motor's positive
direction. Angles here are degrees, not wrapped.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from drivers.polarizer_protocol import DEG_PER_USTEP

log = logging.getLogger(__name__)

_PULLOUT_WINDOW = 8  # steps over which speed and acceleration are estimated
_BLOCK_S = 1.0  # span of one reference block of the ringing sum, seconds


@dataclass(frozen=True)
class ShaftParams:
    """Mechanics of the mount, defaults from physics.md §7 ``[stepper]`` and ``[polarizer]``.

    zero_offset_deg : θ₀, degrees from the home flag to the film's transmission axis.
    handedness : s, +1 or −1: which way the axis turns for a positive step.
    natural_freq_hz : f_n of rotor + holder on the stepper's stiffness, Hz.
    damping_ratio : ζ, dimensionless, 0 < ζ < 1.
    microstep_err_deg : (a₁, a₂) amplitudes of the non-linearity's two harmonics, degrees.
    electrical_cycle_deg : period of that non-linearity (4 full steps), degrees.
    friction_offset_deg : how far the rotor stops short of the count, degrees.
    max_speed_dps : pull-out speed, degrees per second.
    max_accel_dps2 : pull-out acceleration, degrees per second squared.
    """

    zero_offset_deg: float = 0.0
    handedness: int = 1
    natural_freq_hz: float = 125.0
    damping_ratio: float = 0.1
    microstep_err_deg: tuple[float, float] = (0.04, 0.02)
    electrical_cycle_deg: float = 7.2
    friction_offset_deg: float = 0.02
    max_speed_dps: float = 1080.0
    max_accel_dps2: float = 50_000.0

    def __post_init__(self) -> None:
        if self.handedness not in (1, -1):
            raise ValueError(f"handedness: {self.handedness!r} is not +1 or -1")
        if not 0.0 < self.damping_ratio < 1.0:
            raise ValueError(f"damping_ratio: {self.damping_ratio!r} is not in (0, 1)")
        for name in ("natural_freq_hz", "electrical_cycle_deg", "max_speed_dps", "max_accel_dps2"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name}: {getattr(self, name)!r} must be > 0")

    @property
    def settled_after_s(self) -> float:
        """Age after which a step's ringing is negligible (25 decay times), seconds."""
        return 25.0 / (self.damping_ratio * 2.0 * math.pi * self.natural_freq_hz)


class _Growing:
    """A 1-D array that grows at the end with amortised O(1) appends."""

    def __init__(self, dtype: type | np.dtype) -> None:
        self._buf = np.zeros(1024, dtype=dtype)
        self._n = 0

    @property
    def view(self) -> np.ndarray:
        return self._buf[: self._n]

    def extend(self, values: np.ndarray) -> None:
        need = self._n + values.size
        if need > self._buf.size:
            grown = np.zeros(max(need, 2 * self._buf.size), dtype=self._buf.dtype)
            grown[: self._n] = self._buf[: self._n]
            self._buf = grown
        self._buf[self._n : need] = values
        self._n = need


class Shaft:
    """The rotor and film, fed with step edges, asked for their true angle at any past time.

    Parameters
    ----------
    params : the mechanics.
    start_usteps : where the rotor rests before the first step, microsteps from the home flag.
    """

    def __init__(self, params: ShaftParams | None = None, *, start_usteps: int = 0) -> None:
        self.params = params or ShaftParams()
        self.start_usteps = int(start_usteps)
        # Fed a millisecond at a time for hours: arrays that grow by doubling, not by copying.
        self._track_t = _Growing(float)  # accepted step times, seconds, non-decreasing
        self._track_dir = _Growing(np.int8)  # their directions, ±1
        self._track_pos = _Growing(np.int64)  # position after each step, µsteps
        self._track_state = _Growing(complex)  # ringing sum S_j after each step
        self._recent_t_s = np.zeros(0)  # the last commanded steps, for the pull-out window
        self._recent_dir = np.zeros(0, dtype=np.int8)
        self.lost_steps = 0

    @property
    def _t_s(self) -> np.ndarray:
        return self._track_t.view

    @property
    def _dir(self) -> np.ndarray:
        return self._track_dir.view

    @property
    def _pos(self) -> np.ndarray:
        return self._track_pos.view

    @property
    def _state(self) -> np.ndarray:
        return self._track_state.view

    @property
    def position_usteps(self) -> int:
        """Where the rotor's step count has got to (after every accepted step), microsteps."""
        return int(self._pos[-1]) if self._pos.size else self.start_usteps

    def add_steps(self, t_s: np.ndarray, direction: np.ndarray) -> int:
        """Feed step edges the controller emitted, in time order, after all earlier ones.

        Parameters
        ----------
        t_s : ndarray of shape (N,), float, seconds on the bench clock.
        direction : ndarray of shape (N,), ±1 (int), the DIR line at each edge.

        Returns
        -------
        int : how many of them the rotor lost (pull-out).
        """
        t_s = np.asarray(t_s, dtype=float)
        direction = np.sign(np.asarray(direction)).astype(np.int8)
        if t_s.shape != direction.shape or t_s.ndim != 1:
            raise ValueError(f"t_s and direction: shapes {t_s.shape} and {direction.shape} differ")
        if t_s.size == 0:
            return 0
        if np.any(np.diff(t_s) < 0) or (self._t_s.size and t_s[0] < self._t_s[-1]):
            raise ValueError("t_s: step times must not go back in time")
        lost = self._pullout(t_s, direction)
        keep_t, keep_dir = t_s[~lost], direction[~lost]
        pos = self.position_usteps + np.cumsum(keep_dir, dtype=np.int64)
        state = self._ringing_state(keep_t, keep_dir.astype(float))
        self._track_state.extend(state)
        self._track_t.extend(keep_t)
        self._track_dir.extend(keep_dir)
        self._track_pos.extend(pos)
        n_lost = int(lost.sum())
        if n_lost:
            self.lost_steps += n_lost
            log.warning("shaft lost %d steps (pull-out): too fast for the mount", n_lost)
        return n_lost

    def _pullout(self, t_s: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Which of the new steps exceed the speed or acceleration limit (bool mask)."""
        w = _PULLOUT_WINDOW
        all_t = np.concatenate([self._recent_t_s, t_s])
        all_dir = np.concatenate([self._recent_dir, direction])
        n_old = self._recent_t_s.size
        self._recent_t_s, self._recent_dir = all_t[-2 * w :], all_dir[-2 * w :]
        lost = np.zeros(all_t.size, dtype=bool)
        if all_t.size > w:
            span_s = all_t[w:] - all_t[:-w]
            same_dir = np.abs(np.convolve(all_dir, np.ones(w + 1), mode="valid")) == w + 1
            with np.errstate(divide="ignore"):
                v_dps = np.where(span_s > 0, w * DEG_PER_USTEP / span_s, np.inf)
            v_dps = np.where(same_dir, v_dps, 0.0)  # a reversal starts from rest
            lost[w:] = v_dps > self.params.max_speed_dps
            if v_dps.size > w:
                dv = np.abs(v_dps[w:] - v_dps[:-w])
                dt = all_t[2 * w :] - all_t[w:-w]
                with np.errstate(divide="ignore", invalid="ignore"):
                    a_dps2 = np.where(dt > 0, dv / dt, 0.0)
                lost[2 * w :] |= np.isfinite(v_dps[w:]) & (a_dps2 > self.params.max_accel_dps2)
        return lost[n_old:]

    def steps(self) -> tuple[np.ndarray, np.ndarray]:
        """The steps the rotor followed: (t_s float (N,), seconds; direction int8 (N,), ±1)."""
        return self._t_s.copy(), self._dir.copy()

    def count_usteps(self, t_s: np.ndarray | float) -> np.ndarray:
        """The rotor's step count at bench time(s) ``t_s``: int64 array of the same shape."""
        t = np.asarray(t_s, dtype=float)
        idx = np.searchsorted(self._t_s, t, side="right")
        pos = np.concatenate([[self.start_usteps], self._pos])
        return pos[idx]

    def shaft_angle_deg(self, t_s: np.ndarray | float) -> np.ndarray:
        """Mechanical shaft angle from the home flag with dynamics and static errors, degrees."""
        p = self.params
        t = np.asarray(t_s, dtype=float)
        flat = t.ravel()
        dyn_usteps = self.count_usteps(flat).astype(float) - self._lag_usteps(flat)
        theta = dyn_usteps * DEG_PER_USTEP
        phase = 2.0 * math.pi * theta / p.electrical_cycle_deg
        theta = theta + p.microstep_err_deg[0] * np.sin(phase) + p.microstep_err_deg[1] * np.sin(
            2.0 * phase
        )
        last = np.searchsorted(self._t_s, flat, side="right") - 1
        last_dir = np.where(last >= 0, self._dir[np.maximum(last, 0)] if self._dir.size else 0, 0)
        theta = theta - p.friction_offset_deg * last_dir
        return theta.reshape(t.shape)

    def true_angle_deg(self, t_s: np.ndarray | float) -> np.ndarray:
        """The film's transmission axis θ₀ + s·θ_shaft at bench time(s) ``t_s``, degrees."""
        p = self.params
        return p.zero_offset_deg + p.handedness * self.shaft_angle_deg(t_s)

    def _ringing_state(self, t_s: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """S_j = Σ_{k≤j} d_k e^{λ(t_j − t_k)} at each new step, carried on from the last one.

        Evaluated as e^{λ(t_j − r)} Σ d_k e^{−λ(t_k − r)} against a reference r per block of at
        most ``_BLOCK_S`` seconds, so the exponentials stay far from overflow.
        """
        lam = self._lambda
        out = np.empty(t_s.size, dtype=complex)
        carry = self._state[-1] if self._state.size else 0j
        t_carry = self._t_s[-1] if self._t_s.size else (t_s[0] if t_s.size else 0.0)
        block = np.floor((t_s - t_s[0]) / _BLOCK_S).astype(np.int64) if t_s.size else t_s
        edges = np.flatnonzero(np.diff(block)) + 1
        for sl_start, sl_end in zip(
            np.concatenate([[0], edges]), np.concatenate([edges, [t_s.size]]), strict=True
        ):
            tb = t_s[sl_start:sl_end]
            ref = tb[0]
            acc = np.cumsum(direction[sl_start:sl_end] * np.exp(-lam * (tb - ref)))
            acc = acc + carry * np.exp(lam * (ref - t_carry))
            out[sl_start:sl_end] = np.exp(lam * (tb - ref)) * acc
            carry, t_carry = out[sl_end - 1], tb[-1]
        return out

    @property
    def _lambda(self) -> complex:
        p = self.params
        omega = 2.0 * math.pi * p.natural_freq_hz
        return complex(-p.damping_ratio * omega, omega * math.sqrt(1.0 - p.damping_ratio**2))

    def _lag_usteps(self, t: np.ndarray) -> np.ndarray:
        """Σ_k d_k (1 − h(t − t_k)) = Re[(1 − iζ/√(1−ζ²)) S_j e^{λ(t − t_j)}], µsteps."""
        if self._t_s.size == 0 or t.size == 0:
            return np.zeros(t.size)
        zeta = self.params.damping_ratio
        j = np.searchsorted(self._t_s, t, side="right") - 1
        jj = np.maximum(j, 0)
        # Past the settling time the factor is below 1e-10 µstep; clipping keeps exp finite.
        tau = np.minimum(t - self._t_s[jj], self.params.settled_after_s)
        resid = (1.0 - 1j * zeta / math.sqrt(1.0 - zeta * zeta)) * self._state[jj]
        lag = np.real(resid * np.exp(self._lambda * tau))
        return np.where(j >= 0, lag, 0.0)
