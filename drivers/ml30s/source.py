"""One way in: ``open_source(pcap_path_or_udp_port, cal=…)`` gives frames from a file or the wire.

A source iterates :class:`~drivers.types.LidarFrame`, is a context manager, has ``close()`` and
``is_live``, and keeps the running packet accounting in ``assembler.totals`` — the same for a
recording and a live socket, so callers never ask which one they hold.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from drivers.ml30s.calibration import CalCollector, Calibration, load_calibration
from drivers.ml30s.frames import FrameAssembler
from drivers.ml30s.heartbeat import HEARTBEAT_PORT, Heartbeat, parse_heartbeat
from drivers.ml30s.live import DATA_PORT, UdpSource
from drivers.ml30s.packet import PACKET_LEN
from drivers.ml30s.recording import recording_frames
from drivers.pcap import read_udp
from drivers.types import LidarFrame

log = logging.getLogger(__name__)


@runtime_checkable
class LidarSource(Protocol):
    """What a pcap replay and a live socket both are."""

    is_live: bool
    assembler: FrameAssembler

    def __iter__(self) -> Iterator[LidarFrame]: ...

    def __enter__(self) -> LidarSource: ...

    def __exit__(self, *exc: object) -> None: ...

    def close(self) -> None: ...


class PcapSource:
    """Frames from a pcap or pcapng recording.

    Parameters
    ----------
    path : the recording.
    cal : angle table (None: frames with NaN xyz).
    realtime : replay at the recorded pace (host timestamps), else as fast as possible.
    speed : with ``realtime``, how many times faster than recorded.
    port : the data port in the recording; None: the port that carries its point packets
        (:func:`data_port_in_file`), since a recording made on a re-routed port keeps that port.
    device_ip : keep packets from this address only (a recording of several devices).
    table_from_file : with no ``cal``, look for the device's own table in the file first (CAL
        packets on any port, as the vendor SDK does, spec §4.2).
    assembler : extra options for :class:`~drivers.ml30s.frames.FrameAssembler`.

    Heartbeats in the file (UDP 55000) are collected in ``heartbeats`` as they pass.
    """

    is_live = False

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        cal: Calibration | None = None,
        realtime: bool = False,
        speed: float = 1.0,
        port: int | None = DATA_PORT,
        device_ip: str | None = None,
        table_from_file: bool = True,
        **assembler: Any,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed={speed!r}: must be > 0")
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such capture file")
        self.realtime = realtime
        self.speed = speed
        self.port = data_port_in_file(self.path) if port is None else port
        self.device_ip = device_ip
        if cal is None and table_from_file:
            cal = table_in_file(self.path)
        self.assembler = FrameAssembler(cal, **assembler)
        self.heartbeats: list[Heartbeat] = []
        self._closed = False

    def __iter__(self) -> Iterator[LidarFrame]:
        if not self.realtime:  # as fast as possible: in bulk (drivers.ml30s.recording)
            yield from recording_frames(
                self.path, self.assembler, port=self.port, device_ip=self.device_ip,
                heartbeats=self.heartbeats, stop=lambda: self._closed,
            )  # fmt: skip
            if not self._closed:
                yield from self.assembler.finish()
            return
        t0_file: int | None = None
        t0_mono = 0
        for d in read_udp(self.path):
            if self._closed:
                return
            if d.dst[1] == HEARTBEAT_PORT:
                hb = parse_heartbeat(d.payload, source=d.src, t_ns=d.t_ns)
                if hb is not None:
                    self.heartbeats.append(hb)
                continue
            if d.dst[1] != self.port or (self.device_ip and d.src[0] != self.device_ip):
                continue
            if self.realtime:
                if t0_file is None:
                    t0_file, t0_mono = d.t_ns, time.monotonic_ns()
                due = t0_mono + (d.t_ns - t0_file) / self.speed
                wait_s = (due - time.monotonic_ns()) / 1e9
                if wait_s > 0:
                    time.sleep(wait_s)
            yield from self.assembler.push(d.payload, d.t_ns)
        if not self._closed:
            yield from self.assembler.finish()

    def close(self) -> None:
        self._closed = True

    def __enter__(self) -> PcapSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def data_port_in_file(path: str | os.PathLike[str], *, scan: int = 4000) -> int:
    """The UDP port that carries most point-packet-sized datagrams among the first ``scan``.

    The device sends to 2368, but a bench that re-routes the stream (or the simulated bench on
    loopback) records another port; reading it with 2368 would show an empty capture. Falls
    back to 2368 when the file holds no datagram of a point packet's length.
    """
    counts: dict[int, int] = {}
    for i, d in enumerate(read_udp(path)):
        if i >= scan:
            break
        if len(d.payload) == PACKET_LEN and d.dst[1] != HEARTBEAT_PORT:
            counts[d.dst[1]] = counts.get(d.dst[1], 0) + 1
    if not counts:
        return DATA_PORT
    port = max(counts, key=lambda k: counts[k])
    if port != DATA_PORT:
        log.info("%s: point packets on UDP port %d", path, port)
    return port


def table_in_file(path: str | os.PathLike[str]) -> Calibration | None:
    """The first complete set of CAL packets in a recording, as a table (None if there is none)."""
    collector = CalCollector(source=f"{path} (CAL packets)")
    for d in read_udp(path):
        table = collector.add(d.payload)
        if table is not None:
            log.info("%s: using the angle table recorded in the file", path)
            return table
    return None


def _resolve_cal(cal: str | os.PathLike[str] | Calibration | None) -> Calibration | None:
    if cal is None or isinstance(cal, Calibration):
        return cal
    return load_calibration(cal)


def open_source(
    pcap_path_or_udp_port: str | os.PathLike[str] | int,
    *,
    cal: str | os.PathLike[str] | Calibration | None = None,
    realtime: bool = False,
    **options: Any,
) -> PcapSource | UdpSource:
    """Frames from a recording or a live port, behind one interface.

    Parameters
    ----------
    pcap_path_or_udp_port : a ``.pcap``/``.pcapng`` path, or a UDP port (an int, a string of
        digits, or ``udp://[host]:port``) to listen on.
    cal : a ``.cal`` path or a loaded :class:`Calibration` (None: xyz is NaN).
    realtime : recordings only: replay at the recorded pace.
    options : passed on (``port``, ``speed`` for files; ``host``, ``group``, ``record`` for
        live; ``device_ip``, ``ep1``, ``plus_correction``, ``hold_packets`` for both).

    Raises
    ------
    FileNotFoundError, ValueError : no such file, or a bad table or option (names which).
    drivers.errors.LinkLost : the port cannot be bound.
    """
    table = _resolve_cal(cal)
    target = pcap_path_or_udp_port
    if isinstance(target, str) and target.startswith("udp://"):
        host, _, port = target[len("udp://") :].rpartition(":")
        if not port.isdigit():
            raise ValueError(f"{target!r}: expected udp://[host]:port")
        return UdpSource(int(port), cal=table, host=host, **options)
    if isinstance(target, int) or (isinstance(target, str) and target.isdigit()):
        port_no = int(target)
        if not 0 <= port_no < 65536:
            raise ValueError(f"port {port_no}: must be 0..65535 (0 picks a free one)")
        return UdpSource(port_no, cal=table, **options)
    return PcapSource(target, cal=table, realtime=realtime, **options)
