"""The camera's TCP frame stream, as ``polarfuse sim serve`` sends it (no virtual V4L2 device can
exist on these machines).

Wire format (all integers big-endian), one record per frame::

    offset size  field
    0      4     magic b"PFFR"
    4      1     version (1)
    5      1     reserved (0)
    6      2     width, pixels
    8      2     height, lines
    10     4     seq, the source's frame counter (gaps = dropped frames)
    14     8     t_ns, host wall-clock time the frame was complete (int64, ns)
    22     4     meta_len, bytes of the JSON object that follows
    26     …     meta: UTF-8 JSON (exposure times, polarizer angles swept, ...)
    …      W·H   the 8-bit luma, rows top to bottom

``t_ns`` is the sender's stamp and is kept as sent: on the sim bench it is bench time, the clock
every simulated device shares.
"""

from __future__ import annotations

import json
import logging
import socket
import struct
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.errors import DeviceTimeout, EndOfStream, LinkLost
from drivers.reader import POLL_S, BoundedReader
from drivers.types import Frame, SourceBase

log = logging.getLogger(__name__)

MAGIC = b"PFFR"
VERSION = 1
HEADER = struct.Struct(">4sBBHHIqI")  # 26 bytes
MAX_META_BYTES = 1 << 20


class SeqGaps:
    """Counts frames missing from a run of sequence numbers (the card's or the stream's).

    ``add(seq)`` returns how many numbers were skipped before ``seq`` (0 for the first frame and
    for a frame that follows its predecessor). A number that goes backwards is a restart of the
    counter, not a gap: it is counted in ``restarts``.
    """

    def __init__(self, *, modulo: int = 1 << 32) -> None:
        self.modulo = modulo
        self.last: int | None = None
        self.missing = 0
        self.restarts = 0

    def add(self, seq: int) -> int:
        last, self.last = self.last, seq
        if last is None:
            return 0
        step = (seq - last) % self.modulo
        if step == 0 or step > self.modulo // 2:
            self.restarts += 1
            return 0
        self.missing += step - 1
        return step - 1


class TcpFrameSource(SourceBase):
    """Frames from a ``tcp://host:port`` stream (a :class:`~drivers.types.FrameSource`).

    Parameters
    ----------
    host, port : where the frame server listens.
    timeout_s : longest wait to connect, and for the next frame when ``read`` is given no
        timeout, before ``DeviceTimeout``. A reader thread takes the records as they come, so a
        timeout in the middle of a record loses nothing: the next ``read`` returns that frame.
    max_frames : frames the queue holds; when the consumer lags, the oldest is dropped (counted).
    clock : the source's clock (frames keep the sender's stamps; waits on the wire are real).
    """

    is_live = True

    def __init__(
        self,
        host: str,
        port: int,
        *,
        timeout_s: float = 2.0,
        max_frames: int = 8,
        clock: Clock = SYSTEM_CLOCK,
    ) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s={timeout_s!r}: must be > 0")
        self.url = f"tcp://{host}:{port}"
        self.timeout_s = timeout_s
        self.clock = clock
        try:
            self._sock = socket.create_connection((host, port), timeout=timeout_s)
        except TimeoutError as exc:
            raise DeviceTimeout(f"{self.url}: no answer within {timeout_s} s") from exc
        except OSError as exc:
            raise LinkLost(f"{self.url}: cannot connect ({exc.strerror or exc})") from exc
        self._sock.settimeout(POLL_S)
        self._lock = threading.Lock()
        self._pending = bytearray()  # received bytes not yet made into a frame
        self._want = 0  # bytes the record being received needs (0: none begun)
        self.bytes = 0
        self.gaps = SeqGaps()
        self._closed = False
        self._reader: BoundedReader[Frame] = BoundedReader(
            self._produce, url=self.url, max_items=max_frames,
            timeout_message=self._timeout_text,
        )  # fmt: skip
        self._reader.start()

    def _timeout_text(self, timeout_s: float) -> str:
        with self._lock:
            have, want = len(self._pending), self._want
        part = f" ({have} of {want} B of a frame)" if have else ""
        return f"no answer within {timeout_s:g} s{part}"

    # ------------------------------------------------------------------ thread
    def _fill(self, n: int, stopping: Callable[[], bool]) -> bool:
        """Receive until ``n`` bytes are pending; False when asked to stop first."""
        with self._lock:
            self._want = max(self._want, n)
        while len(self._pending) < n:
            if stopping():
                return False
            try:
                chunk = self._sock.recv(max(n - len(self._pending), 1 << 16))
            except TimeoutError:
                continue
            if not chunk:
                raise LinkLost(f"{self.url}: connection closed after {len(self._pending)} of "
                               f"{n} B of a frame")
            with self._lock:
                self._pending += chunk
                self.bytes += len(chunk)
        return True

    def _produce(self, put: Callable[[Frame], None], stopping: Callable[[], bool]) -> None:
        while self._fill(HEADER.size, stopping):
            magic, version, _, w, h, seq, t_ns, meta_len = HEADER.unpack_from(self._pending)
            if magic != MAGIC:
                raise ValueError(f"{self.url}: not a frame stream (magic {magic!r})")
            if version != VERSION:
                raise ValueError(f"{self.url}: frame stream version {version}, this reader reads 1")
            if meta_len > MAX_META_BYTES:
                raise ValueError(f"{self.url}: frame {seq}: metadata of {meta_len} bytes")
            end = HEADER.size + meta_len + w * h
            if not self._fill(end, stopping):
                return
            with self._lock:
                rec = bytes(self._pending[:end])
                del self._pending[:end]
                self._want = 0
            try:
                meta = json.loads(rec[HEADER.size : HEADER.size + meta_len]) if meta_len else {}
            except ValueError as exc:
                raise ValueError(f"{self.url}: frame {seq}: metadata is not JSON: {exc}") from exc
            image = np.frombuffer(rec, np.uint8, count=w * h, offset=HEADER.size + meta_len)
            self.gaps.add(seq)
            put(Frame(image.reshape(h, w), t_ns, seq, meta))

    # ------------------------------------------------------------------ consumer
    def read(self, timeout_s: float | None = None) -> Frame:
        """The next frame, waiting up to ``timeout_s`` (None: the source's ``timeout_s``).

        Raises ``DeviceTimeout``, ``LinkLost`` (the server went away), ``EndOfStream`` (closed),
        or ``ValueError`` (the bytes are not a frame stream); each message names the URL.
        """
        if self._closed:
            raise EndOfStream(f"{self.url}: source closed")
        return self._reader.get(self.timeout_s if timeout_s is None else timeout_s)

    def counters(self) -> dict[str, Any]:
        """``items`` (frames received), ``dropped`` (by the queue), ``seq_gaps`` (frames the
        sender numbered but never sent), ``bytes``."""
        out: dict[str, Any] = dict(self._reader.counters())
        with self._lock:
            out.update(seq_gaps=self.gaps.missing, bytes=self.bytes)
        return out

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._reader.stop()
            self._sock.close()
