"""The packet layer under every LiDAR source: which datagrams are the device's, and the batcher.

As in ouster-sdk's "packet source → batcher → scans": a live port (``live.UdpSource``) and a
recording (``source.PcapSource``) each yield :class:`~drivers.pcap.UdpDatagram` records; one
:class:`PacketFilter` decides which of them are the device's point packets (data port, sender)
and collects the heartbeats that pass; :func:`frames_from` feeds the kept ones to a
:class:`~drivers.ml30s.frames.FrameAssembler` and yields the frames it completes. Nothing here
opens a socket or a file.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

# The module, not its names: heartbeat imports the live receiver's socket helper, which imports
# this module, so its names exist only once that cycle has finished importing.
from drivers.ml30s import heartbeat as _heartbeat
from drivers.ml30s.frames import FrameAssembler
from drivers.pcap import UdpDatagram
from drivers.types import LidarFrame

__all__ = ["PacketFilter", "frames_from", "lidar_counters"]


@dataclass
class PacketFilter:
    """Keeps the datagrams of one device's data port.

    port : the data port; None keeps any port (a socket bound to one port sees no other).
    device_ip : keep packets from this sender only; others on the data port are counted in
        ``foreign`` and dropped. None keeps every sender.
    heartbeats : the device heartbeats (UDP 55000) that passed, parsed, in arrival order.
    """

    port: int | None = None
    device_ip: str | None = None
    foreign: int = 0
    heartbeats: list[_heartbeat.Heartbeat] = field(default_factory=list)

    def accept(self, d: UdpDatagram) -> bool:
        """True when ``d`` is a datagram of the device's data port."""
        beat_port = _heartbeat.HEARTBEAT_PORT
        if d.dst[1] == beat_port and self.port != beat_port:
            hb = _heartbeat.parse_heartbeat(d.payload, source=d.src, t_ns=d.t_ns)
            if hb is not None:
                self.heartbeats.append(hb)
            return False
        if self.port is not None and d.dst[1] != self.port:
            return False
        if self.device_ip is not None and d.src[0] != self.device_ip:
            self.foreign += 1
            return False
        return True


def frames_from(
    datagrams: Iterable[UdpDatagram | None], keep: PacketFilter, assembler: FrameAssembler
) -> Iterator[LidarFrame]:
    """The batcher: datagrams in arrival order → frames, as each completes.

    A ``None`` in ``datagrams`` means the wire fell quiet: the frames still open are delivered
    (the last one may be partial). At the end of ``datagrams`` the same happens.
    """
    for d in datagrams:
        if d is None:
            yield from assembler.finish()
        elif keep.accept(d):
            yield from assembler.push(d.payload, d.t_ns)
    yield from assembler.finish()


def lidar_counters(assembler: FrameAssembler, keep: PacketFilter) -> dict[str, Any]:
    """The accounting both LiDAR sources report: frames, packets (DESIGN.md), the device seen."""
    a = assembler
    return {
        "device": a.layout.model if a.layout else "",
        "frames": a.frames_delivered,
        "complete_frames": a.complete_frames,
        "frames_lost": a.frames_lost,
        "packets": a.totals.as_dict(),
        "foreign": keep.foreign,
    }
