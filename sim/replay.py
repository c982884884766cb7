"""A recorded session back on its wires (``polarfuse sim replay``), as ``sim serve`` serves them.

- LiDAR: every datagram of ``streams/lidar.pcap`` sent to ``lidar_dest`` by UDP at its recorded
  time (heartbeats, recorded to port 55000, to ``heartbeat_port`` on the same host).
- Camera: every frame of ``streams/camera/index.csv`` (its PNG, its recorded sequence number) on a
  TCP frame stream, published at its recorded host time, which is also the ``t_ns`` it carries.
- Polarizer: a pty (as ``sim serve``'s, behind ``pty_link`` if given) where a device answers from
  ``streams/polarizer.jsonl``: the host's lines (and real-time bytes) are matched in order against
  the recorded ones, and each is answered with the bytes recorded after it, at their recorded
  times. A line that departs from the log is answered ``err@TAG:1 replay expected '<line>'``,
  naming the line the recording holds next, and the log does not move on.

One timeline for all three. A recorded time ``t`` is served at ``base + (t - t_first)/speed +
shift``, the same for every stream: a capture of the replay sees the recorded timeline moved by
one offset, so it keeps the same frames. ``base`` is the wall clock at ``start()`` plus
``start_delay_s`` (time for clients to connect). ``shift`` follows the host: when it sends a
command earlier or later than its recorded time (it connected at once, or late, or it is slower
than the recording), the whole timeline moves to agree, so no device answers out of step with
the others; what is already sent stays as it was sent. Bytes the pty server writes late (a
loaded machine) move the timeline with them, so the frames after a move's DONE keep their
recorded distance from it as sent; what the host adds on its side (its read latency) is beyond
the replay's reach, and is why the frames are stamped apart from the timeline's shifts:

**Stamps.** A frame is stamped ``base + (t - t_first)/speed + shift`` with the shift as it stood
when the capture asked for the polarizer's clock (``control({"cmd": "clock"})``, after its
identify), and the clock mappings the recording used (manifest ``polarizer_clock``) are reported
re-based by the same amount. Then a capture maps each ``DONE``'s device stamp and each frame's
stamp exactly as the recording did, and keeps the same frames however late its host reads them;
only when they are published still follows the host. At ``speed`` ≠ 1 the timeline is scaled
but a capture's timing model (the 40 ms exposure, the settle time) is not, so only a replay at
speed 1 keeps a capture's frames.

Python API (what ``capture --replay`` and the GUI use): ``Replay(session, lidar_dest=(host,
port), ...)``, ``start()`` → the connection line ``{"polarizer", "lidar": {"host", "port"},
"camera"}`` as ``sim serve`` prints it, ``wait(timeout_s)`` → True once everything was served,
``stats()``, ``control(request)`` (``{"cmd": "clock"}`` → the recorded polarizer clock
mappings re-based, ``{"cmd": "status"}`` → ``stats()``), ``stop()``; a context manager.
"""

from __future__ import annotations

import contextlib
import heapq
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.pcap import read_udp
from drivers.polarizer_link import read_byte_log
from drivers.polarizer_protocol import REALTIME_CHARS
from drivers.session import open_session
from drivers.types import Frame
from sim.ml30s_wire import HEARTBEAT_PORT
from sim.pty_server import PtyController
from sim.wires import FrameServer, listen_tcp

log = logging.getLogger(__name__)

_LATE_TOLERANCE_NS = 2_000_000  # a command this close to its recorded time does not move it
_AT_ONCE = -1  # the recorded time of an answer the replay makes up itself (sent at once)
_FIRST_CLIENT_S = 10.0  # longest the first camera frame waits for a client to connect
_WAIT_SLICE_S = 0.05  # longest sleep before the schedule is looked at again (it may shift)


