"""The driver over a real pty against the simulated controller in real time: unplug and reset.

The pty server is what ``polarfuse sim controller`` runs; the driver opens it with pyserial, as it
opens the CDC port of the real board.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import LinkLost
from drivers.polarizer import Polarizer, Status
from drivers.polarizer_protocol import move_duration_s
from drivers.types import AngleReport
from sim.controller import PtyController, VirtualController
from tests.polarizer.conftest import NEAR_INDEX_USTEPS


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[VirtualController, PtyController]]:
    vc = VirtualController(seed=5, rest_usteps=NEAR_INDEX_USTEPS)
    server = PtyController(vc, tmp_path / "ttyPOL")
    server.start()
    yield vc, server
    server.stop()
    vc.close()


@pytest.fixture
def homed(served) -> Iterator[tuple[VirtualController, PtyController, Polarizer]]:
    """The driver on the served pty, connected and homed."""
    vc, server = served
    pol = Polarizer.open(server.path)
    pol.home(timeout_s=5.0)
    yield vc, server, pol
    pol.close()


def wait_idle(pol: Polarizer, *, timeout_s: float = 5.0) -> Status:
    deadline = time.monotonic() + timeout_s
    while True:
        status = pol.status()
        if not status.moving or time.monotonic() > deadline:
            return status
        time.sleep(0.05)


@pytest.mark.slow
def test_unplug_mid_move_then_reconnect_reads_the_position_back(homed):
    vc, server, pol = homed
    handle = pol.start_move(90.0)
    time.sleep(0.3)
    server.unplug(replug_after_s=0.3)
    with pytest.raises(LinkLost, match=str(server.path)):
        handle.wait(timeout_s=3.0)
    with pytest.raises(LinkLost, match=str(server.path)):
        pol.status()
    pol.reconnect(timeout_s=3.0)
    assert not pol.reset_seen  # same boot, later uptime: only the cable went
    status = wait_idle(pol)
    # The MCU finished the move while unplugged; the driver learns it from the device.
    assert status.homed and not status.moving and status.deg == 90.0
    with server.lock:  # the serving thread advances the shaft
        shaft_usteps = vc.shaft.position_usteps
    assert status.pos_usteps == shaft_usteps == 3200
    pol.stream(20)
    pol.reconnect(timeout_s=1.0)  # a plain reconnect: the stream comes back with it
    pol.reports()
    time.sleep(0.3)
    assert len(pol.reports()) >= 4  # 20 Hz for 0.3 s
    assert pol.move_to(45.0) == 45.0
    assert server.unplugs == 1


@pytest.mark.slow
def test_mcu_reset_mid_move_is_an_error_then_unhomed_until_homed(homed):
    _, server, pol = homed
    boot = pol.identity.boot_count
    handle = pol.start_move(90.0)
    time.sleep(0.3)
    server.reset(replug_after_s=0.3)
    with pytest.raises(LinkLost):  # the link drop, or the reset banner if it came first
        handle.wait(timeout_s=3.0)
    pol.reconnect(timeout_s=3.0)
    assert pol.reset_seen and pol.identity.boot_count == boot + 1
    status = pol.status()
    assert not status.homed and status.deg is None and not status.moving
    assert pol.status().as_dict() == {"deg": None, "moving": False, "homed": False,
                                      "error": None}
    pol.set_setting("vhome", 6400)  # the search goes most of a turn: at 180 °/s, not 45
    pol.home(timeout_s=10.0)
    assert pol.status().homed


@pytest.mark.slow
def test_live_stream_and_completion_callback_on_the_reader_thread(homed):
    _, _, pol = homed
    reports: list[AngleReport] = []
    finished = threading.Event()
    pol.on_angle(reports.append)
    assert pol.stream(50) == 50
    handle = pol.start_move(45.0, on_done=lambda h: finished.set())
    # Non-blocking: the call returned long before the 0.52 s move can have ended.
    assert not handle.done
    assert finished.wait(timeout=3.0) and handle.result is not None
    time.sleep(0.1)
    pol.stream(0)
    deg = np.array([r.deg for r in reports])
    device_ms = np.array([r.device_ms for r in reports])
    # 50 Hz on the device clock while the host was busy elsewhere: none lost on a pty.
    assert len(reports) >= 25 and np.all(np.diff(device_ms) == 20)
    assert np.all(np.diff(deg) >= 0) and deg[-1] == 45.0
    assert any(r.moving for r in reports) and not reports[-1].moving
    t_ns = np.array([r.t_ns for r in reports])
    assert np.all(np.diff(t_ns) >= 0)  # host arrival times, in order


@pytest.mark.slow
def test_a_line_held_up_in_the_server_is_not_acted_on_before_it_was_sent(homed, monkeypatch):
    # A loaded machine can hold the serving thread up after its last pass, while the host writes.
    # The MOVE must reach the MCU at the bench time it is read, not at the stale one of that
    # last pass: else the move ends, by the host's clock, before its planned duration.
    import select as select_module

    import sim.pty_server as pty_server

    real_select = select_module.select
    hold_next, held = threading.Event(), threading.Event()

    class HeldUpSelect:
        @staticmethod
        def select(r: list, w: list, x: list, timeout: float) -> tuple:
            if hold_next.is_set():
                hold_next.clear()
                held.set()
                time.sleep(0.3)  # the serving thread held up; the host writes meanwhile
            return real_select(r, w, x, timeout)

    _, _, pol = homed
    monkeypatch.setattr(pty_server, "select", HeldUpSelect)
    hold_next.set()
    assert held.wait(timeout=2.0)
    time.sleep(0.15)  # the server's last pass is now 0.15 s older than the line
    result = pol.start_move(45.0).wait(timeout_s=3.0)
    want_s = move_duration_s(1600, vmax=3200, amax=160_000)
    # Causality, no tolerance: DONE cannot come sooner than the profile's T after MOVE was sent.
    assert result.elapsed_s >= want_s, result
    assert result.device_us == round(want_s * 1e6)


def test_link_onto_a_users_file_is_refused_and_the_file_kept(tmp_path: Path):
    # The link is replaced on replug and removed on stop: pointed at a regular file, it used to
    # delete it.
    precious = tmp_path / "notes.txt"
    precious.write_text("keep me")
    vc = VirtualController(seed=5)
    try:
        with pytest.raises(ValueError, match=r"notes\.txt: exists and is not a symlink"):
            PtyController(vc, precious)
        with pytest.raises(ValueError, match="no such directory"):
            PtyController(vc, tmp_path / "gone" / "ttyPOL")
        stale = tmp_path / "ttyOLD"
        stale.symlink_to("/dev/pts/nothing")  # left by a killed earlier run: replaced
        server = PtyController(vc, stale)
        server.start()
        assert Path(server.path).resolve() != Path("/dev/pts/nothing")
        server.stop()
    finally:
        vc.close()
    assert precious.read_text() == "keep me"


@pytest.mark.slow
def test_a_callback_that_raises_does_not_stop_the_reader_thread(homed, caplog):
    # It used to kill the reader thread: the move's DONE and every later reply went unread.
    _, _, pol = homed

    def broken(_report: AngleReport) -> None:
        raise RuntimeError("a bug in the caller's callback")

    pol.on_angle(broken)
    pol.stream(50)
    time.sleep(0.1)
    assert pol.move_to(45.0) == 45.0
    assert pol.status().deg == 45.0
    pol.stream(0)
    assert "callback raised" in caplog.text


@pytest.mark.slow
def test_next_move_started_from_a_completion_callback_runs(homed):
    # The callback runs on the reader thread; a command sent from it used to wait for a reply
    # only that thread could read, and time out after three sends.
    vc, server, pol = homed
    second_done = threading.Event()
    chained: list = []

    def next_move(_first: object) -> None:
        chained.append(pol.start_move(90.0, on_done=lambda _h: second_done.set()))

    pol.start_move(45.0, on_done=next_move)
    assert second_done.wait(timeout=3.0)
    assert chained[0].result is not None and chained[0].result.reached_deg == 90.0
    with server.lock:
        assert vc.shaft.position_usteps == 3200  # 90°: both moves ran, each once
