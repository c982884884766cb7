"""The sim's wires: the camera frame stream round trip, its failures, and the LiDAR's UDP pacer."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from drivers.camera import open_camera
from drivers.errors import DeviceTimeout, LinkLost
from drivers.types import Frame, FrameSource
from sim.wires import FrameServer, UdpPacer


def _wait_for_client(server: FrameServer) -> None:
    deadline = time.monotonic() + 5.0
    while server.n_clients == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert server.n_clients == 1


def test_frames_round_trip_through_the_stream(rng):
    server = FrameServer()
    try:
        with open_camera(server.url) as cam:
            assert isinstance(cam, FrameSource) and cam.is_live
            _wait_for_client(server)
            sent = [Frame(rng.integers(0, 256, (576, 720), dtype=np.uint8), 1_700_000_000 + k,
                          k, {"moving": bool(k % 2), "fields": [[0.0, 1.5], [1.5, 3.0]]})
                    for k in range(3)]
            for f in sent:
                server.publish(f)
            for f in sent:
                got = cam.read()
                np.testing.assert_array_equal(got.image, f.image)
                assert (got.t_ns, got.seq, got.meta) == (f.t_ns, f.seq, f.meta)
    finally:
        server.close()


def test_stream_failures_are_driver_errors():
    server = FrameServer()
    cam = open_camera(server.url, timeout_s=0.3)
    _wait_for_client(server)
    with pytest.raises(DeviceTimeout, match=r"tcp://127\.0\.0\.1:\d+: no answer"):
        cam.read()
    server.close()
    with pytest.raises(LinkLost, match="tcp://"):
        cam.read()
    cam.close()
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(LinkLost, match=f"tcp://127.0.0.1:{port}: cannot connect"):
        open_camera(f"tcp://127.0.0.1:{port}")
    with pytest.raises(LinkLost, match="/dev/video0: cannot open"):  # no card on this machine
        open_camera("/dev/video0")
    with pytest.raises(ValueError, match="unknown scheme"):
        open_camera("http://example")


def test_pacer_sends_every_packet_in_order():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    pacer = UdpPacer(rx.getsockname())
    pk = np.zeros((40, 1304), np.uint8)
    pk[:, 3] = np.arange(40)
    t0 = time.monotonic()
    pacer.send_at(pk, t0 + np.arange(40) * 250e-6, time.monotonic)
    got = [rx.recv(2048) for _ in range(40)]
    assert [g[3] for g in got] == list(range(40)) and pacer.sent == 40
    pacer.close()
    rx.close()


def test_a_timeout_inside_a_frame_record_resumes_on_the_next_read(rng):
    # The reader once dropped the bytes it had when a timeout struck mid-record, so the next
    # read started inside the image and failed as "not a frame stream".
    from sim.wires import encode_frame_record

    frames = [Frame(rng.integers(0, 256, (576, 720), dtype=np.uint8), 1_700_000_000 + k, k,
                    {"k": k}) for k in range(2)]
    rec = b"".join(encode_frame_record(f) for f in frames)
    cut = 26 + 9 + 1000  # header, the first frame's metadata and part of its luma
    with socket.create_server(("127.0.0.1", 0)) as srv:
        cam = open_camera(f"tcp://127.0.0.1:{srv.getsockname()[1]}", timeout_s=0.2)
        conn, _ = srv.accept()
        with conn, cam:
            conn.sendall(rec[:cut])
            with pytest.raises(DeviceTimeout, match="of a frame"):
                cam.read()
            conn.sendall(rec[cut:])
            for f in frames:
                got = cam.read()
                np.testing.assert_array_equal(got.image, f.image)
                assert (got.seq, got.t_ns, got.meta) == (f.seq, f.t_ns, f.meta)
