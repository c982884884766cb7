"""``polarfuse lidar …`` against the real captures, a loopback sender and the table server."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from drivers.ml30s import PcapSource, load_calibration
from sim.ml30s_calserver import CalServer

from .conftest import Capture


@pytest.fixture(autouse=True, scope="module")
def _decoder_compiled() -> None:
    """The frame decoder's kernel compiled (a fresh machine's first use, ~1 s) before any
    receiver here starts the clock on its packets; every later process loads it from disk."""
    from drivers.ml30s.fastdecode import ready

    ready()

REPO = Path(__file__).resolve().parents[2]


def _json(capsys: pytest.CaptureFixture[str], argv: list[str], rc: int = 0):
    assert main(argv) == rc
    out = capsys.readouterr().out
    return json.loads(out) if rc == 0 else out


def test_info_contract(capture: Capture, capsys: pytest.CaptureFixture[str]) -> None:
    got = _json(capsys, ["lidar", "info", str(capture.pcap), "--json"])
    assert got["device"] == ("ML30S+" if "Plus" in capture.name else "ML30S")
    assert (got["frames"], got["complete_frames"], got["points_per_frame"]) == (
        capture.frames, capture.complete, capture.slots,
    )  # fmt: skip
    assert got["packets"] == {
        "received": len(capture.payloads()), "missing": 0, "duplicated": 0,
        "out_of_order": 0, "malformed": 0,
    }  # fmt: skip


def test_export_npz_keeps_every_slot(a1: Capture, tmp_path: Path, capsys) -> None:
    out = tmp_path / "f.npz"
    argv = ["lidar", "export", str(a1.pcap), "--cal", str(a1.cal), "--frames", "2:5"]
    got = _json(capsys, [*argv, "--out", str(out), "--json"])
    assert (got["frames"], got["points"]) == (3, 3 * 51200)
    with np.load(out) as z:
        assert {"xyz", "distance", "reflectivity", "point_index", "frame", "t_ns"} <= set(z)
        assert z["xyz"].dtype == np.float32 and z["xyz"].shape == (3 * 51200, 3)
        assert z["frame"].tolist()[::51200] == [2, 3, 4]
        ref = list(PcapSource(a1.pcap, cal=load_calibration(a1.cal)))[2:5]
        np.testing.assert_array_equal(z["xyz"], np.concatenate([f.xyz for f in ref]))
        np.testing.assert_array_equal(z["t_ns"], np.concatenate([f.t_ns for f in ref]))
        assert (z["distance"] == 0).sum() == sum(int((f.distance == 0).sum()) for f in ref)


@pytest.mark.slow
@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_export_clouds_read_back_in_open3d(a1: Capture, tmp_path: Path, capsys, suffix) -> None:
    import open3d as o3d

    out = tmp_path / f"f{suffix}"
    argv = ["lidar", "export", str(a1.pcap), "--cal", str(a1.cal), "--frames", "1", "--out"]
    got = _json(capsys, [*argv, str(out), "--json"])
    ref = list(PcapSource(a1.pcap, cal=load_calibration(a1.cal)))[1]
    keep = ref.valid
    assert got["points"] == int(keep.sum())
    pc = o3d.t.io.read_point_cloud(str(out))
    np.testing.assert_array_equal(pc.point.positions.numpy(), ref.xyz[keep])
    np.testing.assert_array_equal(pc.point.intensity.numpy()[:, 0], ref.reflectivity[keep])
    # Every field by name, none dropped as an unsupported type.
    np.testing.assert_array_equal(pc.point.point_index.numpy()[:, 0], ref.point_index[keep])
    assert (pc.point.frame.numpy() == 1).all()


def test_usage_errors_exit_2_with_one_line(a1: Capture, tmp_path: Path, capsys) -> None:
    bad = [
        (["lidar", "info", str(tmp_path / "none.pcap")], "none.pcap"),
        (["lidar", "info", str(a1.cal)], "not a pcap"),
        (["lidar", "export", str(a1.pcap), "--cal", str(a1.cal), "--out", "x.txt"], "--out"),
        (["lidar", "export", str(a1.pcap), "--cal", str(a1.cal), "--frames", "11:",
          "--out", str(tmp_path / "x.npz")], "selects no frame"),
    ]  # fmt: skip
    for argv, words in bad:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1, err


@pytest.mark.slow
def test_listen_counts_and_records(a1: Capture, tmp_path: Path, capsys) -> None:
    import socket

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    rec = tmp_path / "rec.pcap"

    def send() -> None:
        # Give the listener a moment to bind before the first packet.
        threading.Event().wait(0.5)
        subprocess.run(
            [sys.executable, "-m", "tests.lidar.sender", str(a1.pcap), "127.0.0.1", str(port),
             "--rate", "8000"],
            cwd=REPO, check=True, capture_output=True,
        )  # fmt: skip

    t = threading.Thread(target=send)
    t.start()
    # Long enough for a loaded machine to start the sender (a Python process) and send.
    argv = ["lidar", "listen", "--host", "127.0.0.1", "--port", str(port), "--seconds", "5"]
    got = _json(capsys, [*argv, "--record", str(rec), "--json"])
    t.join()
    assert got["datagrams"] == 1600 and got["packets"]["received"] == 1600
    assert got["packets"]["missing"] == 0
    info = _json(capsys, ["lidar", "info", str(rec), "--port", str(port), "--json"])
    assert (info["frames"], info["complete_frames"]) == (10, 10)
    # The same recording, the same count: the frames still open at the end are counted too.
    assert (got["frames"], got["complete_frames"]) == (10, 10)


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.mark.slow
def test_listen_takes_frames_so_none_is_dropped_past_the_queue(a1: Capture, capsys) -> None:
    # listen used to sleep between its counter lines without reading: once the receiver's
    # 16-frame queue was full every new frame was "dropped", 10 a second at the device's rate.
    port = _free_udp_port()
    sender = [sys.executable, "-m", "tests.lidar.sender", str(a1.pcap), "127.0.0.1", str(port),
              "--rate", "8000", "--repeat", "3"]  # fmt: skip
    t = threading.Thread(
        target=lambda: (threading.Event().wait(0.5),
                        subprocess.run(sender, cwd=REPO, check=True, capture_output=True)),
    )  # fmt: skip
    t.start()
    argv = ["lidar", "listen", "--host", "127.0.0.1", "--port", str(port), "--seconds", "4"]
    got = _json(capsys, [*argv, "--json"])
    t.join()
    assert got["datagrams"] == 4800  # 30 frames, more than the queue holds
    assert got["frames_dropped"] == 0


def test_info_finds_the_data_port_a_recording_was_made_on(a1: Capture, tmp_path: Path, capsys):
    # A stream re-routed to another port (the simulated bench sends to a free loopback port)
    # read as an empty capture with the default 2368.
    from drivers.pcap import PcapWriter, read_udp

    moved = tmp_path / "moved.pcap"
    with PcapWriter(moved) as w:
        for d in read_udp(a1.pcap, port=2368):
            w.write_udp(d.payload, d.t_ns, src=d.src, dst=(d.dst[0], 50123))
    got = _json(capsys, ["lidar", "info", str(moved), "--json"])
    assert (got["frames"], got["complete_frames"], got["packets"]["received"]) == (10, 10, 1600)
    empty = _json(capsys, ["lidar", "info", str(moved), "--port", "2368", "--json"])
    assert empty["frames"] == 0  # an explicit port is still obeyed


def test_listen_hearing_nothing_is_a_device_error(capsys) -> None:
    assert main(["lidar", "listen", "--host", "127.0.0.1", "--port", "0", "--seconds", "0.3"]) == 3
    assert "no packets" in capsys.readouterr().err


def test_discover_nothing_heard(capsys) -> None:
    got = _json(capsys, ["lidar", "discover", "--seconds", "0.3", "--port", "0", "--json"])
    assert got == {"devices": []}


@pytest.mark.slow
def test_calibration_read_over_tcp(a1: Capture, tmp_path: Path, capsys) -> None:
    out = tmp_path / "dev.cal"
    with CalServer(a1.cal) as server:
        host, port = server.address
        got = _json(capsys, ["lidar", "calibration", host, "--tcp-port", str(port),
                             "--out", str(out), "--json"])  # fmt: skip
    assert got["rows"] == 6400
    np.testing.assert_array_equal(load_calibration(out).azimuth_deg,
                                  load_calibration(a1.cal).azimuth_deg)  # fmt: skip
    with CalServer(a1.cal, fault="nack") as server:
        host, port = server.address
        argv = ["lidar", "calibration", host, "--tcp-port", str(port), "--out", str(out),
                "--overwrite"]  # fmt: skip
        assert main(argv) == 3
    assert "refused" in capsys.readouterr().err


@pytest.mark.slow
def test_device_ip_keeps_one_device_of_a_mixed_recording(a1: Capture, tmp_path: Path, capsys):
    from drivers.pcap import PcapWriter, read_udp

    mixed = tmp_path / "two.pcap"
    with PcapWriter(mixed) as w:
        for d in read_udp(a1.pcap):
            w.write_udp(d.payload, d.t_ns, src=d.src, dst=d.dst)
            w.write_udp(d.payload, d.t_ns, src=("192.168.1.201", 2368), dst=d.dst)
    both = _json(capsys, ["lidar", "info", str(mixed), "--json"])
    assert both["packets"]["duplicated"] == 1600  # the same bytes twice: indistinguishable
    one = _json(capsys, ["lidar", "info", str(mixed), "--device-ip", "192.168.1.201", "--json"])
    assert one["packets"]["received"] == 1600 and one["packets"]["duplicated"] == 0


def test_discover_on_a_port_another_program_holds_is_exit_3_naming_it(capsys) -> None:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("", 0))  # no SO_REUSEADDR: the port is taken, as by the vendor's viewer
        port = holder.getsockname()[1]
        assert main(["lidar", "discover", "--port", str(port), "--seconds", "0.2"]) == 3
    err = capsys.readouterr().err
    assert f":{port}" in err and len(err.strip().splitlines()) == 1, err


def test_output_in_a_missing_folder_is_exit_2_naming_the_option(
    a1: Capture, tmp_path: Path, capsys
) -> None:
    # It used to fail late, naming a temporary file the user never asked for.
    gone = tmp_path / "no" / "such"
    cases = [
        (["lidar", "export", str(a1.pcap), "--cal", str(a1.cal), "--out", str(gone / "f.npz")],
         "--out"),
        (["lidar", "listen", "--port", "0", "--seconds", "0.2", "--record", str(gone / "r.pcap")],
         "--record"),
        (["lidar", "calibration", "127.0.0.1", "--out", str(gone / "t.cal")], "--out"),
        (["lidar", "calibration", "127.0.0.1", "--timeout", "-1", "--out", "t.cal"], "--timeout"),
    ]  # fmt: skip
    for argv, flag in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("polarfuse: error: " + flag) and len(err.splitlines()) == 1, err


def test_listen_deadline_passing_between_test_and_sleep_is_not_an_error(monkeypatch, capsys):
    # The loop tested the deadline, then slept for what was left, read again: a deadline passed
    # in between made a negative sleep, a ValueError, exit 2 instead of the listen's answer.
    import time as real_time

    import app.cmd_lidar as cmd_lidar

    readings = iter([0.0, 0.3 - 1e-6, 0.3 + 1e-6])

    class Clock:
        @staticmethod
        def monotonic() -> float:
            return next(readings, 0.31)

        @staticmethod
        def sleep(seconds: float) -> None:
            real_time.sleep(seconds)  # raises ValueError on a negative length, as ever

    monkeypatch.setattr(cmd_lidar, "time", Clock)
    argv = ["lidar", "listen", "--host", "127.0.0.1", "--port", "0", "--seconds", "0.3", "--json"]
    assert main(argv) == 3  # heard nothing: a device error, the listen's real answer
    assert "no packets" in capsys.readouterr().err
