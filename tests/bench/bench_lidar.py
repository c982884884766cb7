"""Figures of the ML-30S driver: decode per frame, assembly, pcap reading, receiver CPU share."""

from __future__ import annotations

import functools
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from tests.bench.run import Case, Measurement, as_avx2, simd_level
from tests.conftest import shared_data_dir

ON_ONE_CORE = f"1 core, {simd_level(numba=True)}, CPU time"


def time_ms(fn: Callable[[], object], *, repeat: int = 30, warmup: int = 3) -> float:
    """Median CPU time of ``fn()`` in ms: on a shared machine the wall time of one core's work
    says more about the neighbours than about the code. Equal to the wall time when the core is
    free (the work is single-threaded)."""
    import statistics

    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeat):
        t0 = time.process_time_ns()
        fn()
        samples.append((time.process_time_ns() - t0) / 1e6)
    return statistics.median(samples)
DEVICE_RATE = 1600  # packets/s of a full-rate ML30S (160 packets per frame, 10 Hz)
REPO = Path(__file__).resolve().parents[2]


def _a1() -> tuple[Path, Path]:
    base = shared_data_dir() / "ml30s"
    return base / "ML30S_A1_Default.pcap", base / "ML30S_A1_Default.cal"


def _frame_inputs():
    from drivers.ml30s import layout_of, load_calibration
    from drivers.ml30s.packet import decode_headers
    from drivers.pcap import read_udp

    pcap, cal_path = _a1()
    cal = load_calibration(cal_path)
    payloads = [d.payload for d in read_udp(pcap, port=2368)][:160]
    packets = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(160, 1304).copy()
    layout = layout_of(0x04, 0xFF, 1)
    cal.directions(layout)  # the per-layout table is built once per source, not per frame
    return packets, decode_headers(packets).t_ns, layout, cal, payloads


def _decode_case() -> Measurement:
    from drivers.ml30s import decode_frame
    from drivers.ml30s.packet import slot_tables

    packets, t_ns, layout, cal, _ = _frame_inputs()
    filled = np.ones(160, dtype=bool)
    tables = (slot_tables(layout), np.arange(layout.n_slots, dtype=np.int32))
    median = time_ms(
        lambda: decode_frame(packets, filled, t_ns, layout, cal, tables=tables),
        repeat=200, warmup=10,
    )  # fmt: skip
    return Measurement(median, "ms", f"51,200-slot ML30S frame with XYZ, {ON_ONE_CORE}")


def _assemble_case() -> Measurement:
    from drivers.ml30s import FrameAssembler
    from drivers.pcap import read_udp

    _, _, _, cal, _ = _frame_inputs()
    pcap, _ = _a1()
    payloads = [d.payload for d in read_udp(pcap, port=2368)]
    packets = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(-1, 1304)
    t_host = np.arange(len(packets), dtype=np.int64)

    def run() -> None:
        asm = FrameAssembler(cal)
        asm.push_batch(packets, t_host)
        asm.finish()

    median = time_ms(run, repeat=10, warmup=1) / 10
    return Measurement(median, "ms", f"per frame: 160 packets in bulk + decode, {ON_ONE_CORE}")


def _push_case() -> Measurement:
    from drivers.ml30s import FrameAssembler
    from drivers.pcap import read_udp

    _, _, _, cal, _ = _frame_inputs()
    pcap, _ = _a1()
    all_payloads = [d.payload for d in read_udp(pcap, port=2368)]

    def run() -> None:
        asm = FrameAssembler(cal)
        for i, p in enumerate(all_payloads):
            asm.push(p, i)
        asm.finish()

    median = time_ms(run, repeat=10, warmup=1) / 10
    return Measurement(
        median, "ms", f"per frame: 160 packets one by one (live path) + decode, {ON_ONE_CORE}"
    )


_LONG: dict[str, Path] = {}
LONG_REPEATS = 30  # the A1 capture's 10 frames 30 times over: a 30 s recording


