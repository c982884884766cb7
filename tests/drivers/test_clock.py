"""The system clock satisfies the one clock interface and its two clocks advance together."""

from __future__ import annotations

from drivers.clock import SYSTEM_CLOCK, Clock


def test_system_clock_is_a_clock_whose_wall_and_monotonic_advance_together() -> None:
    assert isinstance(SYSTEM_CLOCK, Clock)
    w0, m0 = SYSTEM_CLOCK.time_ns(), SYSTEM_CLOCK.monotonic_ns()
    SYSTEM_CLOCK.sleep(0.02)
    dw, dm = SYSTEM_CLOCK.time_ns() - w0, SYSTEM_CLOCK.monotonic_ns() - m0
    assert dm >= 20_000_000
    assert abs(dw - dm) < 5_000_000  # 5 ms: an NTP slew cannot move the wall clock more
