"""Live UDP on loopback: a real capture sent from another process, every packet received."""

from __future__ import annotations

import logging
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import DeviceTimeout
from drivers.ml30s import UdpSource, discover, load_calibration, open_source
from drivers.pcap import read_udp

from .conftest import Capture

REPO = Path(__file__).resolve().parents[2]
DEVICE_RATE = 1600  # packets/s of a full-rate ML30S: 160 packets per frame at 10 Hz


def _send(pcap: Path, host: str, port: int, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "tests.lidar.sender", str(pcap), host, str(port), *extra],
        cwd=REPO, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip


def _collect(src: UdpSource, n: int) -> list:
    # The last frame is delivered once the stream has been quiet for a second.
    return [src.read(timeout_s=15) for _ in range(n)]


@pytest.mark.slow
def test_every_packet_received_at_five_times_the_device_rate(a1: Capture, tmp_path: Path):
    cal = load_calibration(a1.cal)
    ref = list(open_source(a1.pcap, cal=cal))
    rec = tmp_path / "rec.pcap"
    t_before = time.time_ns()
    with open_source(0, cal=cal, host="127.0.0.1", record=rec) as src:
        assert src.is_live
        proc = _send(a1.pcap, "127.0.0.1", src.port, "--rate", str(5 * DEVICE_RATE))
        frames = _collect(src, 10)
        out, _ = proc.communicate(timeout=30)
        counters = src.counters()
    t_after = time.time_ns()
    sent, seconds = out.split()
    assert int(sent) == 1600
    assert float(seconds) < 1600 / DEVICE_RATE  # it really ran faster than the device
    assert counters["packets"] == {
        "received": 1600, "missing": 0, "duplicated": 0, "out_of_order": 0, "malformed": 0,
    }  # fmt: skip
    assert counters["datagrams"] == 1600 and counters["frames_dropped"] == 0
    assert [f.complete for f in frames] == [True] * 10
    for got, want in zip(frames, ref, strict=True):
        np.testing.assert_array_equal(got.xyz, want.xyz)
        np.testing.assert_array_equal(got.t_ns, want.t_ns)
    # The recording holds every datagram, stamped by the kernel on arrival.
    recorded = list(read_udp(rec))
    assert [d.payload for d in recorded] == [d.payload for d in read_udp(a1.pcap, port=2368)]
    assert all(t_before <= d.t_ns <= t_after for d in recorded)
    assert {d.dst for d in recorded} == {("127.0.0.1", src.port)}
    assert np.all(np.diff([d.t_ns for d in recorded]) >= 0)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["broadcast", "multicast"])
def test_broadcast_and_multicast_destinations(a1: Capture, mode: str) -> None:
    if mode == "broadcast":
        kw: dict = {}
        dest, extra = "127.255.255.255", ()
    else:
        kw = {"group": "239.255.23.68", "iface": "127.0.0.1"}
        dest, extra = "239.255.23.68", ("--iface", "127.0.0.1")
    with UdpSource(0, **kw) as src:
        proc = _send(a1.pcap, dest, src.port, "--rate", "8000", *extra)
        frames = _collect(src, 10)
        proc.communicate(timeout=30)
        assert src.assembler.totals.received == 1600
    assert sum(f.complete for f in frames) == 10


@pytest.mark.slow
def test_bounded_queue_drops_the_oldest_frames(a1: Capture) -> None:
    with UdpSource(0, host="127.0.0.1", max_frames=2) as src:
        proc = _send(a1.pcap, "127.0.0.1", src.port, "--rate", "8000")
        proc.communicate(timeout=30)
        deadline = time.monotonic() + 10
        while src.assembler.frames_delivered < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        got = [src.read(timeout_s=1), src.read(timeout_s=1)]
        assert src.counters()["frames_dropped"] == 8
    assert [f.frame_id for f in got] == [8, 9]


def test_close_stops_promptly_and_ends_iteration() -> None:
    src = UdpSource(0, host="127.0.0.1")
    seen: list = []
    reader = threading.Thread(target=lambda: seen.extend(src))
    reader.start()
    with pytest.raises(DeviceTimeout, match=str(src.port)):
        src.read(timeout_s=0.3)
    t0 = time.monotonic()
    src.close()
    reader.join(timeout=3)
    assert not reader.is_alive() and seen == []
    assert time.monotonic() - t0 < 2.0


def test_capped_receive_buffer_warns_naming_rmem_max(caplog: pytest.LogCaptureFixture) -> None:
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    with caplog.at_level(logging.WARNING), UdpSource(0, rcvbuf_bytes=4 * rmem_max) as src:
        assert src.rcvbuf_bytes < 4 * rmem_max
    assert "net.core.rmem_max" in caplog.text


