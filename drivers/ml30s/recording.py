"""A recording's datagrams into an assembler in bulk: a chunk of the file at a time, not a packet.

Replaying a capture through :meth:`FrameAssembler.push` one datagram at a time costs ~20 µs a
packet in Python (3 ms a frame); here a chunk's records are parsed as arrays
(:func:`drivers.pcap.read_udp_batches`), the :class:`~drivers.ml30s.datagrams.PacketFilter`'s
rules are applied to all of them at once, and each run of point packets goes to
:meth:`FrameAssembler.push_batch`, which gives the same frames and counts. Any other datagram
the filter keeps (a CAL packet, a marker, garbage) goes by ``push`` in its place in the stream.
"""

from __future__ import annotations

import ipaddress
import os
from collections.abc import Callable, Iterator

import numpy as np

from drivers.ml30s.datagrams import PacketFilter
from drivers.ml30s.frames import FrameAssembler
from drivers.ml30s.heartbeat import HEARTBEAT_PORT, parse_heartbeat
from drivers.ml30s.packet import PACKET_LEN
from drivers.pcap import UdpBatch, read_udp_batches
from drivers.types import LidarFrame

_HEARTBEAT, _POINTS, _OTHER = 0, 1, 2


def _address(device_ip: str | None) -> int | None:
    """The sender to keep as an int; -1 (matches no sender) for text no datagram can carry."""
    if device_ip is None:
        return None
    try:
        return int(ipaddress.IPv4Address(device_ip))
    except ValueError:
        return -1


def recording_frames(
    path: str | os.PathLike[str],
    keep: PacketFilter,
    assembler: FrameAssembler,
    *,
    stop: Callable[[], bool] = lambda: False,
) -> Iterator[LidarFrame]:
    """Frames of a recording: what ``frames_from(read_udp(path), keep, assembler)`` gives.

    Parameters
    ----------
    path : a pcap or pcapng file.
    keep : which datagrams are the device's; its heartbeats and ``foreign`` count grow as
        the file is read.
    stop : checked between runs of datagrams; True ends the replay (without the open frames).
    """
    sender = _address(keep.device_ip)
    # reuse: nothing of a batch outlives it (push_batch and push copy what they keep).
    for batch in read_udp_batches(path, reuse=True):
        if stop():
            return
        beat = (batch.dst_port == HEARTBEAT_PORT) & (keep.port != HEARTBEAT_PORT)
        data = ~beat if keep.port is None else ~beat & (batch.dst_port == keep.port)
        if sender is not None:
            foreign = data & (batch.src_ip.astype(np.int64) != sender)
            keep.foreign += int(foreign.sum())
            data &= ~foreign
        rows = np.flatnonzero(beat | data)
        is_points = batch.length[rows] == PACKET_LEN
        kind = np.where(beat[rows], _HEARTBEAT, np.where(is_points, _POINTS, _OTHER))
        yield from _runs(batch, rows, kind, keep, assembler, stop)
    if not stop():
        yield from assembler.finish()


def _runs(
    batch: UdpBatch,
    rows: np.ndarray,
    kind: np.ndarray,
    keep: PacketFilter,
    assembler: FrameAssembler,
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
            hb = parse_heartbeat(d.payload, source=d.src, t_ns=d.t_ns)
            if hb is not None:
                keep.heartbeats.append(hb)
        else:
            yield from assembler.push(batch.payload(i), int(batch.t_ns[i]))
