"""One way in: ``open_source(pcap_path_or_udp_port, cal=…)`` gives frames from a file or the wire.

Both readers satisfy :class:`~drivers.types.LidarSource` (``read(timeout_s)``, iteration,
``is_live``, ``counters()``, ``close()``, a context manager), so callers never ask which one they
hold. Both sit on the same packet layer (:mod:`drivers.ml30s.datagrams`): their datagrams pass one
``PacketFilter`` (data port, sender, heartbeats) and one batcher into frames.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.errors import EndOfStream
from drivers.ml30s.calibration import AngleTable, CalCollector, load_calibration
from drivers.ml30s.datagrams import PacketFilter, frames_from, lidar_counters
from drivers.ml30s.frames import FrameAssembler
from drivers.ml30s.heartbeat import HEARTBEAT_PORT
from drivers.ml30s.live import DATA_PORT, UdpSource
from drivers.ml30s.packet import PACKET_LEN
from drivers.ml30s.recording import recording_frames
from drivers.pcap import UdpDatagram, read_udp
from drivers.types import LidarFrame, LidarSource, SourceBase

__all__ = ["LidarSource", "PcapSource", "UdpSource", "open_source"]

log = logging.getLogger(__name__)


class PcapSource(SourceBase):
    """Frames from a pcap or pcapng recording (a :class:`~drivers.types.LidarSource`).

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
    hold_packets, ep1, plus_correction : the frame assembly's options
        (:class:`~drivers.ml30s.frames.FrameAssembler`).
    clock : with ``realtime``, the clock the pacing waits on.

    Heartbeats in the file (UDP 55000) are collected in ``heartbeats`` as they pass. ``read``
    never waits on a recording: ``timeout_s`` is accepted and ignored.
    """

    is_live = False

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        cal: AngleTable | None = None,
        realtime: bool = False,
        speed: float = 1.0,
        port: int | None = DATA_PORT,
        device_ip: str | None = None,
        table_from_file: bool = True,
        hold_packets: int = 32,
        ep1: bool = False,
        plus_correction: bool = False,
        clock: Clock = SYSTEM_CLOCK,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed={speed!r}: must be > 0")
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such capture file")
        self.url = str(self.path)
        self.clock = clock
        self.realtime = realtime
        self.speed = speed
        self.port = data_port_in_file(self.path) if port is None else port
        self.device_ip = device_ip
        if cal is None and table_from_file:
            cal = table_in_file(self.path)
        self.assembler = FrameAssembler(
            cal, hold_packets=hold_packets, ep1=ep1, plus_correction=plus_correction
        )
        self._keep = PacketFilter(port=self.port, device_ip=device_ip)
        self.heartbeats = self._keep.heartbeats
        # As fast as possible, a chunk of the file at a time (drivers.ml30s.recording).
        self._frames = (
            frames_from(self._datagrams(), self._keep, self.assembler) if realtime
            else recording_frames(self.path, self._keep, self.assembler, stop=self._is_closed)
        )  # fmt: skip
        self._items = 0
        self._closed = False

    def _datagrams(self) -> Iterator[UdpDatagram]:
        """The file's datagrams, paced by their host timestamps when ``realtime``."""
        t0_file: int | None = None
        t0_mono = 0
        for d in read_udp(self.path):
            if self._closed:
                return
            if self.realtime and d.dst[1] == self.port:
                if t0_file is None:
                    t0_file, t0_mono = d.t_ns, self.clock.monotonic_ns()
                due = t0_mono + (d.t_ns - t0_file) / self.speed
                self.clock.sleep((due - self.clock.monotonic_ns()) / 1e9)
            yield d

    def read(self, timeout_s: float | None = None) -> LidarFrame:
        """The next frame; ``EndOfStream`` at the end of the recording or after ``close``."""
        if not self._closed:
            frame = next(self._frames, None)
            if frame is not None and not self._closed:
                self._items += 1
                return frame
        raise EndOfStream(f"{self.url}: end of recording")

    def counters(self) -> dict[str, Any]:
        """Packet accounting and frames so far (``items``; a file drops none)."""
        out = lidar_counters(self.assembler, self._keep)
        out.update(items=self._items, dropped=0)
        return out

    def close(self) -> None:
        self._closed = True

    def _is_closed(self) -> bool:
        return self._closed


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


