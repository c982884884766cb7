"""The live bench's wires one device at a time: unplug and replug, the angle table on TCP, and the
refusals a second bench or a taken port meets (``sim serve``)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from drivers.errors import LinkLost
from sim.bench import Devices
from sim.controller import PtyController
from sim.serve import Bench
from sim.wires import Busy

REPO = Path(__file__).resolve().parents[2]


def _serve(*args: str, stdin: int | None = subprocess.DEVNULL) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "app.cli", "sim", "serve", *args], cwd=REPO,
                            stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _line(proc: subprocess.Popen[str]) -> dict:
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line, proc.stderr.read() if proc.stderr else "no output"
    return json.loads(line)


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


@pytest.fixture(scope="module")
def devices(shared_data):
    return Devices.build("open-room", seed=8, cal=shared_data / "ml30s" / "ML30S_A1_Default.cal")


def _until_link_lost(cam, *, within_s: float = 2.0) -> list[int]:
    """Host times (ns) of the frames read before the stream ends with LinkLost: those already
    in the client's socket buffer still arrive, then the end."""
    t_ns: list[int] = []
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            t_ns.append(cam.read().t_ns)
        except LinkLost:
            return t_ns
    raise AssertionError(f"the stream did not end within {within_s} s")


@pytest.mark.slow
def test_each_device_unplugs_and_comes_back_on_its_own(devices, tmp_path, shared_data):
    from drivers.camera import open_camera
    from drivers.ml30s import read_calibration_tcp
    from drivers.polarizer import Polarizer

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    rx.bind(("127.0.0.1", 0))
    link = tmp_path / "ttyPOL"
    with rx, Bench(devices, lidar_dest=rx.getsockname(), pty_link=str(link), cal_port=0,
                   cal=shared_data / "ml30s" / "ML30S_A1_Default.cal") as bench:
        line = bench.start()
        tcp_port = line["lidar"]["tcp_port"]
        assert tcp_port > 0

        # Camera: the open stream ends, new connections are refused; back on the same URL.
        with open_camera(line["camera"]) as cam:
            cam.read()
            t_stop_ns = time.time_ns()
            bench.stop_device("camera")
            # Nothing exposed after the unplug reaches the client (a frame's host time is its
            # exposure end + 12 ms of delivery latency).
            assert all(t < t_stop_ns + 20_000_000 for t in _until_link_lost(cam))
        with pytest.raises(LinkLost):
            open_camera(line["camera"])
        # Meanwhile the other two run on.
        rx.settimeout(1.0)
        assert len(rx.recv(2048)) == 1304
        with Polarizer.open(str(link)) as pol:
            pol.identify()
        bench.start_device("camera")
        with open_camera(line["camera"]) as cam:
            f = cam.read()
            assert f.image.shape == (576, 720) and f.seq < 5  # numbered afresh
        assert bench.device_states() == dict.fromkeys(("camera", "lidar", "polarizer"),
                                                      "running")

        # LiDAR: the packets stop (after what the socket holds) and the table port closes.
        bench.stop_device("lidar")
        time.sleep(0.05)
        rx.settimeout(0.05)
        with pytest.raises(TimeoutError):
            while True:
                rx.recv(2048)
        rx.settimeout(0.4)
        with pytest.raises(TimeoutError):
            rx.recv(2048)
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", tcp_port), timeout=1.0)
        bench.start_device("lidar")
        rx.settimeout(1.0)
        packets = [rx.recv(2048) for _ in range(160)]
        assert {len(p) for p in packets} == {1304}
        table = read_calibration_tcp("127.0.0.1", port=tcp_port, model="ML30S", timeout_s=5.0)
        assert table.rows == 6400

        # Polarizer: the driver's link is lost and the link vanishes; replugged, it answers.
        pol = Polarizer.open(str(link))
        try:
            pol.identify()
            bench.stop_device("polarizer")
            assert not link.exists()
            with pytest.raises(LinkLost):
                pol.identify()
        finally:
            pol.close()
        bench.start_device("polarizer")
        assert link.is_symlink()
        with Polarizer.open(str(link)) as pol:
            assert pol.identify().protocol == 1
        stats = bench.stats()
    assert stats["frames_rendered"] > 10 and stats["render_ms_mean"] > 0


