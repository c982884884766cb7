"""One clock interface for every link and source, so a bench can run on real or virtual time.

Timestamps the project records are host wall-clock nanoseconds (``time.time_ns()``, the clock pcap
and the kernel's socket timestamps use); intervals are measured on the monotonic clock (DESIGN.md,
"Threads and time"). A driver never calls ``time`` itself for either: it asks the :class:`Clock` it
was given, so the simulator can hand every device and the capture sequence one clock whose time it
advances itself instead of sleeping.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

__all__ = ["SYSTEM_CLOCK", "Clock", "SystemClock"]


@runtime_checkable
class Clock(Protocol):
    """Where a link or source reads the time, and how it waits."""

    def time_ns(self) -> int:
        """Host wall-clock time, ns since the epoch (int)."""
        ...

    def monotonic_ns(self) -> int:
        """A clock that never steps, ns (int); only differences mean anything."""
        ...

    def sleep(self, seconds: float) -> None:
        """Let ``seconds`` pass on this clock (a virtual clock advances instead of waiting)."""
        ...


class SystemClock:
    """The host's own clocks: time.time_ns, time.monotonic_ns and time.sleep."""

    def time_ns(self) -> int:
        return time.time_ns()

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


SYSTEM_CLOCK: Clock = SystemClock()
