"""The real driver against the real firmware core and the simulated shaft, in virtual time.

Ground truth is the simulated shaft (``vc.true_angle_deg``) and its step log: the driver only ever
sees what the firmware reports over the wire.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.errors import DeviceError, DeviceTimeout
from drivers.polarizer import DeviceReset, MoveHandle, MoveStopped, Polarizer
from drivers.polarizer_link import read_byte_log
from drivers.polarizer_protocol import move_duration_s
from sim.controller import VirtualController, VirtualLink
from tests.polarizer.conftest import NEAR_INDEX_USTEPS

SETTLE_S = 0.06  # physics.md §5.4: capture skips 60 ms after a move ends


def wrapped_diff_deg(a: float | np.ndarray, b: float | np.ndarray) -> np.ndarray:
    """a − b folded into [−180, 180) degrees."""
    return (np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0


@pytest.mark.parametrize("order", [(0, 45, 90, 135), (135, 90, 45, 0)])
def test_four_angles_reported_and_true(pol: Polarizer, vc: VirtualController, order: tuple):
    pol.home()
    for target in order:
        reached = pol.move_to(float(target))
        # Issue 4: reported within 0.03° of the target (the device rounds to a 0.028° µstep,
        # so its promise is 0.0141°).
        assert abs(wrapped_diff_deg(reached, target)) <= 0.03
        pol.poll(SETTLE_S)
        true = vc.true_angle_deg(vc.now_s)
        # Issue 4: true within 0.1° of reported; the §5.2 errors add up to at most
        # 0.04 + 0.02 (non-linearity) + 0.02 (friction) = 0.08°.
        assert abs(wrapped_diff_deg(true, reached)) <= 0.1


def test_move_time_matches_the_motion_profile(pol: Polarizer, vc: VirtualController):
    pol.home()
    settings = pol.settings()
    for target, distance in ((45.0, 1600), (135.0, 3200), (130.0, -178), (0.0, -4622)):
        t_before = vc.now_s
        result = pol.start_move(target).wait()
        assert result.distance_usteps == distance
        want_s = move_duration_s(distance, vmax=settings["vmax"], amax=settings["amax"])
        # The device's own measure of the move (µs on its clock, first to last step).
        assert result.device_us * 1e-6 == pytest.approx(want_s, rel=0.10)
        # And the step edges the shaft received (times on the core's clock).
        t_s, direction = vc.shaft.steps()
        mine = t_s > t_before
        assert int(direction[mine].sum()) == distance
        assert t_s[mine][-1] - t_before == pytest.approx(want_s, rel=0.10)


def approach_from_below(pol: Polarizer, target: float) -> float:
    """Reach ``target`` with a + move, so friction (§5.2) always leaves the same offset."""
    pol.move_to((target - 10.0) % 360.0)
    return pol.move_to(target)


def test_calibration_brings_an_offset_film_onto_target(rng: np.random.Generator):
    theta0 = float(rng.uniform(-2.0, 2.0))  # physics.md §5.2: draw θ0 in ±2°
    vc = VirtualController(zero_offset_deg=theta0, seed=11, rest_usteps=NEAR_INDEX_USTEPS)
    pol = Polarizer.from_transport(VirtualLink(vc))
    pol.set_setting("zero", -theta0)  # optical 0° is θ0 before the index
    pol.home()
    targets = (0.0, 45.0, 90.0, 135.0)
    measured = {}
    for target in targets:  # closed loop: the "laser sensor" reads the true axis
        approach_from_below(pol, target)
        pol.poll(SETTLE_S)
        measured[target] = vc.true_angle_deg(vc.now_s)
    pol.set_calibration({t: float(wrapped_diff_deg(t, measured[t])) for t in targets})
    assert pol.calibration() == pytest.approx(
        {t: round(float(wrapped_diff_deg(t, measured[t])), 3) for t in targets}, abs=1e-9)
    for target in targets:
        reached = approach_from_below(pol, target)
        pol.poll(SETTLE_S)
        true = vc.true_angle_deg(vc.now_s)
        # Corrected, the axis lands on the target but for two roundings to a microstep (the
        # measured position and the corrected one, ±0.0141° each) and the change of the §5.2
        # non-linearity over the correction (slope ≤ 0.07°/° × ≤ 0.08° ≈ 0.006°): 0.035°.
        assert abs(wrapped_diff_deg(true, target)) < 0.035
        assert abs(wrapped_diff_deg(true, reached)) <= 0.1
    pol.close()
    vc.close()


def test_not_homed_after_power_on_and_moves_refused(pol: Polarizer):
    status = pol.status()
    assert not status.homed and status.deg is None
    with pytest.raises(DeviceError) as exc:
        pol.move_to(45.0)
    assert exc.value.code == 9 and "not homed" in str(exc.value)


def test_reset_mid_move_is_an_error_and_device_stays_unhomed(pol: Polarizer,
                                                              vc: VirtualController):
    pol.home()
    boot = pol.identity.boot_count
    handle = pol.start_move(90.0)
    pol.poll(0.3)
    vc.reset()
    with pytest.raises(DeviceReset, match="reset"):
        handle.wait()
    assert pol.reset_seen
    pol.connect()  # the host reconnects: state comes from the device
    assert pol.reset_seen and pol.identity.boot_count == boot + 1
    status = pol.status()
    assert not status.homed and status.deg is None and not status.moving
    with pytest.raises(DeviceError, match="not homed"):
        pol.move_to(45.0)
    pol.home()
    assert pol.move_to(45.0) == 45.0


class DropFirstReply:
    """A transport that loses the device's first reply carrying ``tag`` (a lost USB IN packet)."""

    def __init__(self, inner: VirtualLink, needle: bytes) -> None:
        self.inner = inner
        self.needle = needle
        self.dropped = b""
        self.port = inner.port
        self.virtual_time = True

    def write(self, data: bytes) -> None:
        self.inner.write(data)

    def read(self, timeout_s: float) -> bytes:
        data = self.inner.read(timeout_s)
        if not self.dropped and self.needle in data:
            start = data.index(self.needle)
            end = data.index(b"\n", start) + 1
            self.dropped = data[start:end]
            data = data[:start] + data[end:]
        return data

    def sleep(self, dt_s: float) -> None:
        self.inner.sleep(dt_s)

    def monotonic_s(self) -> float:
        return self.inner.monotonic_s()

    def close(self) -> None:
        self.inner.close()


