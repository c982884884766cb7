"""Figures of the polarizer host side: the driver over the simulated controller in virtual time,
the shaft model, and a command's round trip over a real pty."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from tests.bench.run import Case, Measurement, time_ms

if TYPE_CHECKING:
    from drivers.polarizer import Polarizer
    from sim.controller import VirtualController

REST_USTEPS = 12_800 - 72  # 2° before the index: a short homing


def _virtual() -> tuple[VirtualController, Polarizer]:
    from drivers.polarizer import Polarizer
    from sim.controller import VirtualController, VirtualLink

    vc = VirtualController(seed=1, rest_usteps=REST_USTEPS)
    pol = Polarizer.from_transport(VirtualLink(vc))
    pol.home()
    return vc, pol


def _move_cycle_virtual() -> Measurement:
    """Wall time for the four moves 0→45→90→135→0 (3.08 s of bench time) in virtual time."""
    _, pol = _virtual()

    def cycle() -> None:
        for deg in (45.0, 90.0, 135.0, 0.0):
            pol.move_to(deg)

    ms = time_ms(cycle, repeat=5, warmup=1)
    return Measurement(ms, "ms per 4-move cycle", "1 core, virtual time, real firmware core")


def _true_angle() -> Measurement:
    """``true_angle_deg`` for 100 000 exposure times after 20 moves."""
    vc, pol = _virtual()
    for deg in (45.0, 90.0, 135.0, 0.0) * 5:
        pol.move_to(deg)
    t = np.linspace(0.0, vc.now_s, 100_000)
    ms = time_ms(lambda: vc.true_angle_deg(t), repeat=20)
    return Measurement(ms, "ms per 1e5 times", "1 core, numpy")


def _status_round_trip_pty() -> Measurement:
    """``STATUS`` sent and answered over a pty, the serving thread and driver in one process."""
    import tempfile
    from pathlib import Path

    from drivers.polarizer import Polarizer
    from sim.controller import PtyController, VirtualController

    with tempfile.TemporaryDirectory() as tmp:
        vc = VirtualController(seed=1, rest_usteps=REST_USTEPS)
        server = PtyController(vc, Path(tmp) / "ttyPOL")
        server.start()
        pol = Polarizer.open(server.path)
        try:
            ms = time_ms(pol.status, repeat=50, warmup=5)
        finally:
            pol.close()
            server.stop()
    return Measurement(ms, "ms per STATUS", "1 core, pty, 1 ms server tick")


def cases() -> list[Case]:
    return [
        Case("polarizer: 4 moves in virtual time", _move_cycle_virtual),
        Case("polarizer: shaft true angle, 1e5 times", _true_angle),
        Case("polarizer: STATUS round trip over a pty", _status_round_trip_pty),
    ]