def table_in_file(path: str | os.PathLike[str]) -> AngleTable | None:
    """The first complete set of CAL packets in a recording, as a table (None if there is none)."""
    collector = CalCollector(source=f"{path} (CAL packets)")
    for d in read_udp(path):
        table = collector.add(d.payload)
        if table is not None:
            log.info("%s: using the angle table recorded in the file", path)
            return table
    return None


def _resolve_cal(cal: str | os.PathLike[str] | AngleTable | None) -> AngleTable | None:
    if cal is None or isinstance(cal, AngleTable):
        return cal
    return load_calibration(cal)


def open_source(
    pcap_path_or_udp_port: str | os.PathLike[str] | int,
    *,
    cal: str | os.PathLike[str] | AngleTable | None = None,
    realtime: bool = False,
    speed: float = 1.0,
    port: int | None = DATA_PORT,
    host: str = "",
    group: str | None = None,
    record: str | os.PathLike[str] | None = None,
    device_ip: str | None = None,
    hold_packets: int = 32,
    ep1: bool = False,
    plus_correction: bool = False,
    clock: Clock = SYSTEM_CLOCK,
) -> PcapSource | UdpSource:
    """Frames from a recording or a live port, behind one interface.

    Parameters
    ----------
    pcap_path_or_udp_port : a ``.pcap``/``.pcapng`` path, or a UDP port (an int, a string of
        digits, or ``udp://[host]:port``) to listen on.
    cal : a ``.cal`` path or a loaded :class:`AngleTable` (None: xyz is NaN).
    realtime, speed, port : recordings only (:class:`PcapSource`).
    host, group, record : live ports only (:class:`UdpSource`).
    device_ip, hold_packets, ep1, plus_correction, clock : both.

    Raises
    ------
    FileNotFoundError, ValueError : no such file, a bad table, or an option that does not apply
        to the source (names which).
    drivers.errors.LinkLost : the port cannot be bound.
    """
    table = _resolve_cal(cal)
    target = pcap_path_or_udp_port
    both: dict[str, Any] = dict(cal=table, device_ip=device_ip, hold_packets=hold_packets,
                                ep1=ep1, plus_correction=plus_correction, clock=clock)  # fmt: skip
    live_port: int | None = None
    if isinstance(target, str) and target.startswith("udp://"):
        where, _, digits = target[len("udp://") :].rpartition(":")
        if not digits.isdigit():
            raise ValueError(f"{target!r}: expected udp://[host]:port")
        live_port, host = int(digits), where or host
    elif isinstance(target, int) or (isinstance(target, str) and target.isdigit()):
        live_port = int(target)
    if live_port is not None:
        if not 0 <= live_port < 65536:
            raise ValueError(f"port {live_port}: must be 0..65535 (0 picks a free one)")
        for name, value, default in (("realtime", realtime, False), ("speed", speed, 1.0),
                                     ("port", port, DATA_PORT)):  # fmt: skip
            if value != default:
                raise ValueError(f"{name}={value!r}: applies to a recording, not a live port")
        return UdpSource(live_port, host=host, group=group, record=record, **both)
    live_only: tuple[tuple[str, object], ...] = (
        ("host", host or None), ("group", group), ("record", record)
    )
    for name, given in live_only:
        if given is not None:
            raise ValueError(f"{name}={given!r}: applies to a live port, not a recording")
    assert not isinstance(target, int)
    return PcapSource(target, realtime=realtime, speed=speed, port=port, **both)
