"""One clock interface for every link and source, so a bench can run on real or virtual time.

Timestamps the project records are host wall-clock nanoseconds (``time.time_ns()``, the clock pcap
and the kernel's socket timestamps use); intervals are measured on the monotonic clock (DESIGN.md,
"Threads and time"). A driver never calls ``time`` itself for either: it asks the :class:`Clock` it
was given, so the simulator can hand every device and the capture sequence one clock whose time it
advances itself instead of sleeping.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

__all__ = ["SYSTEM_CLOCK", "Clock", "ManualClock", "SystemClock"]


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


class ManualClock:
    """Virtual time: the clock moves only when :meth:`sleep` or :meth:`advance_ns` moves it.

    The scheduler hook: each advance first runs every function given to :meth:`on_advance`, in
    the order given, with the new monotonic time (ns), so simulated devices catch up to that
    instant (send what they would have sent by then) before the sleeper resumes. A hook must not
    move the clock itself (``RuntimeError``): time has one owner.

    Parameters
    ----------
    time_ns : wall-clock time at the start, ns since the epoch (default: the host's now, so
        recorded stamps look like a real session's).
    monotonic_ns : monotonic time at the start, ns.
    """

    def __init__(self, *, time_ns: int | None = None, monotonic_ns: int = 0) -> None:
        self._wall0_ns = time.time_ns() if time_ns is None else int(time_ns)
        self._mono0_ns = int(monotonic_ns)
        self._elapsed_ns = 0
        self._hooks: list[Callable[[int], None]] = []
        self._lock = threading.RLock()
        self._in_hook = False

    def time_ns(self) -> int:
        return self._wall0_ns + self._elapsed_ns

    def monotonic_ns(self) -> int:
        return self._mono0_ns + self._elapsed_ns

    def sleep(self, seconds: float) -> None:
        """Advance by ``seconds`` (rounded up to a whole ns; nothing for ``seconds`` <= 0)."""
        if seconds > 0:
            self.advance_ns(math.ceil(seconds * 1e9))

    def advance_ns(self, dt_ns: int) -> None:
        """Advance by ``dt_ns`` >= 0 and run the hooks with the new monotonic time.

        Raises ``ValueError`` for a negative step and ``RuntimeError`` from inside a hook.
        """
        if dt_ns < 0:
            raise ValueError(f"dt_ns: {dt_ns!r} is negative; a clock never runs backwards")
        with self._lock:
            if self._in_hook:
                raise RuntimeError("a clock hook tried to move the clock")
            self._elapsed_ns += int(dt_ns)
            now = self.monotonic_ns()
            self._in_hook = True
            try:
                for hook in list(self._hooks):
                    hook(now)
            finally:
                self._in_hook = False

    def on_advance(self, hook: Callable[[int], None]) -> None:
        """Call ``hook(monotonic_ns)`` after every advance (see the class docstring)."""
        with self._lock:
            self._hooks.append(hook)
