"""Camera frame sources: ``open_camera(url)`` picks the reader from the URL.

``tcp://HOST:PORT`` — frames streamed over a local TCP socket, as ``polarfuse sim serve`` sends them
(no virtual V4L2 device can exist on these machines). A V4L2 capture card (``/dev/videoN`` or
``v4l2:///dev/videoN``) gets its own source here later; until then such a URL is refused with a
message saying so.

Wire format of the TCP stream (all integers big-endian), one record per frame::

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
"""

from __future__ import annotations

import json
import logging
import socket
import struct
from collections.abc import Iterator
from urllib.parse import urlparse

import numpy as np

from drivers.errors import DeviceTimeout, LinkLost
from drivers.types import Frame, FrameSource

log = logging.getLogger(__name__)

MAGIC = b"PFFR"
VERSION = 1
HEADER = struct.Struct(">4sBBHHIqI")  # 26 bytes
MAX_META_BYTES = 1 << 20


class TcpFrameSource:
    """Frames from a ``tcp://host:port`` stream (the format in the module docstring).

    Parameters
    ----------
    host, port : where the frame server listens.
    timeout_s : longest wait for the next frame before ``DeviceTimeout``. A timeout in the
        middle of a record keeps the bytes already received, so the next ``read`` resumes it.
    """

    is_live = True

    def __init__(self, host: str, port: int, *, timeout_s: float = 2.0) -> None:
        self.url = f"tcp://{host}:{port}"
        self.timeout_s = timeout_s
        try:
            self._sock = socket.create_connection((host, port), timeout=timeout_s)
        except TimeoutError as exc:
            raise DeviceTimeout(f"{self.url}: no answer within {timeout_s} s") from exc
        except OSError as exc:
            raise LinkLost(f"{self.url}: cannot connect ({exc.strerror or exc})") from exc
        self._sock.settimeout(timeout_s)
        self._closed = False
        self._pending = bytearray()  # received bytes not yet returned as a frame

    def _fill(self, n: int) -> None:
        """Receive until ``n`` bytes are pending; a timeout leaves what came in pending."""
        while len(self._pending) < n:
            try:
                chunk = self._sock.recv(max(n - len(self._pending), 1 << 16))
            except TimeoutError as exc:
                raise DeviceTimeout(f"{self.url}: no answer within {self.timeout_s} s "
                                    f"({len(self._pending)} of {n} B of a frame)") from exc
            except OSError as exc:
                raise LinkLost(f"{self.url}: {exc}") from exc
            if not chunk:
                raise LinkLost(f"{self.url}: connection closed after {len(self._pending)} of "
                               f"{n} B of a frame")
            self._pending += chunk

    def read(self) -> Frame:
        """The next frame; raises ``DeviceTimeout``, ``LinkLost``, or ``ValueError`` (bad data)."""
        self._fill(HEADER.size)
        magic, version, _, w, h, seq, t_ns, meta_len = HEADER.unpack_from(self._pending)
        if magic != MAGIC:
            raise ValueError(f"{self.url}: not a frame stream (magic {magic!r})")
        if version != VERSION:
            raise ValueError(f"{self.url}: frame stream version {version}, this reader reads 1")
        if meta_len > MAX_META_BYTES:
            raise ValueError(f"{self.url}: frame {seq}: metadata of {meta_len} bytes")
        end = HEADER.size + meta_len + w * h
        self._fill(end)
        rec = bytes(self._pending[:end])
        del self._pending[:end]
        meta = json.loads(rec[HEADER.size : HEADER.size + meta_len]) if meta_len else {}
        image = np.frombuffer(rec, np.uint8, count=w * h, offset=HEADER.size + meta_len)
        return Frame(image.reshape(h, w), t_ns, seq, meta)

    def __iter__(self) -> Iterator[Frame]:
        while not self._closed:
            yield self.read()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._sock.close()

    def __enter__(self) -> TcpFrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_camera(url: str, *, timeout_s: float = 2.0) -> FrameSource:
    """The frame source for ``url`` (see the module docstring for the schemes)."""
    u = urlparse(url)
    if u.scheme == "tcp":
        if not u.hostname or not u.port:
            raise ValueError(f"camera URL {url!r}: expected tcp://HOST:PORT")
        return TcpFrameSource(u.hostname, u.port, timeout_s=timeout_s)
    if u.scheme == "v4l2" or url.startswith("/dev/video"):
        raise ValueError(f"camera URL {url!r}: the V4L2 source is not built yet; use tcp://")
    raise ValueError(f"camera URL {url!r}: unknown scheme; known: tcp://HOST:PORT")
