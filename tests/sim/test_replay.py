"""A rendered session replayed on its wires: the same frames, packets and device answers, on one
timeline, and a host that departs from the recording told what it should have sent."""

from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import DriverError
from drivers.pcap import read_udp
from drivers.polarizer_link import read_byte_log
from drivers.session import open_session
from sim.replay import Replay, read_exchanges

REPO = Path(__file__).resolve().parents[2]
SPEED = 2.0


@pytest.fixture(scope="module")
def session(tmp_path_factory, shared_data):
    out = tmp_path_factory.mktemp("replay") / "rendered"
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "sim", "render", "--scene", "open-room", "--seed", "4",
         "--frames-per-angle", "1", "--out", str(out),
         "--cal", str(shared_data / "ml30s" / "ML30S_A1_Default.cal")],
        cwd=REPO, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    return out


def _collect_camera(url: str, n: int, out: list, stop: threading.Event) -> None:
    from drivers.camera import open_camera

    with open_camera(url, timeout_s=30.0) as cam:
        while len(out) < n and not stop.is_set():
            try:
                f = cam.read()
            except DriverError:
                return
            out.append((f.seq, f.t_ns, f.image.copy()))


def _collect_udp(sock: socket.socket, n: int, out: list, stop: threading.Event) -> None:
    sock.settimeout(0.2)
    while len(out) < n and not stop.is_set():
        try:
            data = sock.recv(2048)
        except TimeoutError:
            continue
        out.append((time.time_ns(), data))


def _read_until(fd: int, want: bytes, timeout_s: float) -> tuple[bytes, int]:
    """Bytes from the pty until ``want`` is their end (or ``timeout_s``), and when it ended."""
    got = b""
    deadline = time.monotonic() + timeout_s
    while not got.endswith(want) and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.05)
        if ready:
            got += os.read(fd, 4096)
    return got, time.time_ns()


@pytest.mark.slow
def test_replay_serves_the_recording_on_one_timeline(session):
    s = open_session(session)
    rows = s.camera_index()
    datagrams = list(read_udp(s.path("streams/lidar.pcap")))
    _, exchanges = read_exchanges(s.path("streams/polarizer.jsonl"))
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    rx.bind(("127.0.0.1", 0))
    frames: list = []
    packets: list = []
    answers: list[tuple[int, bytes]] = []  # (when the last byte came, bytes) per exchange
    stop = threading.Event()
    with rx, Replay(session, speed=SPEED, lidar_dest=rx.getsockname(),
                    start_delay_s=0.5) as rep:
        line = rep.start()
        assert set(line) == {"polarizer", "lidar", "camera"}
        threads = [threading.Thread(target=_collect_camera,
                                    args=(line["camera"], len(rows), frames, stop)),
                   threading.Thread(target=_collect_udp,
                                    args=(rx, len(datagrams), packets, stop))]
        for t in threads:
            t.start()
        import tty

        fd = os.open(line["polarizer"], os.O_RDWR | os.O_NOCTTY)
        tty.setraw(fd)
        try:
            for k, ex in enumerate(exchanges):
                if k == 3:  # a departure: answered with the line expected, the log waits
                    os.write(fd, b"@99 MOVE 10.000\n")
                    err, _ = _read_until(fd, b"\r\n", 5.0)
                    want = ex.tx.decode().strip()
                    assert err == f"err@99:1 replay expected '{want}'\r\n".encode()
                os.write(fd, ex.tx)
                answers.append(_read_until(fd, b"".join(d for _, d in ex.replies), 30.0)[::-1])
        finally:
            os.close(fd)
        assert rep.wait(60.0)
        stop.set()
        for t in threads:
            t.join(timeout=10)
        stats = rep.stats()
    # Every device answer, byte for byte, in order.
    for (_, got), ex in zip(answers, exchanges, strict=True):
        assert got == b"".join(d for _, d in ex.replies)
    assert stats["polarizer_departures"] == 1
    # Every frame with its recorded sequence number and its recorded image.
    assert [f[0] for f in frames] == [int(r["seq"]) for r in rows]
    for (_, _, img), r in zip(frames, rows, strict=True):
        np.testing.assert_array_equal(img, s.read_image(f"streams/camera/{r['file']}"))
    # Every datagram, in order.
    assert [p for _, p in packets] == [d.payload for d in datagrams]
    # One timeline: served time ≈ recorded time / speed + one offset, for all three streams.
    # Camera frames carry their served time; packets and device events are timed here on
    # arrival, late by the machine's scheduling (tens of ms at a load of 8 per core). 250 ms
    # between the streams' medians allows for that; streams re-based each on its own (the first
    # event of each at the replay's start) would be off by the 2 s of homing that come before
    # the first frame.
    def offsets(served: list[int], recorded: list[int]) -> np.ndarray:
        return np.asarray(served, float) - np.asarray(recorded, float) / SPEED

    cam = offsets([f[1] for f in frames], [int(r["t_ns"]) for r in rows])
    lid = offsets([t for t, _ in packets], [d.t_ns for d in datagrams])
    done = [(t_done, ex.replies[-1][0]) for (t_done, _), ex in zip(answers, exchanges,
                                                                    strict=True)
            if ex.replies and b"EV:" in ex.replies[-1][1]]
    assert len(done) >= 4  # homing and the moves: their events came on their own time
    pol = offsets([a for a, _ in done], [b for _, b in done])
    meds = [float(np.median(x)) for x in (cam, lid, pol)]
    assert max(meds) - min(meds) < 250e6, meds
    # Within the camera stream, frame spacing is the recorded one / speed but for shifts.
    spacing = np.diff([f[1] for f in frames])
    assert np.median(spacing) == pytest.approx(40e6 / SPEED, abs=1e3)