class ReplayClock:
    """Recorded host ns → the wall-clock ns they are served at (module docstring)."""

    def __init__(self, t_first_ns: int, *, speed: float, start_delay_s: float) -> None:
        if not speed > 0 or not np.isfinite(speed):
            raise ValueError(f"speed: must be a positive number, got {speed}")
        self.t_first_ns = t_first_ns
        self.speed = speed
        self._start_delay_ns = round(start_delay_s * 1e9)
        self.base_ns = 0
        self.shift_ns = 0
        self.stamp_shift_ns: int | None = None  # frozen at the capture's clock request
        self._lock = threading.Lock()

    def start(self) -> None:
        self.base_ns = time.time_ns() + self._start_delay_ns

    def wall_ns(self, t_rec_ns: int) -> int:
        with self._lock:
            return self.base_ns + round((t_rec_ns - self.t_first_ns) / self.speed) + self.shift_ns

    def freeze_stamps(self) -> int:
        """From now on stamps keep the shift as it is now (module docstring); returns it."""
        with self._lock:
            if self.stamp_shift_ns is None:
                self.stamp_shift_ns = self.shift_ns
            return self.stamp_shift_ns

    def stamp_ns(self, t_rec_ns: int) -> int:
        """The stamp a thing recorded at ``t_rec_ns`` carries: its wall time until the stamps
        are frozen, then on the frozen timeline."""
        with self._lock:
            shift = self.shift_ns if self.stamp_shift_ns is None else self.stamp_shift_ns
            return self.base_ns + round((t_rec_ns - self.t_first_ns) / self.speed) + shift

    def align(self, t_rec_ns: int, now_ns: int, *, late_only: bool = False,
              tolerance_ns: int = _LATE_TOLERANCE_NS) -> None:
        """The event recorded at ``t_rec_ns`` happens now: the whole timeline moves to agree
        (``late_only``: only if now is later than its place)."""
        off = now_ns - self.wall_ns(t_rec_ns)
        if off > tolerance_ns or (not late_only and -off > tolerance_ns):
            with self._lock:
                self.shift_ns += off
            log.info("replay: host %+.1f ms off the recording; the timeline follows", off / 1e6)

    def wait_until(self, t_rec_ns: int, stop: threading.Event) -> bool:
        """Sleep until the wall time of ``t_rec_ns``; False when ``stop`` is set first."""
        while True:
            left_s = (self.wall_ns(t_rec_ns) - time.time_ns()) / 1e9
            if left_s <= 0:
                return not stop.is_set()
            if stop.wait(min(left_s, _WAIT_SLICE_S)):
                return False


def _tokens(data: bytes, partial: bytearray) -> list[bytes]:
    """Host bytes → the units the device acts on: each real-time byte, each line with its end."""
    out: list[bytes] = []
    for b in data:
        ch = bytes([b])
        if ch.decode("latin-1") in REALTIME_CHARS:
            out.append(ch)
            continue
        partial += ch
        if ch == b"\n":
            out.append(bytes(partial))
            partial.clear()
    return out


@dataclass
class _Exchange:
    """One recorded host unit and what the device sent after it, until the next one."""

    tx: bytes
    t_ns: int
    replies: list[tuple[int, bytes]] = field(default_factory=list)


def read_exchanges(path: str | os.PathLike[str]) -> tuple[list[tuple[int, bytes]],
                                                          list[_Exchange]]:
    """A byte log as (what the device sent before the host's first line, the exchanges)."""
    preamble: list[tuple[int, bytes]] = []
    exchanges: list[_Exchange] = []
    partial = bytearray()
    for t_ns, direction, data in read_byte_log(Path(path)):
        if direction == "tx":
            exchanges += [_Exchange(tok, t_ns) for tok in _tokens(data, partial)]
        else:
            (exchanges[-1].replies if exchanges else preamble).append((t_ns, data))
    return preamble, exchanges


