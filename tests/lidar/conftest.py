"""Real ML-30S captures and tables, read with dpkt so the driver's own reader is not the judge."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import dpkt
import numpy as np
import pytest

CAPTURES = {
    # name: (complete frames, slots per frame, frames including partial ones) per SOURCE/spec §5
    "ML30S_A1_Default": (10, 51200, 10),
    "ML30SPlus_Default": (9, 51200, 10),
    "ML30S_A1_downsample_1_2": (14, 25600, 16),
    "ML30S_A1_downsample_1_4": (23, 12800, 24),
}


@dataclass(frozen=True)
class Capture:
    name: str
    pcap: Path
    cal: Path
    complete: int
    slots: int
    frames: int

    def payloads(self, port: int = 2368) -> list[tuple[int, bytes]]:
        """(t_ns, UDP payload) of every datagram to ``port``, through dpkt."""
        out = []
        with open(self.pcap, "rb") as f:
            for ts, buf in dpkt.pcap.Reader(f):
                ip = dpkt.ethernet.Ethernet(buf).data
                udp = ip.data if isinstance(ip, dpkt.ip.IP) else None
                if isinstance(udp, dpkt.udp.UDP) and udp.dport == port:
                    out.append((round(ts * 1_000_000) * 1000, bytes(udp.data)))
        return out

    def table(self) -> np.ndarray:
        """(rows, 17) float64 straight from the text, header lines skipped."""
        lines = [
            ln for ln in self.cal.read_text().splitlines()
            if ln.strip() and not ln.startswith(("#", "VERSION", "Mode"))
        ]  # fmt: skip
        return np.array([[float(v) for v in ln.split()] for ln in lines])


@pytest.fixture(params=sorted(CAPTURES), scope="session")
def capture(request: pytest.FixtureRequest, shared_data: Path) -> Capture:
    name = request.param
    complete, slots, frames = CAPTURES[name]
    base = shared_data / "ml30s"
    return Capture(name, base / f"{name}.pcap", base / f"{name}.cal", complete, slots, frames)


@pytest.fixture(scope="session")
def a1(shared_data: Path) -> Capture:
    base = shared_data / "ml30s"
    name = "ML30S_A1_Default"
    return Capture(name, base / f"{name}.pcap", base / f"{name}.cal", *CAPTURES[name])
