"""A recording's datagrams into an assembler in bulk: a chunk of the file at a time, not a packet.

Replaying a capture through :meth:`FrameAssembler.push` one datagram at a time costs ~20 µs a
packet in Python (3 ms a frame); here a chunk's records are parsed as arrays
(:func:`drivers.pcap.read_udp_batches`) and each run of point packets goes to
:meth:`FrameAssembler.push_batch`, which gives the same frames and counts. Heartbeats are parsed
as they pass; any other datagram on the data port (a CAL packet, a marker, garbage) goes by
``push`` in its place in the stream.
"""

from __future__ import annotations

import ipaddress
import os
from collections.abc import Callable, Iterator

import numpy as np

from drivers.ml30s.frames import FrameAssembler
from drivers.ml30s.heartbeat import HEARTBEAT_PORT, Heartbeat, parse_heartbeat
from drivers.ml30s.packet import PACKET_LEN
from drivers.pcap import UdpBatch, read_udp_batches
from drivers.types import LidarFrame

_HEARTBEAT, _POINTS, _OTHER = 0, 1, 2


def _address(device_ip: str | None) -> int | None:
    """The address to keep as an int; -1 (matches nothing) for text no datagram can carry."""
    if device_ip is None or device_ip == "":
        return None
    try:
        return int(ipaddress.IPv4Address(device_ip))
    except ValueError:
        return -1


def recording_frames(
    path: str | os.PathLike[str],
    assembler: FrameAssembler,
    *,
    port: int,
    device_ip: str | None = None,
    heartbeats: list[Heartbeat] | None = None,
    stop: Callable[[], bool] = lambda: False,
) -> Iterator[LidarFrame]:
    """Frames of a recording's data port, through ``assembler`` (not finished at the end).

    Parameters
    ----------
    path : a pcap or pcapng file.
    assembler : receives every datagram to ``port`` (from ``device_ip`` only, when given).
    heartbeats : where heartbeats (UDP 55000) are appended as they pass.
    stop : checked between runs of datagrams; True ends the replay.
    """
    src = _address(device_ip)
    for batch in read_udp_batches(path):
        if stop():
            return
        hb = batch.dst_port == HEARTBEAT_PORT
        data = ~hb & (batch.dst_port == port)
        if src is not None:
            data &= batch.src_ip.astype(np.int64) == src
        rows = np.flatnonzero(hb | data)
        kind = np.where(hb[rows], _HEARTBEAT, np.where(batch.length[rows] == PACKET_LEN,
                                                       _POINTS, _OTHER))  # fmt: skip
        yield from _runs(batch, rows, kind, assembler, heartbeats, stop)


def _runs(
    batch: UdpBatch,
    rows: np.ndarray,
    kind: np.ndarray,
    assembler: FrameAssembler,
    heartbeats: list[Heartbeat] | None,
    stop: Callable[[], bool],
) -> Iterator[LidarFrame]:
    # Runs of point packets end where anything else lies between them in the file.
    edges = np.flatnonzero((kind[1:] != kind[:-1]) | (kind[1:] != _POINTS)) + 1
    for seg in np.split(np.arange(len(rows)), edges):
        if not len(seg) or stop():
            continue
        k = int(kind[seg[0]])
        if k == _POINTS:
            r = rows[seg]
            yield from assembler.push_batch(batch.stack(r, PACKET_LEN), batch.t_ns[r])
            continue
        i = int(rows[seg[0]])
        if k == _HEARTBEAT:
            d = batch.datagram(i)
            beat = parse_heartbeat(d.payload, source=d.src, t_ns=d.t_ns)
            if beat is not None and heartbeats is not None:
                heartbeats.append(beat)
        else:
            yield from assembler.push(batch.payload(i), int(batch.t_ns[i]))
