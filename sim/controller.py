"""The simulated polarizer controller: the real firmware core driving a simulated shaft.

Three layers, each usable on its own:

- ``VirtualController``: the core (``sim.core``) and the shaft (``sim.shaft``) on an explicit bench
  clock in seconds. Nothing runs unless ``advance(t_s)`` is called, so a simulated camera can ask
  for the shaft's true angle at any exposure time it has reached.
- ``VirtualLink``: a serial-like transport over a ``VirtualController`` in virtual time; a read
  that would wait advances the bench clock instead of sleeping. The real driver
  (``drivers.polarizer.Polarizer``) runs over it faster than real time.
- ``PtyController``: a ``VirtualController`` served in real time behind a pseudo-terminal, with a
  stable symlink that survives a simulated unplug or MCU reset (``sim.pty_server``).
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, overload

import numpy as np

from drivers.errors import LinkLost
from drivers.polarizer_protocol import USTEPS_PER_REV
from sim.core import FirmwareCore
from sim.shaft import Shaft, ShaftParams

if TYPE_CHECKING:
    from sim.vtime import VirtualClock

log = logging.getLogger(__name__)

_MAX_STEP_US = 1000  # longest single MCU step: its main loop runs at least once a millisecond
_FEED_EVERY_US = 500_000  # bench time between step-log drains into the shaft
_TIME_SLACK_S = 1e-9  # float rounding allowed when asking about "now"


class VirtualController:
    """The firmware core + simulated shaft on an explicit bench clock (seconds from start).

    Parameters
    ----------
    zero_offset_deg : θ₀, the film's transmission axis relative to the home flag, degrees.
    handedness : +1 or −1, which way the axis turns for a positive step.
    seed : draws the chip UID and where the shaft rests at power-on.
    boot_count : the MCU's boot counter at the first power-on (it counts up at each reset).
    shaft : the rest of the mount's mechanics (its offset and handedness are replaced by the
        two arguments above).
    rest_usteps : where the shaft rests at power-on, microsteps from the home flag; None: drawn
        from ``seed`` anywhere on the circle.
    """

    def __init__(
        self,
        *,
        zero_offset_deg: float = 0.0,
        handedness: int = 1,
        seed: int = 0,
        boot_count: int = 1,
        shaft: ShaftParams | None = None,
        rest_usteps: int | None = None,
    ) -> None:
        base = shaft or ShaftParams()
        params = ShaftParams(
            **{**base.__dict__, "zero_offset_deg": zero_offset_deg, "handedness": handedness}
        )
        rng = np.random.default_rng(seed)
        self.uid_seed = int(rng.integers(1, 2**32))
        self.boot_count = int(boot_count)
        # At power-on the mount rests wherever it was left: anywhere on the circle.
        rest = int(rng.integers(0, USTEPS_PER_REV)) if rest_usteps is None else int(rest_usteps)
        # Counted in (−1 rev, 0]: homing searches in +, so the index it finds is shaft 0 and the
        # true angle after homing reads near the reported one rather than a turn away.
        self._shaft = Shaft(params, start_usteps=-((-rest) % USTEPS_PER_REV))
        self._now_us = 0  # the bench clock is kept in whole µs, the core's resolution
        self._core = FirmwareCore()
        self._out: list[bytes] = []
        self._home_at: int | None = None
        self._fed_at_us = 0
        self._emitted_base = self._core.position_usteps()
        self._power_on()

    def _power_on(self) -> None:
        # The core's clock is the caller's (bench µs); the device clock restarts at 0 with the
        # first step after init.
        self._core.init(self.uid_seed, self.boot_count)
        self._sync_home_sensor()
        self._core.step(self._now_us)
        self._collect()

    def _sync_home_sensor(self) -> None:
        # The flag is on the mount (shaft 0); in the MCU's count it sits where the count would read
        # at shaft 0, which moves if the shaft lost steps.
        offset = self._shaft.position_usteps - self._core.position_usteps()
        if offset != self._home_at:
            self._core.set_home_sensor_usteps(-offset)
            self._home_at = offset

    def _collect(self) -> None:
        data = self._core.tx()
        if data:
            self._out.append(data)
        if self._now_us - self._fed_at_us >= _FEED_EVERY_US:
            self._feed_shaft()

    def _feed_shaft(self) -> None:
        # Steps go to the shaft in batches (numpy per call costs more than the core's ms step);
        # the core's step log keeps 65 536 steps, over 3 s at the fastest vmax.
        self._fed_at_us = self._now_us
        t_us, direction = self._core.step_log()
        if t_us.size:
            self._shaft.add_steps(t_us.astype(float) * 1e-6, direction)
            self._sync_home_sensor()

    @property
    def shaft(self) -> Shaft:
        """The simulated shaft, fed with every step emitted up to ``now_s``.

        Steps reach it in batches, so after lost steps (pull-out) the home flag seen by the MCU
        moves up to ``_FEED_EVERY_US`` late.
        """
        self._feed_shaft()
        return self._shaft

    def write(self, data: bytes) -> None:
        """Host → device bytes, arriving at the current bench time."""
        self._core.rx(bytes(data))

    def advance(self, t_s: float) -> None:
        """Run the MCU and the shaft up to bench time ``t_s`` (seconds; never backwards)."""
        if t_s < self.now_s - _TIME_SLACK_S:
            raise ValueError(f"t_s: {t_s!r} is before the bench time reached ({self.now_s!r})")
        self.advance_us(round(t_s * 1e6))

    def advance_us(self, t_us: int) -> None:
        """``advance`` on the bench clock in whole microseconds."""
        end_us = max(self._now_us, int(t_us))
        while self._now_us < end_us:
            self._now_us = min(end_us, self._now_us + _MAX_STEP_US)
            self._core.step(self._now_us)
            self._collect()

    @property
    def now_s(self) -> float:
        """Bench time reached so far, seconds (a whole number of µs)."""
        return self._now_us * 1e-6

    def read(self) -> bytes:
        """Device → host bytes produced so far and not read yet."""
        data = b"".join(self._out)
        self._out.clear()
        return data

    def pending(self) -> int:
        """How many device → host bytes wait to be read."""
        return sum(len(c) for c in self._out)

    @overload
    def true_angle_deg(self, t_s: float) -> float: ...

    @overload
    def true_angle_deg(self, t_s: np.ndarray) -> np.ndarray: ...

    def true_angle_deg(self, t_s: float | np.ndarray) -> float | np.ndarray:
        """The shaft's TRUE optical angle at past bench time(s) ``t_s`` ≤ ``now_s``, degrees.

        With the zero offset, handedness, static errors and ringing of physics.md §5. The angle is
        continuous, not wrapped (a move from 0° to 315° the short way reads −45°): compare it
        modulo 360°, or 180° for the film's axis.
        """
        t = np.asarray(t_s, dtype=float)
        if t.size and float(t.max()) > self.now_s + _TIME_SLACK_S:
            raise ValueError(f"t_s: {float(t.max())!r} is after the bench time {self.now_s!r}")
        angle = self.shaft.true_angle_deg(t)
        return float(angle) if np.ndim(t_s) == 0 else angle

    def emitted_usteps(self) -> int:
        """Step pulses the MCU has emitted since the simulation began, signed."""
        return self._core.position_usteps() - self._emitted_base

    def reset(self) -> None:
        """MCU reset (watchdog, brown-out, reset button): position unknown, homed=0.

        The shaft stays where it is; the boot counter counts up as the flash copy would.
        """
        self._collect()
        self._feed_shaft()
        self.boot_count += 1
        log.info("simulated MCU reset at t=%.6f s (boot %d)", self.now_s, self.boot_count)
        self._power_on()

    def close(self) -> None:
        self._core.close()


class VirtualLink:
    """A serial-like transport over a ``VirtualController`` in virtual time.

    ``read(timeout_s)`` returns what the device has sent; when it has sent nothing, the bench clock
    is advanced in steps of ``poll_s`` until it does or ``timeout_s`` of bench time has passed.
    So a driver's timeouts are bench seconds, and no real time is spent waiting.

    Parameters
    ----------
    controller : the simulated MCU.
    clock : the bench's ``sim.vtime.VirtualClock`` that drives ``controller`` and every other
        device; None: the link advances ``controller`` alone.
    poll_s : bench time between looks at the device while waiting, seconds.
    """

    virtual_time = True

    def __init__(self, controller: VirtualController, *, clock: VirtualClock | None = None,
                 poll_s: float = 1e-3) -> None:
        if not poll_s > 0:
            raise ValueError(f"poll_s: {poll_s!r} must be > 0")
        self.controller = controller
        self.clock = clock
        self.poll_s = poll_s
        self.port = f"virtual:{id(controller):x}"
        self.closed = False

    def write(self, data: bytes) -> None:
        self._check()
        self.controller.write(data)

    def _advance_us(self, t_us: int) -> None:
        if self.clock is not None:
            self.clock.advance_us(t_us)
        else:
            self.controller.advance_us(t_us)

    def read(self, timeout_s: float) -> bytes:
        self._check()
        vc = self.controller
        # At least 1 µs for any positive timeout, so a caller waiting out a remainder finer
        # than the clock's resolution still sees time pass.
        deadline_us = vc._now_us + (math.ceil(timeout_s * 1e6) if timeout_s > 0 else 0)
        poll_us = max(1, round(self.poll_s * 1e6))
        while not vc.pending() and vc._now_us < deadline_us:
            self._advance_us(min(deadline_us, vc._now_us + poll_us))
            self._check()
        return vc.read()

    def sleep(self, dt_s: float) -> None:
        """Let ``dt_s`` of bench time pass (what ``time.sleep`` is on a real link)."""
        vc = self.controller
        self._advance_us(vc._now_us + (math.ceil(dt_s * 1e6) if dt_s > 0 else 0))

    def monotonic_s(self) -> float:
        """The link's clock: bench seconds."""
        return self.controller.now_s

    def unplug(self) -> None:
        """Pull the cable: every later read or write raises ``LinkLost``."""
        self.closed = True

    def _check(self) -> None:
        if self.closed:
            raise LinkLost(f"{self.port}: link closed")

    def close(self) -> None:
        self.closed = True


from sim.pty_server import PtyController  # noqa: E402  (re-exported: the bench imports it here)

__all__ = ["PtyController", "VirtualController", "VirtualLink"]
