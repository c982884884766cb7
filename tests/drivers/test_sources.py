"""Every source satisfies the one source interface: read, iteration, counters, close, the clock."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from drivers.camera import open_camera
from drivers.clock import SYSTEM_CLOCK, ManualClock
from drivers.errors import EndOfStream
from drivers.ml30s import PcapSource, UdpSource, open_source
from drivers.types import FrameSource, LidarSource, Source

A1 = "ml30s/ML30S_A1_Default.pcap"


@pytest.mark.slow
def test_pcap_source_reads_iterates_counts_and_ends(shared_data: Path) -> None:
    path = shared_data / A1
    with open_source(path) as src:
        assert isinstance(src, LidarSource) and isinstance(src, Source)
        assert src.clock is SYSTEM_CLOCK and not src.is_live and src.url == str(path)
        first = src.read()
        rest = list(src)
        with pytest.raises(EndOfStream, match="end of recording"):
            src.read()
        c = src.counters()
    frames = [first, *rest]
    assert [f.frame_id for f in frames] == list(range(len(frames)))
    assert c["items"] == len(frames) == c["frames"] and c["dropped"] == 0
    assert c["packets"]["received"] == 160 * len(frames) and c["device"] == "ML30S"


def test_pcap_source_paces_on_the_clock_it_is_given(shared_data: Path) -> None:
    # Realtime replay on a virtual clock takes no real time, and the clock ends where the
    # recording's own timestamps say.
    clock = ManualClock(time_ns=0)
    with PcapSource(shared_data / A1, realtime=True, clock=clock) as src:
        frames = list(src)
    span_ns = frames[-1].meta["host_t_ns"] - frames[0].meta["host_t_ns"]
    assert clock.monotonic_ns() >= span_ns > 0


def test_closed_pcap_source_ends(shared_data: Path) -> None:
    src = PcapSource(shared_data / A1)
    src.read()
    src.close()
    assert list(src) == []


def test_udp_source_is_a_lidar_source_whose_close_ends_reading() -> None:
    clock = ManualClock(time_ns=0)
    with UdpSource(0, host="127.0.0.1", clock=clock) as src:
        assert isinstance(src, LidarSource) and src.is_live and src.clock is clock
        c = src.counters()
        assert {"items", "dropped", "frames", "packets", "datagrams", "frames_dropped"} <= set(c)
    with pytest.raises(EndOfStream):
        src.read(timeout_s=1)


def test_options_that_do_not_apply_are_refused_naming_them(shared_data: Path) -> None:
    with pytest.raises(ValueError, match=r"record=.*live port, not a recording"):
        open_source(shared_data / A1, record="x.pcap")
    with pytest.raises(ValueError, match=r"speed=2\.0: applies to a recording"):
        open_source(0, speed=2.0)


def test_frame_stream_counts_and_ends_on_close() -> None:
    with socket.create_server(("127.0.0.1", 0)) as srv:
        cam = open_camera(f"tcp://127.0.0.1:{srv.getsockname()[1]}", timeout_s=0.3)
        conn, _ = srv.accept()
        with conn:
            assert isinstance(cam, FrameSource)
            assert cam.counters() == {"items": 0, "dropped": 0, "seq_gaps": 0, "bytes": 0}
            cam.close()
            with pytest.raises(EndOfStream):
                cam.read()
            assert list(cam) == []


def test_frame_stream_counts_the_sequence_numbers_it_never_got() -> None:
    import numpy as np

    from drivers.types import Frame
    from sim.wires import encode_frame_record

    img = np.zeros((4, 6), np.uint8)
    with socket.create_server(("127.0.0.1", 0)) as srv:
        cam = open_camera(f"tcp://127.0.0.1:{srv.getsockname()[1]}", timeout_s=2)
        conn, _ = srv.accept()
        with conn, cam:
            for seq in (7, 8, 11, 12, 3):  # 9 and 10 lost; 3 is the counter restarting
                conn.sendall(encode_frame_record(Frame(img, seq, seq)))
            got = [cam.read().seq for _ in range(5)]
            assert got == [7, 8, 11, 12, 3]
            c = cam.counters()
    assert c["seq_gaps"] == 2 and c["items"] == 5 and c["bytes"] == 5 * (26 + 2 + 24)