def test_replay_of_a_folder_that_is_not_a_session_is_exit_2(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "app.cli", "sim", "replay", str(tmp_path)],
                          cwd=REPO, capture_output=True, text=True, timeout=60,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and str(tmp_path) in proc.stderr


def test_byte_log_exchanges_split_the_host_lines_and_keep_every_answer(tmp_path):
    # A tx record holding two lines, a real-time byte, a line split over two records.
    recs = [(1, "rx", "POLCTL banner\r\n"), (2, "tx", "@1 HELLO\n@2 STATUS\n"),
            (3, "rx", "ok@1\r\n"), (4, "rx", "ok@2 <IDLE>\r\n"), (5, "tx", "?"),
            (6, "rx", "<IDLE>\r\n"), (7, "tx", "@3 MO"), (8, "tx", "VE 45.000\n"),
            (9, "rx", "ok@3\r\n"), (10, "rx", "[EV:DONE]\r\n")]
    path = tmp_path / "polarizer.jsonl"
    path.write_text("".join(json.dumps({"t_ns": t, "dir": d, "data": x}) + "\n"
                            for t, d, x in recs))
    assert len(read_byte_log(path)) == len(recs)
    preamble, ex = read_exchanges(path)
    assert preamble == [(1, b"POLCTL banner\r\n")]
    assert [e.tx for e in ex] == [b"@1 HELLO\n", b"@2 STATUS\n", b"?", b"@3 MOVE 45.000\n"]
    assert ex[0].replies == []
    assert ex[1].replies == [(3, b"ok@1\r\n"), (4, b"ok@2 <IDLE>\r\n")]
    assert ex[2].replies == [(6, b"<IDLE>\r\n")]
    assert ex[3].replies == [(9, b"ok@3\r\n"), (10, b"[EV:DONE]\r\n")]
    assert ex[3].t_ns == 8


def test_stamps_frozen_at_the_clock_request_ignore_later_shifts():
    # After the capture asked for the polarizer clock, the timeline may still follow a late
    # host (its shift grows), but what the replay stamps stays on the timeline of the request:
    # a frame and a DONE recorded 123 ms apart stay 123 ms apart, however late the host is.
    from sim.replay import ReplayClock

    clock = ReplayClock(1_000, speed=1.0, start_delay_s=0.0)
    clock.start()
    clock.align(5_000, clock.wall_ns(5_000) + 40_000_000)  # the host connected 40 ms late
    before = clock.stamp_ns(2_000_000_000)
    assert before == clock.wall_ns(2_000_000_000)  # not frozen yet: stamps are wall times
    frozen = clock.freeze_stamps()
    assert frozen == clock.shift_ns
    clock.align(1_000_000_000, clock.wall_ns(1_000_000_000) + 7_000_000)  # late again, 7 ms
    assert clock.shift_ns == frozen + 7_000_000
    assert clock.stamp_ns(2_000_000_000) == before
    assert clock.stamp_ns(2_123_000_000) - clock.stamp_ns(2_000_000_000) == 123_000_000
    assert clock.freeze_stamps() == frozen  # asked again (a reconnect): the same timeline
