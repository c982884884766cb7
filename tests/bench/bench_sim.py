"""Figures of the simulated bench: ``sim serve`` at real rate, and ``sim render`` wall time.

``sim serve`` runs as its own process (``python -m app.cli sim serve``) allowed both cores, as it
runs beside the app, for 60 s (``POLARFUSE_BENCH_SIM_S`` for a shorter run; the table's figure is
the 60 s one); this process listens on its wires like the app would and counts what arrives:
LiDAR frames per second (datagrams / 160), camera frames per second, and the serve process's CPU
time over its wall time (1.0 = one core busy). The camera process reports its own frame times
(wall and CPU per rendered frame) in the line ``sim serve --json`` prints when it stops. One
frame's render on one pinned core, in this process, is the figure without the serve's threads.
"""

from __future__ import annotations

import itertools
import json
import os
import resource
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from tests.bench.run import Case, Measurement, time_ms

REPO = Path(__file__).resolve().parents[2]
SERVE_S = float(os.environ.get("POLARFUSE_BENCH_SIM_S", "60"))
WARM_S = 2.0  # scene rendering and start-up, not counted


def _serve_figures() -> dict[str, float]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    port = rx.getsockname()[1]
    all_cores = set(range(os.cpu_count() or 1))

    def unpin() -> None:
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, all_cores)

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "sim", "serve", "--lidar-port", str(port),
         "--duration", str(SERVE_S), "--cal-port", "0", "--json"],
        cwd=REPO, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, preexec_fn=unpin,
    )
    assert proc.stdout is not None
    t_start = time.monotonic()
    line = json.loads(proc.stdout.readline())
    packets: list[float] = []
    frames: list[float] = []
    stop = threading.Event()

    def lidar() -> None:
        while not stop.is_set():
            try:
                rx.recv(2048)
            except TimeoutError:
                continue
            packets.append(time.monotonic())

    def camera() -> None:
        from drivers.camera import open_camera
        from drivers.errors import DriverError

        try:
            with open_camera(line["camera"]) as cam:
                for _ in cam:
                    frames.append(time.monotonic())
        except DriverError:
            pass  # the server stopped

    threads = [threading.Thread(target=f, daemon=True) for f in (lidar, camera)]
    for t in threads:
        t.start()
    rest = proc.stdout.read()  # the stop line, once the bench has stopped
    proc.wait(timeout=SERVE_S + 60)
    wall = time.monotonic() - t_start
    stopped = json.loads(rest.strip().splitlines()[-1])["stopped"]
    stop.set()
    for t in threads:
        t.join(timeout=2)
    rx.close()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)

    def rate(ts: list[float], per: float) -> float:
        if len(ts) < 2:
            return 0.0
        t0 = ts[0] + WARM_S
        ts = [t for t in ts if t >= t0]
        # Per-second counts over the steady part, median of them.
        n = int((ts[-1] - t0) // 1.0) if ts else 0
        counts = [sum(1 for t in ts if t0 + k <= t < t0 + k + 1) / per for k in range(n)]
        return statistics.median(counts) if counts else 0.0

    return {"lidar_fps": rate(packets, 160.0), "camera_fps": rate(frames, 1.0),
            "cpu_share": cpu / wall, "render_ms": stopped.get("render_ms_mean", float("nan")),
            "render_p95_ms": stopped.get("render_ms_p95", float("nan")),
            "render_cpu_ms": stopped.get("render_cpu_ms_mean", float("nan")),
            "camera_delivered": len(frames) / max(1.0, stopped.get("camera_frames", 0))}


_frame: dict[str, float] = {}


def _frame_ms(key: str) -> float:
    """One frame's ``frame_dn`` on glass-cart: median wall ms, and median CPU ms (the figure a
    machine shared with other work still gives)."""
    if not _frame:
        from sim.bench import Devices
        from sim.camera import field_angles

        cam = Devices.build("glass-cart", seed=0).camera
        fields = [field_angles(lambda _t: 10.0, 0.0), field_angles(lambda _t: 10.0, 0.02)]
        _frame["wall"] = time_ms(lambda: cam.frame_dn(fields), repeat=60)
        _frame["cpu"] = time_ms(lambda: cam.frame_dn(fields), repeat=60,
                                clock=time.thread_time_ns)
        # While the polarizer turns every frame sees another angle (0.3 deg a field here).
        turning = itertools.count()

        def moving() -> None:
            k = next(turning)
            cam.frame_dn([field_angles(lambda t: 10.0 + 15.0 * t, 0.04 * k),
                          field_angles(lambda t: 10.0 + 15.0 * t, 0.04 * k + 0.02)])

        _frame["moving_cpu"] = time_ms(moving, repeat=60, clock=time.thread_time_ns)
    return _frame[key]


_cache: dict[str, float] = {}


def _figure(key: str) -> float:
    if not _cache:
        _cache.update(_serve_figures())
    return _cache[key]


def _render_s() -> float:
    import tempfile

    from app.simrender import render_session

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        render_session(Path(tmp) / "s", scene="glass-cart", seed=0, frames_per_angle=4)
        return time.perf_counter() - t0


def cases() -> list[Case]:
    on2 = (f"sim serve process on 2 cores, {SERVE_S:g} s, 720x576 at 25 Hz + 51,200 slots "
           "at 10 Hz")
    return [
        Case("sim camera: one frame (wall)", lambda: Measurement(
            _frame_ms("wall"), "ms", "1 core (pinned), glass-cart 1e-3 lx")),
        Case("sim camera: one frame (CPU)", lambda: Measurement(
            _frame_ms("cpu"), "ms", "1 core (pinned), glass-cart 1e-3 lx")),
        Case("sim camera: one frame while the polarizer moves (CPU)", lambda: Measurement(
            _frame_ms("moving_cpu"), "ms", "1 core (pinned), glass-cart 1e-3 lx, a new angle "
            "every frame")),
        Case("sim serve: camera frame time (wall, mean)",
             lambda: Measurement(_figure("render_ms"), "ms", on2)),
        Case("sim serve: camera frame time (wall, p95)",
             lambda: Measurement(_figure("render_p95_ms"), "ms", on2)),
        Case("sim serve: camera frame time (CPU, mean)",
             lambda: Measurement(_figure("render_cpu_ms"), "ms", on2)),
        Case("sim serve: camera frames delivered / planned",
             lambda: Measurement(_figure("camera_delivered"), "", on2)),
        Case("sim serve: LiDAR frames/s", lambda: Measurement(_figure("lidar_fps"), "1/s", on2)),
        Case("sim serve: camera frames/s",
             lambda: Measurement(_figure("camera_fps"), "1/s", on2)),
        Case("sim serve: CPU share", lambda: Measurement(_figure("cpu_share"), "cores", on2)),
        Case("sim render glass-cart, 4 frames/angle",
             lambda: Measurement(_render_s(), "s", "1 core (pinned)")),
    ]
