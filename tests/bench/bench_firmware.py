"""Figures of the controller core's host build (what the simulated controller runs): the cost of
simulating a move, and of answering command lines."""

from __future__ import annotations

import ctypes
import subprocess
from pathlib import Path

from tests.bench.run import Case, Measurement, time_ms

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
ON = "1 core, libpolarcore.so through ctypes"


def _core() -> ctypes.CDLL:
    subprocess.run(["make", "-s", "-C", str(FIRMWARE), "host"], check=True)
    lib = ctypes.CDLL(str(FIRMWARE / "build" / "host" / "libpolarcore.so"))
    lib.pf_host_init.argtypes = [ctypes.c_uint32, ctypes.c_uint32]
    lib.pf_host_step.argtypes = [ctypes.c_uint64]
    lib.pf_host_rx.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
    lib.pf_host_tx.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
    lib.pf_host_tx.restype = ctypes.c_size_t
    lib.pf_host_step_log.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t]
    lib.pf_host_step_log.restype = ctypes.c_size_t
    return lib


class _Bench:
    def __init__(self) -> None:
        self.lib = _core()
        self.t_us = 0
        self.buf = ctypes.create_string_buffer(1 << 16)
        self.lib.pf_host_position_usteps.restype = ctypes.c_int32
        self.lib.pf_host_set_home_sensor_usteps(1000)
        self.lib.pf_host_set_position_usteps(0)  # the shaft outlives resets: place it
        self.lib.pf_host_init(1, 1)
        self.send(b"HOME\n")
        self.run_ms(3000)  # the flag is 22.5° ahead: homed in about 1.5 s
        if self.lib.pf_host_position_usteps() != 1000:
            raise RuntimeError("the bench controller did not home")

    def send(self, data: bytes) -> None:
        self.lib.pf_host_rx(data, len(data))
        self.lib.pf_host_step(self.t_us)
        self.lib.pf_host_tx(self.buf, len(self.buf))

    def run_ms(self, ms: int) -> None:
        for _ in range(ms):
            self.t_us += 1000
            self.lib.pf_host_step(self.t_us)
            self.lib.pf_host_tx(self.buf, len(self.buf))
        log = (ctypes.c_uint64 * 4096)()
        dirs = (ctypes.c_int8 * 4096)()
        while self.lib.pf_host_step_log(log, dirs, 4096):
            pass


def _move_case() -> Measurement:
    b = _Bench()
    target = [45]

    def one_move() -> None:
        start = b.lib.pf_host_position_usteps()
        b.send(f"MOVE {target[0]}\n".encode())
        b.run_ms(530)  # 520 ms profile at the defaults, in 1 ms main-loop passes
        if abs(b.lib.pf_host_position_usteps() - start) != 1600:
            raise RuntimeError("the bench move did not run")
        target[0] = 90 if target[0] == 45 else 45

    return Measurement(time_ms(one_move, repeat=20, warmup=2), "ms", f"45° = 1600 steps, {ON}")


def _lines_case() -> Measurement:
    b = _Bench()
    # 20 lines at a time: their replies fit the 1 kB TX ring, so none is dropped
    blocks = [b"".join(b"@%d GET vmax\n" % (i + j) for j in range(20)) for i in range(0, 1000, 20)]

    def answer_all() -> None:
        for block in blocks:
            b.send(block)

    return Measurement(time_ms(answer_all, repeat=20), "ms", f"1000 lines, {ON}")


def cases() -> list[Case]:
    return [
        Case("firmware host core: simulate one 45° move", _move_case),
        Case("firmware host core: answer 1000 command lines", _lines_case),
    ]
