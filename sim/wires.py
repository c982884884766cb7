"""The sim's devices on their wires: the camera's frame stream (TCP) and the LiDAR's UDP packets.

The camera record is the format documented in ``drivers/camera.py``, written here on its own
(26-byte big-endian header, JSON metadata, the luma plane); ``drivers.camera`` reads it. The
LiDAR side sends each 1304-byte packet as one UDP datagram at its scheduled bench time (250 µs
apart, 100 ms per frame, ``ml30s.md`` §9), from a socket bound on loopback.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import queue
import socket
import struct
import threading
import time
from collections.abc import Callable

import numpy as np

from drivers.errors import DriverError
from drivers.types import Frame

log = logging.getLogger(__name__)


class Busy(DriverError):
    """Raised when a wire the bench would serve on is held by another process: a TCP or UDP port
    in use, a pty link another live server holds. The command line exits 3 with the message."""


def listen_tcp(host: str, port: int, *, what: str) -> socket.socket:
    """A listening TCP socket on ``host:port`` (0: a free port); ``Busy`` naming ``what`` and the
    port when another process has it."""
    try:
        return socket.create_server((host, port))
    except OSError as exc:
        if exc.errno in (errno.EADDRINUSE, errno.EACCES):
            raise Busy(f"{what} {host}:{port}: {os.strerror(exc.errno)} (another process has it; "
                       f"give another port, or 0 for a free one)") from exc
        raise

_FRAME_HEADER = struct.Struct(">4sBBHHIqI")


def encode_frame_record(frame: Frame) -> bytes:
    """One frame as a stream record: b"PFFR", 1, 0, W, H, seq, t_ns, len(meta), meta, luma."""
    img = np.ascontiguousarray(frame.image, np.uint8)
    h, w = img.shape
    meta = json.dumps(frame.meta, allow_nan=False).encode()
    head = _FRAME_HEADER.pack(b"PFFR", 1, 0, w, h, frame.seq & 0xFFFFFFFF, frame.t_ns, len(meta))
    return head + meta + img.tobytes()


def check_wires(*, camera_port: int = 0, cal_port: int | None = None,
                pty_link: str | None = None) -> None:
    """``Busy`` at once for a port or link another process holds, before a bench renders its
    scene (the bench finds the same when it binds, seconds later)."""
    from sim.pty_server import PtyController  # it builds on this module

    for port, what in ((camera_port, "camera port"), (cal_port, "LiDAR table port")):
        if port:
            listen_tcp("127.0.0.1", port, what=what).close()
    if pty_link is not None:
        PtyController.check_link(pty_link)


class FrameServer:
    """Serves frames to every client of ``tcp://host:port``; a slow client loses old frames.

    ``publish(frame)`` never blocks the producer: each client has a queue of ``backlog`` records
    and the oldest is dropped when it is full, as a capture card drops frames nobody collects.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, backlog: int = 4,
                 sock: socket.socket | None = None) -> None:
        self._srv = sock if sock is not None else socket.create_server((host, port))
        self.host, self.port = self._srv.getsockname()[:2]
        self.url = f"tcp://{self.host}:{self.port}"
        self._backlog = backlog
        self._clients: list[queue.Queue[bytes | None]] = []
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._running = True
        self.dropped = 0
        self._accept = threading.Thread(target=self._accept_loop, name="frame server", daemon=True)
        self._accept.start()

    def _accept_loop(self) -> None:
        self._srv.settimeout(0.2)
        while self._running:
            try:
                conn, _ = self._srv.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            if not self._running:
                conn.close()
                break
            q: queue.Queue[bytes | None] = queue.Queue(self._backlog)
            with self._lock:
                self._clients.append(q)
                self._conns.append(conn)
            threading.Thread(target=self._send_loop, args=(conn, q), daemon=True,
                             name="frame client").start()

    def _send_loop(self, conn: socket.socket, q: queue.Queue[bytes | None]) -> None:
        try:
            while True:
                rec = q.get()
                if rec is None:
                    break
                conn.sendall(rec)
        except OSError as exc:
            log.info("frame client went away: %s", exc)
        finally:
            with self._lock:
                if q in self._clients:
                    self._clients.remove(q)
                if conn in self._conns:
                    self._conns.remove(conn)
            conn.close()

    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def publish(self, frame: Frame) -> None:
        rec = encode_frame_record(frame)
        with self._lock:
            clients = list(self._clients)
        for q in clients:
            while True:
                try:
                    q.put_nowait(rec)
                    break
                except queue.Full:
                    try:
                        q.get_nowait()
                        self.dropped += 1
                    except queue.Empty:
                        pass

    def close(self) -> None:
        """Stop serving at once, as a pulled cable does: frames not yet sent are dropped and
        every client's connection is shut (its next read past what it holds fails)."""
        self._running = False
        with self._lock:
            clients = list(self._clients)
            conns = list(self._conns)
        for q in clients:
            with contextlib.suppress(queue.Empty):
                while True:
                    q.get_nowait()
            with contextlib.suppress(queue.Full):
                q.put_nowait(None)
        for conn in conns:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)  # wakes a sender blocked on a slow client
        with contextlib.suppress(OSError):
            # Stops listening now (a close alone waits for the accept in progress to time out).
            self._srv.shutdown(socket.SHUT_RDWR)
        self._srv.close()
        self._accept.join(timeout=1.0)


class UdpPacer:
    """Sends datagrams at their scheduled times on a monotonic clock.

    ``send_at(packets, t_s, now)``: packet i goes out at ``t_s[i]`` seconds of ``now()``; a late
    packet goes out at once (the count of late ones is kept), so a frame is never reordered.
    """

    def __init__(self, dest: tuple[str, int], *, src: tuple[str, int] = ("127.0.0.1", 0)) -> None:
        self.dest = dest
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(src)
        self.src = self._sock.getsockname()[:2]
        self.sent = 0
        self.late = 0

    def send_at(self, packets: np.ndarray, t_s: np.ndarray, now: Callable[[], float],
                *, late_s: float = 0.005, keep_going: Callable[[], bool] | None = None) -> None:
        """Send ``packets`` at times ``t_s``; stop early once ``keep_going()`` is False (the
        device was unplugged mid-frame)."""
        for pkt, t in zip(packets, t_s, strict=True):
            if keep_going is not None and not keep_going():
                return
            wait = float(t) - now()
            if wait > 0:
                time.sleep(wait)
            elif wait < -late_s:
                self.late += 1
            try:
                self._sock.sendto(pkt.tobytes(), self.dest)
            except OSError as exc:  # nobody listening: ICMP port unreachable, like a real wire
                log.debug("udp send to %s: %s", self.dest, exc)
            self.sent += 1

    def send_to(self, payload: bytes, dest: tuple[str, int]) -> None:
        """One datagram now, to another port (the heartbeat)."""
        try:
            self._sock.sendto(payload, dest)
        except OSError as exc:
            log.debug("udp send to %s: %s", dest, exc)

    def close(self) -> None:
        self._sock.close()