def test_lidar_calibration_reads_the_served_table(devices, tmp_path, shared_data, capsys):
    cal = shared_data / "ml30s" / "ML30S_A1_Default.cal"
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    with rx, Bench(devices, lidar_dest=rx.getsockname(), cal_port=0, cal=cal) as bench:
        port = bench.start()["lidar"]["tcp_port"]
        out = tmp_path / "read.cal"
        rc = main(["lidar", "calibration", "127.0.0.1", "--tcp-port", str(port),
                   "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    from sim.ml30s_wire import read_angle_table

    got, want = read_angle_table(out), read_angle_table(cal)
    for a, b in zip(got.slot_angles_deg(), want.slot_angles_deg(), strict=True):
        # The wire carries float32: the table comes back to float32 rounding.
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


@pytest.mark.slow
def test_control_lines_on_stdin_stop_and_start_a_device_and_kill_9_leaves_no_child():
    proc = _serve("--cal-port", "0", stdin=subprocess.PIPE)
    try:
        line = _line(proc)
        assert set(line["lidar"]) == {"host", "port", "tcp_port"}
        assert proc.stdin is not None and proc.stdout is not None

        def ask(request: str) -> dict:
            proc.stdin.write(request + "\n")
            proc.stdin.flush()
            return json.loads(proc.stdout.readline())

        ans = ask('{"cmd": "stop", "device": "lidar"}')
        assert ans["ok"] and ans["devices"]["lidar"] == "stopped"
        assert ans["devices"]["camera"] == ans["devices"]["polarizer"] == "running"
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", line["lidar"]["tcp_port"]), timeout=1.0)
        ans = ask('{"cmd": "start", "device": "lidar"}')
        assert ans["ok"] and ans["devices"]["lidar"] == "running"
        socket.create_connection(("127.0.0.1", line["lidar"]["tcp_port"]), timeout=1.0).close()
        bad = ask('{"cmd": "stop", "device": "toaster"}')
        assert not bad["ok"] and "toaster" in bad["error"]
        assert not ask("stop lidar")["ok"]  # not JSON: answered, not fatal
        status = ask('{"cmd": "status"}')
        assert status["devices"]["lidar"] == "running"
        # The sender's own accounting: every planned frame was rendered or skipped behind.
        st = status["stats"]
        assert st["camera_frames"] > 0
        assert st["frames_rendered"] + st["frames_skipped_behind"] <= st["camera_frames"]

        # kill -9 of the bench: its camera process goes too, and held none of its pipes.
        kids = _children(proc.pid)
        assert kids, "the camera renders in a child process"
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 5.0
        while any(_alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(k) for k in kids)
        assert proc.stdout.read() == ""  # the pipe's end comes at once: nobody else holds it
    finally:
        _stop(proc)


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)


def test_a_camera_port_in_use_exits_3_naming_it():
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        proc = _run("sim", "serve", "--camera-port", str(port), "--cal-port", "0")
    assert proc.returncode == 3, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"127.0.0.1:{port}" in lines[0] and "camera" in lines[0]


def test_a_table_port_in_use_exits_3_naming_it():
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        proc = _run("sim", "serve", "--cal-port", str(port))
    assert proc.returncode == 3, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and f"127.0.0.1:{port}" in proc.stderr


def test_a_bench_that_finds_its_port_taken_leaves_nothing_running(devices, tmp_path):
    # The same refusal from the Python API, after the scene is built: the pty's link is let go
    # and no camera process is left behind.
    link = tmp_path / "ttyPOL"
    before = set(_children(os.getpid()))
    with socket.create_server(("127.0.0.1", 0)) as taken, \
            pytest.raises(Busy, match=str(taken.getsockname()[1])):
        Bench(devices, lidar_dest=("127.0.0.1", 9), pty_link=str(link),
                  cal_port=taken.getsockname()[1])
    assert not any(_alive(k) for k in set(_children(os.getpid())) - before)
    PtyController.check_link(link)  # free again


@pytest.mark.slow
def test_a_held_link_is_refused_and_the_first_keeps_it(tmp_path):
    from drivers.polarizer import Polarizer

    link = tmp_path / "ttyPOL"

    def controller() -> subprocess.Popen[str]:
        return subprocess.Popen([sys.executable, "-m", "app.cli", "sim", "controller", "--link",
                                 str(link)], cwd=REPO, stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    first = controller()
    try:
        assert json.loads(first.stdout.readline())["port"] == str(link)
        target = os.readlink(link)
        for second in (["sim", "serve", "--cal-port", "0"], ["sim", "controller"]):
            proc = _run(*second, "--link", str(link))
            assert proc.returncode == 3, proc.stderr
            assert len(proc.stderr.strip().splitlines()) == 1 and str(link) in proc.stderr
            assert f"pid {first.pid}" in proc.stderr  # names who holds it
            assert os.readlink(link) == target  # untouched
        with Polarizer.open(str(link)) as pol:
            assert pol.identify().protocol == 1
        # Dead by kill -9, a server holds nothing: the next one takes the stale link over.
        first.kill()
        first.wait(timeout=10)
        again = controller()
        assert json.loads(again.stdout.readline())["port"] == str(link)
        with Polarizer.open(str(link)) as pol:
            assert pol.identify().protocol == 1
        again.terminate()
        assert again.wait(timeout=10) == 0
        assert not link.exists()  # removed on its way out
    finally:
        for p in (first, locals().get("again")):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(timeout=10)
