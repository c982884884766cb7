"""The polarizer's clock on the host's: a move's end from the device's own stamp, never early."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.device_clock import DRIFT_PPM, DeviceClock, measure
from drivers.clock import SYSTEM_CLOCK
from drivers.polarizer import Polarizer
from sim.controller import PtyController, VirtualController
from tests.polarizer.conftest import NEAR_INDEX_USTEPS

MS = 1_000_000


@pytest.mark.parametrize("true_offset_ns", [0, 1_797_000_000 * 10**9 + 123_456])
@pytest.mark.parametrize("latency_ns", [0, 3 * MS, 40 * MS])
def test_a_mapped_device_time_is_never_before_the_true_one(true_offset_ns, latency_ns) -> None:
    # Ground truth: host = device + true_offset. The device stamps floor(ms); the host reads
    # the reply latency_ns later and measures an offset; later events map no earlier than true.
    dev_ref_ns = 5_432_100_000 + 789_000  # 0.789 ms into a millisecond
    measured = (dev_ref_ns + true_offset_ns + latency_ns) - (dev_ref_ns // MS) * MS
    dc = DeviceClock(1, measured, dev_ref_ns // MS)
    for later_ns in (0, 999_999, 3_000_000_000, 600 * 10**9):
        d_ns = dev_ref_ns + later_ns
        mapped = dc.host_ns(d_ns // MS)
        truth = d_ns + true_offset_ns
        assert mapped >= truth
        # Late by at most the read latency, the two truncations and the drift allowance.
        assert mapped - truth <= latency_ns + 2 * MS + later_ns * DRIFT_PPM // 10**6


def test_a_device_clock_that_wrapped_maps_past_the_wrap() -> None:
    dc = DeviceClock(1, 10**12, (1 << 32) - 10)  # 10 ms before t= wraps to 0
    assert dc.host_ns(5) - dc.host_ns((1 << 32) - 10) == 15 * MS + 15 * DRIFT_PPM


def test_a_bad_reported_clock_is_refused_naming_it() -> None:
    with pytest.raises(ValueError, match="polarizer clock"):
        DeviceClock.from_dict({"boot": 1, "offset_ns": "x", "ref_ms": 0}, measured=False)


def test_a_moves_end_on_the_sim_controller_maps_between_its_start_and_its_read(
        tmp_path: Path) -> None:
    # The firmware core behind a pty in real time: the DONE's t= through the measured mapping
    # is no earlier than sent + the move's own duration (it cannot end sooner) and no later
    # than 50 ms past the host's read of the line (one status round trip on a loaded machine).
    vc = VirtualController(seed=5, rest_usteps=NEAR_INDEX_USTEPS)
    server = PtyController(vc, tmp_path / "ttyPOL")
    server.start()
    try:
        pol = Polarizer.open(server.path)
        pol.home(timeout_s=5.0)
        assert pol.identity is not None
        dc = measure(pol, SYSTEM_CLOCK, boot=pol.identity.boot_count)
        sent = SYSTEM_CLOCK.time_ns()
        res = pol.start_move(45.0).wait(5.0)
        read = SYSTEM_CLOCK.time_ns()
        pol.close()
    finally:
        server.stop()
        vc.close()
    assert res.device_ms is not None and res.device_us > 400_000
    mapped = dc.host_ns(res.device_ms)
    assert sent + res.device_us * 1000 <= mapped <= read + 50 * MS