class LogDevice:
    """The polarizer as the recording saw it, for ``PtyController`` to serve (module docstring).

    ``PtyController`` drives it like a ``VirtualController``: ``write`` takes the host's bytes,
    ``read`` gives what is due by now on the replay's clock.
    """

    def __init__(self, byte_log: str | os.PathLike[str], clock: ReplayClock) -> None:
        self.clock = clock
        preamble, self.exchanges = read_exchanges(byte_log)
        self.next = 0
        self.departed = 0
        self._partial = bytearray()
        self._due: list[tuple[int, int, bytes]] = []  # (recorded ns, order, bytes), a heap
        self._order = 0
        self._preamble = preamble
        self.now_s = 0.0

    def begin(self) -> None:
        """Queue what the device sent before the host's first line (the clock has its base)."""
        self._queue_replies(self._preamble)

    @property
    def t_first_ns(self) -> int | None:
        return self.exchanges[0].t_ns if self.exchanges else None

    def _queue_replies(self, replies: list[tuple[int, bytes]]) -> None:
        for t_ns, data in replies:
            heapq.heappush(self._due, (t_ns, self._order, data))
            self._order += 1

    def _push_now(self, data: bytes) -> None:
        heapq.heappush(self._due, (_AT_ONCE, self._order, data))
        self._order += 1

    def advance(self, t_s: float) -> None:
        self.now_s = t_s

    def write(self, data: bytes) -> None:
        now = time.time_ns()
        for tok in _tokens(data, self._partial):
            if self.next >= len(self.exchanges):
                self._reply_error(tok, "the recording holds no more commands")
                continue
            ex = self.exchanges[self.next]
            if tok != ex.tx:
                self.departed += 1
                self._reply_error(tok, f"replay expected {ex.tx.decode('latin-1').strip()!r}")
                continue
            self.clock.align(ex.t_ns, now)
            self._queue_replies(ex.replies)
            self.next += 1

    def _reply_error(self, tok: bytes, text: str) -> None:
        log.warning("replay: host sent %r: %s", tok, text)
        line = tok.decode("latin-1").strip()
        tag = line[1:].split(" ", 1)[0] if line.startswith("@") else ""
        at = f"@{tag}" if tag.isdigit() else ""
        self._push_now(f"err{at}:1 {text}\r\n".encode("ascii", errors="replace"))

    def read(self) -> bytes:
        """What is due by now. Bytes that go out late (a loaded machine) move the timeline with
        them, so the frames and packets still to come keep their recorded place after them."""
        now = time.time_ns()
        out = b""
        while self._due and (self._due[0][0] == _AT_ONCE
                             or self.clock.wall_ns(self._due[0][0]) <= now):
            t_rec, _, data = heapq.heappop(self._due)
            if t_rec != _AT_ONCE:
                self.clock.align(t_rec, now, late_only=True, tolerance_ns=200_000)
            out += data
        return out

    @property
    def finished(self) -> bool:
        return self.next >= len(self.exchanges) and not self._due

    def reset(self) -> None:
        """A recording cannot be reset; the link drops and comes back as after an unplug."""

    def true_angle_deg(self, t_s: float) -> float:
        return float("nan")  # no truth in a recording