def test_retried_move_is_not_executed_twice(vc: VirtualController):
    pol = Polarizer.from_transport(VirtualLink(vc))
    pol.home()
    # The next tag the driver uses is for MOVE: lose its reply, so the driver sends it again.
    lossy = DropFirstReply(VirtualLink(vc), b"ok@%d " % (next(pol._tags) + 1))
    pol.link = lossy
    t_before = vc.now_s
    result = pol.start_move(180.0).wait()  # 6400 µsteps, 2.02 s: still running at the retry
    assert lossy.dropped.startswith(b"ok@") and b"steps=6400" in lossy.dropped
    assert result.reached_deg == 180.0
    t_s, direction = vc.shaft.steps()
    mine = t_s > t_before
    assert int(direction[mine].sum()) == 6400  # one move of 6400 µsteps, not two
    want_s = move_duration_s(6400, vmax=3200.0, amax=160_000.0)
    # Not restarted by the retry (0.5 s in): the last step comes T after the command, give or
    # take the 1 ms until the MCU's next main-loop pass picks the line up.
    assert t_s[mine][-1] - t_before == pytest.approx(want_s, abs=0.002)
    pol.close()


def test_same_move_twice_while_running_is_one_move(pol: Polarizer, vc: VirtualController):
    pol.home()
    first = pol.start_move(90.0)
    pol.poll(0.2)
    second = pol.start_move(90.0)  # the device answers dup=1: the same move goes on
    assert second is first
    with pytest.raises(DeviceError) as exc:  # a different target while moving: STOP first
        pol.start_move(30.0)
    assert exc.value.code == 10 and "busy" in str(exc.value)
    assert first.wait().reached_deg == 90.0  # and the running move was not disturbed


