"""Virtual time: one bench clock that every simulated device and the capture sequence share.

A :class:`VirtualClock` satisfies ``drivers.clock.Clock``: ``time_ns()`` is the host wall clock of
the bench's start plus bench time, ``monotonic_ns()`` likewise on the monotonic clock, and
``sleep(s)`` advances bench time instead of waiting. Devices register as participants; advancing
the clock runs each of them up to the new bench time, in registration order (the polarizer
controller first, so the camera and the LiDAR see the shaft where it has been). Nothing happens
between calls: a reader that would wait (a serial read, a frame read) advances the clock until
what it waits for is there or its timeout has passed on the bench clock.

Bench time is kept in whole microseconds, the firmware core's resolution.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Protocol

log = logging.getLogger(__name__)

__all__ = ["Participant", "VirtualClock"]


class Participant(Protocol):
    """A device driven by the bench clock."""

    def advance_us(self, t_us: int) -> None:
        """Run up to bench time ``t_us`` (µs from the bench's start; never backwards)."""
        ...


class VirtualClock:
    """Bench time for every device of one simulated bench (a ``drivers.clock.Clock``).

    Parameters
    ----------
    wall_t0_ns, mono_t0_ns : host wall-clock and monotonic ns of bench time 0; default now.
    """

    def __init__(self, *, wall_t0_ns: int | None = None, mono_t0_ns: int | None = None) -> None:
        self.wall_t0_ns = time.time_ns() if wall_t0_ns is None else int(wall_t0_ns)
        self.mono_t0_ns = time.monotonic_ns() if mono_t0_ns is None else int(mono_t0_ns)
        self._now_us = 0
        self._parts: list[Participant] = []
        self._at: list[tuple[int, Callable[[], None]]] = []  # (bench µs, action), sorted
        self._advancing = False

    # -- the Clock protocol --------------------------------------------------------------------
    def time_ns(self) -> int:
        return self.wall_t0_ns + self._now_us * 1000

    def monotonic_ns(self) -> int:
        return self.mono_t0_ns + self._now_us * 1000

    def sleep(self, seconds: float) -> None:
        self.advance_us(self._now_us + (math.ceil(seconds * 1e6) if seconds > 0 else 0))

    # -- bench time ----------------------------------------------------------------------------
    @property
    def now_us(self) -> int:
        return self._now_us

    @property
    def now_s(self) -> float:
        return self._now_us * 1e-6

    @property
    def offset_ns(self) -> int:
        """Host wall clock minus monotonic clock at the bench's start, ns."""
        return self.wall_t0_ns - self.mono_t0_ns

    def host_ns(self, t_s: float) -> int:
        """Host wall-clock ns of bench time ``t_s`` seconds."""
        return self.wall_t0_ns + round(t_s * 1e9)

    def add(self, participant: Participant) -> None:
        """Drive ``participant`` from now on; it is first brought up to the current time."""
        participant.advance_us(self._now_us)
        self._parts.append(participant)

    def remove(self, participant: Participant) -> None:
        if participant in self._parts:
            self._parts.remove(participant)

    def at(self, t_s: float, action: Callable[[], None]) -> None:
        """Run ``action()`` once bench time reaches ``t_s`` (a fault to inject, a stop)."""
        t_us = round(t_s * 1e6)
        self._at.append((t_us, action))
        self._at.sort(key=lambda item: item[0])

    def advance_us(self, t_us: int) -> None:
        """Bring every participant to bench time ``t_us``, running scheduled actions on the way."""
        if self._advancing:
            # A participant that reads another device's clock while being advanced must not
            # advance it again from inside: time moves in one place only.
            raise RuntimeError("the bench clock was advanced from inside an advance")
        end_us = max(self._now_us, int(t_us))
        self._advancing = True
        try:
            while self._at and self._at[0][0] <= end_us:
                when, action = self._at.pop(0)
                self._run_to(max(when, self._now_us))
                self._advancing = False
                try:
                    action()
                finally:
                    self._advancing = True
            self._run_to(end_us)
        finally:
            self._advancing = False

    def _run_to(self, t_us: int) -> None:
        for part in self._parts:
            part.advance_us(t_us)
        self._now_us = t_us
