"""Live ML-30S point packets over UDP: one receiver thread, a bounded frame queue, clean stop.

Measured on these machines (``shared/specs/host-stack.md`` §3): a blocking ``recvmsg_into`` in a
dedicated thread costs a few percent of a core at the device's 1,600 packets/s with no loss,
provided the socket buffer rides out GIL stalls. The default 208 KB buffer holds only 61 ms of
packets, so the receiver asks for 8 MiB and reads back what the kernel granted; Linux caps it at
``net.core.rmem_max`` (stock 212992) and the receiver warns when that happened.

Kernel receive timestamps (``SO_TIMESTAMPNS``) give each datagram's host time, the clock pcap
uses; ``IP_PKTINFO`` gives its destination address (broadcast, multicast or unicast) for the
recording. The thread also decodes: a full frame costs about a millisecond every 100 ms.

The thread and its bounded frame queue are :class:`drivers.reader.BoundedReader`; which datagrams
are the device's and how they become frames is :mod:`drivers.ml30s.datagrams`, shared with the
pcap source.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
import socket
import struct
import sys
import threading
from collections.abc import Callable, Iterator
from typing import Any

from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.errors import LinkLost
from drivers.ml30s.calibration import AngleTable
from drivers.ml30s.datagrams import PacketFilter, frames_from, lidar_counters
from drivers.ml30s.frames import FrameAssembler
from drivers.pcap import PcapWriter, UdpDatagram
from drivers.reader import BoundedReader
from drivers.types import LidarFrame, SourceBase

log = logging.getLogger(__name__)

DATA_PORT = 2368
RCVBUF_BYTES = 8 << 20
# Linux values; Python does not export them everywhere.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
IP_PKTINFO = getattr(socket, "IP_PKTINFO", 8)
_ANC_SIZE = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(12)
_POLL_S = 0.2  # how often a blocked receive wakes to see whether it should stop
_IDLE_S = 1.0  # a silence this long ends the stream: open frames are delivered


def open_udp_socket(
    port: int,
    *,
    host: str = "",
    group: str | None = None,
    iface: str = "0.0.0.0",
    rcvbuf_bytes: int = RCVBUF_BYTES,
) -> socket.socket:
    """A UDP socket bound to ``port`` for broadcast, unicast or (with ``group``) multicast.

    ``iface`` is the local address of the interface to join ``group`` on (0.0.0.0: the one the
    routing table picks). Port 0 binds a free port (``getsockname`` tells which).

    Raises
    ------
    ValueError : ``group`` is not an IPv4 multicast address.
    LinkLost : the port cannot be bound (the message names it).
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
        granted = granted_rcvbuf_bytes(sock)
        if granted < rcvbuf_bytes:
            log.warning(
                "udp port %d: receive buffer capped at %d B (asked for %d B) by "
                "net.core.rmem_max; raise it: sysctl -w net.core.rmem_max=%d",
                port, granted, rcvbuf_bytes, rcvbuf_bytes,
            )  # fmt: skip
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            sock.setsockopt(socket.IPPROTO_IP, IP_PKTINFO, 1)
        except OSError:
            log.info("udp port %d: no kernel timestamps; using the clock at receive", port)
        if group is not None:
            try:
                g = ipaddress.IPv4Address(group)
            except ValueError:
                g = None  # not even an address: the same answer as a unicast one
            if g is None or not g.is_multicast:
                raise ValueError(f"group={group!r}: not an IPv4 multicast address")
            mreq = struct.pack("4s4s", g.packed, socket.inet_aton(iface))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise LinkLost(f"udp://{host or '0.0.0.0'}:{port}: {exc.strerror or exc}") from exc
    except ValueError:
        sock.close()
        raise
    sock.settimeout(_POLL_S)
    return sock


def granted_rcvbuf_bytes(sock: socket.socket) -> int:
    """The receive buffer the kernel granted ``sock``, in the bytes ``SO_RCVBUF`` asks for.

    Linux stores and reports twice the size asked for (the other half pays for its bookkeeping,
    socket(7)), so the read-back is halved there; comparing the raw read-back with the request
    would miss a cap anywhere between half the request and the request.
    """
    got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    return got // 2 if sys.platform.startswith("linux") else got


def _ancillary(anc: list[tuple[int, int, bytes]]) -> tuple[int | None, str | None]:
    t_ns = dst = None
    for level, kind, data in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack("qq", data[:16])
            t_ns = sec * 1_000_000_000 + nsec
        elif level == socket.IPPROTO_IP and kind == IP_PKTINFO and len(data) >= 12:
            dst = socket.inet_ntoa(data[8:12])
    return t_ns, dst


