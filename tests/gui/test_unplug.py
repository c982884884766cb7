"""A device of the sim bench unplugged and plugged back while the app runs (sim.serve's own
per-device stop)."""

from __future__ import annotations

import socket

import pytest

from app.gui.health import Health
from app.gui.simbench import Endpoints

WAIT_MS = 20_000
LIVE = (Health.GREEN, Health.AMBER)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def live_bench():
    """sim.serve.Bench in this process, so the test can unplug its devices one by one."""
    from sim.bench import Devices
    from sim.serve import Bench

    bench = Bench(Devices.build("glass-cart", seed=0), lidar_dest=("127.0.0.1", _free_udp_port()))
    try:
        yield bench, Endpoints.from_serve_line(bench.start())
    finally:
        bench.stop()


@pytest.mark.slow
@pytest.mark.parametrize("device", ["camera", "lidar"])
def test_unplugged_device_turns_red_and_comes_back(qtbot, live_bench, cal_path, device):
    from app.gui.app import build

    bench, endpoints = live_bench
    g = build(endpoints, cal=cal_path)
    qtbot.addWidget(g.window)
    try:
        ind = g.window.device_bar.indicators[device]
        # live: green, or amber on a loaded machine (a frame late, the rate under 90 %)
        qtbot.waitUntil(lambda: ind.health in LIVE, timeout=WAIT_MS)
        bench.stop_device(device)
        qtbot.waitUntil(lambda: ind.health is Health.RED, timeout=WAIT_MS)
        assert endpoints.camera in ind.reason if device == "camera" else "no packet" in \
            ind.reason
        other = g.window.device_bar.indicators["lidar" if device == "camera" else "camera"]
        assert other.health is not Health.RED  # the app and the other devices keep running
        bench.start_device(device)
        qtbot.waitUntil(lambda: ind.health in LIVE, timeout=WAIT_MS)
    finally:
        g.close()