def test_buffer_capped_to_less_than_the_request_warns_even_above_half_of_it(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # Linux reads SO_RCVBUF back doubled: a request of 1.5 × rmem_max reads back 2 × rmem_max,
    # more than was asked, though the kernel granted only rmem_max.
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    with caplog.at_level(logging.WARNING), UdpSource(0, rcvbuf_bytes=rmem_max * 3 // 2) as src:
        assert src.rcvbuf_bytes == rmem_max
    assert "net.core.rmem_max" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING), UdpSource(0, rcvbuf_bytes=rmem_max // 2) as src:
        assert src.rcvbuf_bytes == rmem_max // 2  # granted whole: no warning
    assert "rmem_max" not in caplog.text


def test_table_that_does_not_fit_the_packets_ends_the_stream_with_its_error(
    a1: Capture, shared_data: Path
) -> None:
    # The decode error used to strike again while the dying receiver delivered its open frames,
    # so the stream never ended: the reader waited out timeouts for ever, told nothing.
    wrong = load_calibration(shared_data / "ml30s" / "ML30S_A1_downsample_1_2.cal")
    packets = [d.payload for d in read_udp(a1.pcap, port=2368)][:200]  # one frame and a bit
    with UdpSource(0, host="127.0.0.1", cal=wrong) as src:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for p in packets:
                s.sendto(p, ("127.0.0.1", src.port))
                time.sleep(1 / DEVICE_RATE)  # the device's pace: nothing lost on loopback
        with pytest.raises(ValueError, match=r"downsample_1_2\.cal: table has 3200 rows"):
            src.read(timeout_s=5)
        with pytest.raises(ValueError):  # and iterating ends with it too, rather than hanging
            next(iter(src))


@pytest.mark.parametrize("group", ["10.0.0.1", "lidar-group", "239.1.2"])
def test_group_that_is_not_multicast_names_the_option(group: str) -> None:
    # A string that is no address at all used to surface ipaddress's own message, naming neither
    # the option nor what was expected.
    with pytest.raises(ValueError, match=rf"group='{group}': not an IPv4 multicast address"):
        UdpSource(0, group=group)


@pytest.mark.slow
def test_discover_parses_real_heartbeats(shared_data: Path) -> None:
    beats = [
        d.payload
        for name in ("ML30S_A1_downsample_1_4", "ML30SPlus_Default")
        for d in list(read_udp(shared_data / "ml30s" / f"{name}.pcap", port=55000))[:1]
    ]
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()

    def send() -> None:
        time.sleep(0.2)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(2):  # each device beats twice; discovery lists it once
                for b in beats:
                    s.sendto(b, ("127.0.0.1", port))
                s.sendto(b"not a heartbeat", ("127.0.0.1", port))

    t = threading.Thread(target=send)
    t.start()
    found = discover(timeout_s=1.0, port=port, host="127.0.0.1")
    t.join()
    assert [(h.model, h.serial, h.ip, h.data_port) for h in found] == [
        ("ML30S", "Z1AS010402MK070034", "192.168.1.200", 2368),
        ("ML30S+", "Z1AM010101MG220003", "192.168.10.108", 2368),
    ]
    ml30s = found[0]
    assert (ml30s.dest_ip, ml30s.time_sync, ml30s.echo_mode, ml30s.downsample) == (
        "192.168.1.255", "PTP", "single first", 4,
    )  # fmt: skip


def test_realtime_replay_keeps_the_recorded_pace(a1: Capture) -> None:
    recorded = [d.t_ns for d in read_udp(a1.pcap, port=2368)]
    span_s = (recorded[-1] - recorded[0]) / 1e9
    speed = 8.0
    t0 = time.monotonic()
    with open_source(a1.pcap, realtime=True, speed=speed) as src:
        arrival = [time.monotonic() - t0 for _ in src]
    assert len(arrival) == 10 and not src.is_live
    # Pacing sleeps until each packet is due, so no frame can come before its last packet was
    # due: (recorded time of that packet − first) / speed.
    due = [(recorded[160 * k + 159] - recorded[0]) / 1e9 / speed for k in range(10)]
    assert all(a >= d for a, d in zip(arrival, due, strict=True))
    assert arrival[-1] >= span_s / speed


def test_open_source_picks_the_reader_and_both_satisfy_one_protocol(a1: Capture) -> None:
    from drivers.ml30s import LidarSource, PcapSource

    with open_source("udp://127.0.0.1:0") as live, open_source("0") as live2:
        assert isinstance(live, UdpSource) and live.url.startswith("udp://127.0.0.1:")
        assert isinstance(live2, UdpSource) and live2.port != 0
        assert isinstance(live, LidarSource)
    with open_source(a1.pcap, cal=a1.cal) as replay:
        assert isinstance(replay, PcapSource) and isinstance(replay, LidarSource)
    with pytest.raises(ValueError, match="udp://"):
        open_source("udp://127.0.0.1:x")
    with pytest.raises(ValueError, match="port 70000"):
        open_source(70000)
    with pytest.raises(FileNotFoundError, match=r"nothing\.pcap"):
        open_source("nothing.pcap")