class UdpSource(SourceBase):
    """Live frames from an ML-30S (a :class:`~drivers.types.LidarSource`).

    Parameters
    ----------
    port : the data port (2368 by default on the device; 0 picks a free one, see ``port``).
    cal : angle table (None: frames with NaN xyz).
    host : local address to bind ("" = all, which receives broadcasts).
    group : a multicast group to join (on interface ``iface``, a local address).
    device_ip : accept packets from this address only (others are counted and dropped).
    record : also write every datagram received on the port to this pcap file.
    max_frames : frames the queue holds; when the consumer lags the oldest is dropped (counted).
    rcvbuf_bytes : receive buffer to ask for.
    hold_packets, ep1, plus_correction : the frame assembly's options
        (:class:`~drivers.ml30s.frames.FrameAssembler`).
    clock : stamps a datagram the kernel did not stamp (waits on the wire are real time).

    ``assembler`` is the frame assembler at work (its running ``totals``); callers that hold
    "a LiDAR source" read ``counters()`` instead.
    """

    is_live = True

    def __init__(
        self,
        port: int = DATA_PORT,
        *,
        cal: AngleTable | None = None,
        host: str = "",
        group: str | None = None,
        iface: str = "0.0.0.0",
        device_ip: str | None = None,
        record: str | os.PathLike[str] | None = None,
        max_frames: int = 16,
        rcvbuf_bytes: int = RCVBUF_BYTES,
        hold_packets: int = 32,
        ep1: bool = False,
        plus_correction: bool = False,
        clock: Clock = SYSTEM_CLOCK,
    ) -> None:
        if max_frames < 1:
            raise ValueError(f"max_frames={max_frames}: must be >= 1")
        self.device_ip = device_ip
        self.clock = clock
        self.assembler = FrameAssembler(
            cal, hold_packets=hold_packets, ep1=ep1, plus_correction=plus_correction
        )
        self._keep = PacketFilter(device_ip=device_ip)
        self.datagrams = 0
        self.bytes = 0
        self._lock = threading.Lock()
        self._sock = open_udp_socket(
            port, host=host, group=group, iface=iface, rcvbuf_bytes=rcvbuf_bytes
        )
        self.port: int = self._sock.getsockname()[1]
        self.url = f"udp://{host or '0.0.0.0'}:{self.port}"
        self.rcvbuf_bytes = granted_rcvbuf_bytes(self._sock)
        try:
            # The decoder's compiled kernel loaded before the reader starts (the socket is
            # bound, so what the device sends meanwhile waits in its buffer).
            from drivers.ml30s.fastdecode import ready

            ready()
            self._writer = PcapWriter(record) if record is not None else None
        except BaseException:
            self._sock.close()
            raise
        self._reader: BoundedReader[LidarFrame] = BoundedReader(
            self._produce, url=self.url, max_items=max_frames,
            timeout_message=lambda s: f"no frame within {s} s",
        )  # fmt: skip
        self._reader.start()

    @property
    def foreign(self) -> int:
        """Datagrams on the port from another sender than ``device_ip``."""
        return self._keep.foreign

    @property
    def frames_dropped(self) -> int:
        return self._reader.dropped

    # ------------------------------------------------------------------ thread
    def _produce(self, put: Callable[[LidarFrame], None], stopping: Callable[[], bool]) -> None:
        try:
            for frame in frames_from(self._datagrams(stopping), self._keep, self.assembler):
                put(frame)
        except BaseException:
            # The open frames go out before the error: they were received whole. If they fail
            # as the last one did (a bad table), the first error is the one that stands.
            with contextlib.suppress(Exception):
                for frame in self.assembler.finish():
                    put(frame)
            raise

    def _datagrams(self, stopping: Callable[[], bool]) -> Iterator[UdpDatagram | None]:
        """The port's datagrams as they come (recorded first); None after a silence."""
        buf = bytearray(65536)
        view = memoryview(buf)
        clock, wire = self.clock, SYSTEM_CLOCK  # silence on a real wire is real time
        last_rx = wire.monotonic_ns()
        while not stopping():
            try:
                n, anc, _flags, addr = self._sock.recvmsg_into([view], _ANC_SIZE)
            except TimeoutError:
                if wire.monotonic_ns() - last_rx > _IDLE_S * 1e9:
                    yield None
                continue
            last_rx = wire.monotonic_ns()
            t_ns, dst = _ancillary(anc)
            if t_ns is None:
                t_ns = clock.time_ns()
            d = UdpDatagram(
                t_ns, (addr[0], addr[1]), (dst or "255.255.255.255", self.port), bytes(view[:n])
            )
            with self._lock:
                self.datagrams += 1
                self.bytes += n
            if self._writer is not None:
                self._writer.write_udp(d.payload, t_ns, src=d.src, dst=d.dst)
            yield d

    # ------------------------------------------------------------------ consumer
    def read(self, timeout_s: float | None = None) -> LidarFrame:
        """The next frame.

        Raises
        ------
        DeviceTimeout : none within ``timeout_s``.
        EndOfStream : the source was closed (a ``LinkLost``).
        LinkLost : the socket failed.
        ValueError : the angle table does not fit the packets (the message names its file);
            the receiver stopped at the first frame it could not decode.
        """
        return self._reader.get(timeout_s)

    def counters(self) -> dict[str, Any]:
        """Live counters: datagrams and bytes received, packet accounting, frames."""
        with self._lock:
            out: dict[str, Any] = {"datagrams": self.datagrams, "bytes": self.bytes}
        queued = self._reader.counters()
        out.update(lidar_counters(self.assembler, self._keep))
        out.update(frames_dropped=queued["dropped"], rcvbuf_bytes=self.rcvbuf_bytes,
                   items=queued["items"], dropped=queued["dropped"])  # fmt: skip
        return out

    def close(self) -> None:
        """Stop the thread, deliver what is open, close the socket and any recording."""
        self._reader.stop()
        self._sock.close()
        if self._writer is not None:
            self._writer.close()
            self._writer = None