def _long_recording() -> Path:
    """ML30S_A1_Default.pcap repeated, device and host time running on: 300 frames, 30 s."""
    if "path" not in _LONG:
        import tempfile

        from drivers.pcap import PcapWriter, read_udp

        pcap, _ = _a1()
        data = list(read_udp(pcap, port=2368))
        out = Path(tempfile.mkdtemp(prefix="bench-lidar-")) / "long.pcap"
        with PcapWriter(out) as w:
            for r in range(LONG_REPEATS):
                for d in data:
                    b = bytearray(d.payload)
                    sec = int.from_bytes(b[1284:1290], "big") + r  # 10 frames = 1 s
                    b[1284:1290] = sec.to_bytes(6, "big")
                    w.write_udp(bytes(b), d.t_ns + r * 1_000_000_000, src=d.src, dst=d.dst)
        _LONG["path"] = out
    return _LONG["path"]


_REPLAY: dict[str, tuple[float, int]] = {}


def _replay_wall_s() -> tuple[float, int]:
    """Median wall time of replaying the long recording to XYZ frames, and its frames (once)."""
    if "got" not in _REPLAY:
        _REPLAY["got"] = _time_replay()
    return _REPLAY["got"]


def _time_replay() -> tuple[float, int]:
    from drivers.ml30s import PcapSource

    _, cal_path = _a1()
    from drivers.ml30s import load_calibration

    cal = load_calibration(cal_path)
    path = _long_recording()
    frames = 0

    def run() -> None:
        nonlocal frames
        with PcapSource(path, cal=cal, port=2368) as src:
            frames = sum(1 for _ in src)

    return time_ms(run, repeat=5, warmup=1) / 1000, frames


def _replay_frame_case() -> Measurement:
    wall_s, frames = _replay_wall_s()
    return Measurement(
        1000 * wall_s / frames, "ms",
        f"per frame: pcap read + assemble + XYZ, {frames}-frame recording, {ON_ONE_CORE}",
    )  # fmt: skip


def _replay_speed_case() -> Measurement:
    wall_s, frames = _replay_wall_s()
    return Measurement(
        frames / 10 / wall_s, "x real time",
        f"replay of a {frames / 10:.0f} s recording to XYZ frames (10 frames/s), {ON_ONE_CORE}",
    )  # fmt: skip


def _pcap_read_case() -> Measurement:
    from drivers.pcap import read_udp

    pcap, _ = _a1()
    n = sum(1 for _ in read_udp(pcap))
    median = time_ms(lambda: sum(1 for _ in read_udp(pcap)), repeat=20, warmup=2)
    return Measurement(
        n / (median / 1000) / 1e3, "k pkt/s", f"ML30S_A1_Default.pcap, {ON_ONE_CORE}"
    )


def _receiver_cpu_case() -> Measurement:
    from drivers.ml30s import UdpSource, load_calibration

    pcap, cal_path = _a1()
    repeat = 3  # 4,800 packets: 3 s at the device's rate
    all_cpus = set(range(os.cpu_count() or 1))

    def unpin() -> None:  # the sender must not compete for the receiver's core
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, all_cpus)

    with UdpSource(0, host="127.0.0.1", cal=load_calibration(cal_path)) as src:
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.monotonic()
        subprocess.run(
            [sys.executable, "-m", "tests.lidar.sender", str(pcap), "127.0.0.1", str(src.port),
             "--rate", str(DEVICE_RATE), "--repeat", str(repeat)],
            cwd=REPO, check=True, capture_output=True, preexec_fn=unpin,
        )  # fmt: skip
        time.sleep(0.05)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        wall = time.monotonic() - t0
        got = src.counters()["datagrams"]
    if got != 1600 * repeat:
        raise RuntimeError(f"receiver got {got} of {1600 * repeat} datagrams")
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return Measurement(
        100 * cpu / wall, "% of a core",
        f"{DEVICE_RATE} pkt/s for {wall:.1f} s, receive + assemble + decode, {ON_ONE_CORE}",
    )  # fmt: skip


def cases() -> list[Case]:
    return [
        Case("lidar decode, full frame", _decode_case),
        Case("lidar assemble + decode, per frame", _assemble_case),
        Case("lidar assemble + decode, one push a packet", _push_case),
        Case("lidar pcap -> XYZ, per frame", _replay_frame_case),
        Case("lidar replay speed", _replay_speed_case),
        Case("lidar pcap -> XYZ, per frame, as on AVX2",
             functools.partial(as_avx2, __name__, "_replay_frame_case")),
        Case("lidar replay speed, as on AVX2",
             functools.partial(as_avx2, __name__, "_replay_speed_case")),
        Case("lidar pcap read rate", _pcap_read_case),
        Case("lidar receiver CPU at line rate", _receiver_cpu_case),
    ]
