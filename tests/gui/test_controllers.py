"""Controllers as plain threads (no Qt): a device that goes away turns red with the reason and
comes back green by itself, on real sockets."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from app.gui.controllers import CameraController
from app.gui.health import DeviceState, Health
from drivers.types import Frame
from sim.wires import FrameServer


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _serve(srv: FrameServer, stop: threading.Event) -> None:
    seq = 0
    while not stop.wait(0.04):  # 25 fps
        srv.publish(Frame(np.full((8, 12), seq % 256, np.uint8), time.time_ns(), seq, {}))
        seq += 1


LIVE = (Health.GREEN, Health.AMBER)  # amber: a frame dropped on a loaded machine


def _wait(states: list[DeviceState], want: Health | tuple[Health, ...],
          timeout_s: float = 10.0) -> DeviceState:
    wants = want if isinstance(want, tuple) else (want,)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if states and states[-1].health in wants:
            return states[-1]
        time.sleep(0.05)
    raise AssertionError(f"no {want} within {timeout_s} s: last {states[-1:]}")


@pytest.mark.slow
def test_camera_goes_red_with_the_reason_and_comes_back():
    port = _free_port()
    url = f"tcp://127.0.0.1:{port}"
    states: list[DeviceState] = []
    ctl = CameraController(url, emit=lambda ev: states.append(ev) if isinstance(
        ev, DeviceState) else None, retry_s=0.2)
    ctl.start()
    try:
        red = _wait(states, Health.RED)
        assert url in red.reason and "cannot connect" in red.reason
        stop = threading.Event()
        srv = FrameServer(port=port)
        t = threading.Thread(target=_serve, args=(srv, stop), daemon=True)
        t.start()
        live = _wait(states, LIVE)
        assert live.values["frames"] > 0
        stop.set()
        t.join()
        srv.close()  # the device goes away mid-stream
        red = _wait(states, Health.RED)
        assert url in red.reason
    finally:
        ctl.stop()
    assert states[-1].health is Health.OFF
