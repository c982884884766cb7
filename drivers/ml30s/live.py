"""Live ML-30S point packets over UDP: one receiver thread, a bounded frame queue, clean stop.

Measured on these machines (``shared/specs/host-stack.md`` §3): a blocking ``recvmsg_into`` in a
dedicated thread costs a few percent of a core at the device's 1,600 packets/s with no loss,
provided the socket buffer rides out GIL stalls. The default 208 KB buffer holds only 61 ms of
packets, so the receiver asks for 8 MiB and reads back what the kernel granted; Linux caps it at
``net.core.rmem_max`` (stock 212992) and the receiver warns when that happened.

Kernel receive timestamps (``SO_TIMESTAMPNS``) give each datagram's host time, the clock pcap
uses; ``IP_PKTINFO`` gives its destination address (broadcast, multicast or unicast) for the
recording. The thread also decodes: a full frame costs about a millisecond every 100 ms.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import queue
import socket
import struct
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

from drivers.errors import DeviceTimeout, LinkLost
from drivers.ml30s.calibration import Calibration
from drivers.ml30s.frames import FrameAssembler
from drivers.pcap import PcapWriter
from drivers.types import LidarFrame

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


class UdpSource:
    """Live frames from an ML-30S: iterate, or :meth:`read` one; a context manager.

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
    assembler : extra options for :class:`~drivers.ml30s.frames.FrameAssembler`.
    """

    is_live = True

    def __init__(
        self,
        port: int = DATA_PORT,
        *,
        cal: Calibration | None = None,
        host: str = "",
        group: str | None = None,
        iface: str = "0.0.0.0",
        device_ip: str | None = None,
        record: str | os.PathLike[str] | None = None,
        max_frames: int = 16,
        rcvbuf_bytes: int = RCVBUF_BYTES,
        **assembler: Any,
    ) -> None:
        if max_frames < 1:
            raise ValueError(f"max_frames={max_frames}: must be >= 1")
        self.device_ip = device_ip
        self.assembler = FrameAssembler(cal, **assembler)
        self.datagrams = 0
        self.bytes = 0
        self.foreign = 0
        self.frames_dropped = 0
        self._q: queue.Queue[LidarFrame] = queue.Queue(maxsize=max_frames)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._error: Exception | None = None
        self._sock = open_udp_socket(
            port, host=host, group=group, iface=iface, rcvbuf_bytes=rcvbuf_bytes
        )
        self.port: int = self._sock.getsockname()[1]
        self.url = f"udp://{host or '0.0.0.0'}:{self.port}"
        self.rcvbuf_bytes = granted_rcvbuf_bytes(self._sock)
        self._writer = PcapWriter(record) if record is not None else None
        self._thread = threading.Thread(target=self._run, name=f"ml30s {self.url}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ thread

    def _run(self) -> None:
        buf = bytearray(65536)
        view = memoryview(buf)
        last_rx = time.monotonic()
        try:
            while not self._stop.is_set():
                try:
                    n, anc, _flags, addr = self._sock.recvmsg_into([view], _ANC_SIZE)
                except TimeoutError:
                    if time.monotonic() - last_rx > _IDLE_S:
                        self._deliver(self.assembler.finish())
                    continue
                last_rx = time.monotonic()
                t_ns, dst = _ancillary(anc)
                if t_ns is None:
                    t_ns = time.time_ns()
                payload = bytes(view[:n])
                with self._lock:
                    self.datagrams += 1
                    self.bytes += n
                if self._writer is not None:
                    self._writer.write_udp(
                        payload, t_ns, src=addr, dst=(dst or "255.255.255.255", self.port)
                    )
                if self.device_ip is not None and addr[0] != self.device_ip:
                    self.foreign += 1
                    continue
                self._deliver(self.assembler.push(payload, t_ns))
        except OSError as exc:
            if not self._stop.is_set():
                self._error = LinkLost(f"{self.url}: {exc.strerror or exc}")
                log.error("%s", self._error)
        except ValueError as exc:  # an angle table that does not fit the packets: bad input
            log.error("%s: receiver stopped: %s", self.url, exc)
            self._error = exc
        except Exception as exc:  # a receiver must not die silently: the reader hears of it
            log.exception("%s: receiver stopped", self.url)
            self._error = LinkLost(f"{self.url}: receiver stopped: {exc}")
        finally:
            try:
                self._deliver(self.assembler.finish())
            except Exception as exc:
                # The open frames fail as the last one did (a bad table): the error already
                # stands; what must not fail is telling the reader the stream has ended.
                log.debug("%s: open frames not delivered: %s", self.url, exc)
                if self._error is None:
                    self._error = LinkLost(f"{self.url}: receiver stopped: {exc}")
            finally:
                self._done.set()

    def _deliver(self, frames: list[LidarFrame]) -> None:
        for frame in frames:
            while True:
                try:
                    self._q.put_nowait(frame)
                    break
                except queue.Full:
                    # The consumer lags: the oldest frame goes, so what it gets next is fresh.
                    try:
                        self._q.get_nowait()
                    except queue.Empty:
                        continue
                    with self._lock:
                        self.frames_dropped += 1

    # ------------------------------------------------------------------ consumer

    def read(self, timeout_s: float | None = None) -> LidarFrame:
        """The next frame.

        Raises
        ------
        DeviceTimeout : none within ``timeout_s``.
        LinkLost : the source was closed or the socket failed.
        ValueError : the angle table does not fit the packets (the message names its file);
            the receiver stopped at the first frame it could not decode.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            wait = _POLL_S if deadline is None else min(_POLL_S, deadline - time.monotonic())
            try:
                return self._q.get(timeout=max(wait, 0.0))
            except queue.Empty:
                if self._done.is_set() and self._q.empty():
                    raise self._error or LinkLost(f"{self.url}: source closed") from None
                if deadline is not None and time.monotonic() >= deadline:
                    raise DeviceTimeout(f"{self.url}: no frame within {timeout_s} s") from None

    def __iter__(self) -> Iterator[LidarFrame]:
        while True:
            try:
                yield self.read()
            except LinkLost:
                if self._error is not None:
                    raise
                return

    def counters(self) -> dict[str, Any]:
        """Live counters: datagrams and bytes received, packet accounting, frames."""
        with self._lock:
            out: dict[str, Any] = {
                "datagrams": self.datagrams,
                "bytes": self.bytes,
                "foreign": self.foreign,
                "frames_dropped": self.frames_dropped,
            }
        a = self.assembler
        out.update(
            frames=a.frames_delivered, complete_frames=a.complete_frames, frames_lost=a.frames_lost
        )
        out["packets"] = a.totals.as_dict()
        out["rcvbuf_bytes"] = self.rcvbuf_bytes
        return out

    def close(self) -> None:
        """Stop the thread, deliver what is open, close the socket and any recording."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5 * _POLL_S + 1)
        self._sock.close()
        if self._writer is not None:
            self._writer.close()

    def __enter__(self) -> UdpSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