def test_stop_ends_the_move_early(pol: Polarizer):
    pol.home()
    handle = pol.start_move(180.0)
    pol.poll(0.5)
    pol.stop()
    with pytest.raises(MoveStopped):
        handle.wait()
    status = pol.status()
    assert status.homed and status.deg is not None and 0.0 < status.deg < 180.0


def test_completion_callback_and_angle_stream(pol: Polarizer, vc: VirtualController):
    pol.home()
    assert pol.stream(50) == 50
    done: list[MoveHandle] = []
    pol.start_move(45.0, on_done=done.append)
    pol.poll(0.8)
    assert len(done) == 1 and done[0].result is not None and done[0].result.reached_deg == 45.0
    reports = pol.reports()
    # 50 Hz for 0.8 s: 40 frames; the edges may add or drop one each.
    assert 38 <= len(reports) <= 42
    device_ms = np.array([r.device_ms for r in reports])
    assert np.all(np.diff(device_ms) == 20)
    deg = np.array([r.deg for r in reports])
    moving = np.array([r.moving for r in reports])
    assert np.all(np.diff(deg) >= 0) and deg[-1] == 45.0 and moving.any() and not moving[-1]
    # Each streamed angle is the step count at that device time: the shaft's count agrees to a
    # microstep (the frame is built within one main-loop pass, 1 ms, of its time stamp).
    t0_s = vc.now_s - pol.last_status.device_ms * 1e-3
    count = vc.shaft.count_usteps(t0_s + device_ms * 1e-3) * 0.028125
    assert np.all(np.abs(count - deg) <= 0.03 + 90.0 * 1e-3)


def test_byte_log_holds_every_exchange(vc: VirtualController, tmp_path):
    from drivers.polarizer_link import ByteLog

    path = tmp_path / "polarizer.jsonl"
    pol = Polarizer.from_transport(VirtualLink(vc), byte_log=ByteLog(path))
    pol.home()
    pol.move_to(45.0)
    pol.close()
    records = read_byte_log(path)
    tx = b"".join(d for _, k, d in records if k == "tx")
    rx = b"".join(d for _, k, d in records if k == "rx")
    assert b"HELLO\n" in tx and b"HOME\n" in tx and b"MOVE 45.000\n" in tx
    # The power-on banner (the device reset before the host came) and the answer to HELLO.
    assert rx.count(b"POLCTL ") == 2 and b"[EV:HOMED" in rx and b"[EV:DONE deg=45.000" in rx
    t_ns = [t for t, _, _ in records]
    assert t_ns == sorted(t_ns)


def test_silent_device_times_out_naming_the_port(vc: VirtualController):
    link = VirtualLink(vc)
    pol = Polarizer(link, timeout_s=0.2, retries=1)

    class Mute(VirtualLink):
        def read(self, timeout_s: float) -> bytes:
            super().read(timeout_s)
            return b""

    pol.link = Mute(vc)
    # The message counts every send: it used to give one wait (0.2 s) for three of them.
    with pytest.raises(DeviceTimeout, match=r"virtual:.*HELLO \(sent 2 times, 0\.2 s each\)"):
        pol.connect()


def test_oversized_calibration_table_is_refused_before_the_old_one_is_cleared(pol: Polarizer):
    # The device holds 8 entries: a 9-entry table used to clear the old one, write 8 and fail on
    # the ninth, leaving neither table.
    pol.set_calibration({0.0: 0.01, 90.0: -0.02})
    with pytest.raises(ValueError, match="9 entries"):
        pol.set_calibration({float(t): 0.0 for t in range(0, 360, 40)})
    assert pol.calibration() == {0.0: 0.01, 90.0: -0.02}
