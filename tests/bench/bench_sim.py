"""Figures of the simulated bench: ``sim serve`` at real rate, and ``sim render`` wall time.

``sim serve`` runs as its own process (``python -m app.cli sim serve``) allowed both cores, as it
runs beside the app; this process listens on its wires like the app would and counts what
arrives: LiDAR frames per second (datagrams / 160), camera frames per second, and the serve
process's CPU time over its wall time (1.0 = one core busy).
"""

from __future__ import annotations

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

from tests.bench.run import Case, Measurement

REPO = Path(__file__).resolve().parents[2]
SERVE_S = 8.0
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
         "--duration", str(SERVE_S)],
        cwd=REPO, stdout=subprocess.PIPE, text=True, preexec_fn=unpin,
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
    proc.wait(timeout=SERVE_S + 60)
    wall = time.monotonic() - t_start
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
            "cpu_share": cpu / wall}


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
    on2 = "sim serve process on 2 cores, 720x576 at 25 Hz + 51,200 slots at 10 Hz"
    return [
        Case("sim serve: LiDAR frames/s", lambda: Measurement(_figure("lidar_fps"), "1/s", on2)),
        Case("sim serve: camera frames/s",
             lambda: Measurement(_figure("camera_fps"), "1/s", on2)),
        Case("sim serve: CPU share", lambda: Measurement(_figure("cpu_share"), "cores", on2)),
        Case("sim render glass-cart, 4 frames/angle",
             lambda: Measurement(_render_s(), "s", "1 core (pinned)")),
    ]