class Replay:
    """A session's streams on their wires; a context manager (module docstring).

    Parameters
    ----------
    session : the session folder.
    speed : playback speed, × real time.
    lidar_dest : (host, port) the LiDAR datagrams go to.
    camera_port : TCP port of the frame stream (0: a free one).
    pty_link : a stable symlink for the polarizer's pty; None: the pty's own name.
    start_delay_s : wall time between ``start()`` and the recording's first event.
    heartbeat_port : where the recorded heartbeats go, on ``lidar_dest``'s host.

    ``ValueError`` naming the file for a folder that is not a session or a stream that does not
    read; ``sim.wires.Busy`` for a taken port or link.
    """

    def __init__(self, session: str | os.PathLike[str], *, speed: float = 1.0,
                 lidar_dest: tuple[str, int], camera_port: int = 0,
                 pty_link: str | None = None, start_delay_s: float = 1.0,
                 heartbeat_port: int = HEARTBEAT_PORT) -> None:
        self.session = open_session(session)
        s = self.session
        self.frames = [(int(r["seq"]), int(r["t_ns"]), s.path(f"streams/camera/{r['file']}"))
                       for r in s.camera_index()] if "streams/camera/index.csv" in s.files else []
        pcap = s.path("streams/lidar.pcap")
        self.datagrams = ([(d.t_ns, d.dst[1], d.payload) for d in read_udp(pcap)]
                          if pcap.is_file() else [])
        log_path = s.path("streams/polarizer.jsonl")
        firsts = [t for t in (self.frames[0][1] if self.frames else None,
                              self.datagrams[0][0] if self.datagrams else None) if t is not None]
        self.clock = ReplayClock(0, speed=speed, start_delay_s=start_delay_s)
        self.device = LogDevice(log_path, self.clock) if log_path.is_file() else None
        if self.device is not None and self.device.t_first_ns is not None:
            firsts.append(self.device.t_first_ns)
        if not firsts:
            raise ValueError(f"{s.root}: no recorded stream to replay")
        self.clock.t_first_ns = min(firsts)
        self.lidar_dest, self.heartbeat_port = lidar_dest, heartbeat_port
        self.pty = PtyController(self.device, pty_link) if self.device is not None else None
        try:
            srv = listen_tcp("127.0.0.1", camera_port, what="camera port")
        except BaseException:
            if self.pty is not None:
                self.pty.stop()
            raise
        # A recording is served whole: a client that lags gets its frames late, not fewer.
        self.frame_server = FrameServer(sock=srv, backlog=len(self.frames) + 1)
        self.recorded_clock = list(s.manifest.get("polarizer_clock") or [])
        self._had_client = False
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.bind(("127.0.0.1", 0))
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.sent = {"camera_frames": 0, "lidar_datagrams": 0}
        self._streams_done = threading.Event()
        self._done_at = 0.0

    def start(self) -> dict[str, Any]:
        """Start serving; returns the connection line ``sim serve`` prints (same keys)."""
        pty_path = self.pty.start() if self.pty is not None else None
        self.clock.start()
        if self.device is not None:
            self.device.begin()
        for target, name in ((self._camera_loop, "replay camera"),
                             (self._lidar_loop, "replay lidar")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return {"polarizer": pty_path,
                "lidar": {"host": self.lidar_dest[0], "port": self.lidar_dest[1]},
                "camera": self.frame_server.url}

    def _camera_loop(self) -> None:
        import cv2

        for seq, t_ns, path in self.frames:
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)  # decoded ahead of its time
            if img is None:
                log.warning("replay: %s does not read; frame %d left out", path, seq)
                continue
            if not self.clock.wait_until(t_ns, self._stop):
                return
            if not self._wait_first_client():
                return
            stamp = self.clock.stamp_ns(t_ns)
            self.frame_server.publish(Frame(img, stamp, seq, {"recorded_t_ns": t_ns}))
            self.sent["camera_frames"] += 1

    def _wait_first_client(self) -> bool:
        """Hold the frames until the first client is there (for at most ``_FIRST_CLIENT_S``):
        a capture on a loaded host opens the camera later than the recording did, and the
        frames before that are part of the recording all the same; they go out late, with
        their stamps. False when stopped meanwhile."""
        if self._had_client:
            return True
        deadline = time.monotonic() + _FIRST_CLIENT_S
        while self.frame_server.n_clients == 0 and time.monotonic() < deadline:
            if self._stop.wait(0.005):
                return False
        self._had_client = True
        return True

    def _lidar_loop(self) -> None:
        host = self.lidar_dest[0]
        for t_ns, dport, payload in self.datagrams:
            if not self.clock.wait_until(t_ns, self._stop):
                return
            dest = (host, self.heartbeat_port) if dport == HEARTBEAT_PORT else self.lidar_dest
            with contextlib.suppress(OSError):  # nobody listening, as on a real wire
                self._udp.sendto(payload, dest)
            self.sent["lidar_datagrams"] += 1

    def wait(self, timeout_s: float | None = None) -> bool:
        """True once every stream has been served (the polarizer's log answered to its end, or
        idle 2 s past the other streams' end)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            streams = all(not t.is_alive() for t in self._threads) and bool(self._threads)
            if streams and not self._streams_done.is_set():
                self._streams_done.set()
                self._done_at = time.monotonic()
            if streams and (self.device is None or self.device.finished
                            or time.monotonic() - self._done_at > 2.0):
                return True
            if deadline is not None and time.monotonic() >= deadline:
                return False
            time.sleep(0.02)

    def stats(self) -> dict[str, Any]:
        dev = self.device
        return {**self.sent, "polarizer_exchanges": dev.next if dev else 0,
                "polarizer_exchanges_recorded": len(dev.exchanges) if dev else 0,
                "polarizer_departures": dev.departed if dev else 0,
                "timeline_shift_ms": self.clock.shift_ns / 1e6}

    def control(self, request: dict[str, Any]) -> dict[str, Any]:
        """One request (module docstring); ``{"ok": False, "error"}`` for one not known."""
        cmd = request.get("cmd") if isinstance(request, dict) else None
        if cmd == "clock":
            self.clock.freeze_stamps()
            rebased = []
            for c in self.recorded_clock:
                try:
                    at_ns = int(c["offset_ns"]) + int(c["ref_ms"]) * 1_000_000
                    rebased.append({**c, "offset_ns": int(c["offset_ns"])
                                    + self.clock.stamp_ns(at_ns) - at_ns})
                except (KeyError, TypeError, ValueError):
                    log.warning("replay: polarizer_clock entry %r left out", c)
            return {"ok": True, "polarizer_clock": rebased}
        if cmd == "status":
            return {"ok": True, **self.stats()}
        return {"ok": False, "error": f"unknown request {request!r}; cmd is clock or status"}

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.frame_server.close()
        self._udp.close()
        if self.pty is not None:
            self.pty.stop()

    def __enter__(self) -> Replay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

