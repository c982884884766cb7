"""Camera frame sources: ``open_camera(url)`` picks the reader from the URL.

Every reader is a :class:`~drivers.types.FrameSource` (``read(timeout_s)``, iteration,
``is_live``, ``counters()``, ``close()``, a context manager) yielding :class:`~drivers.types.Frame`
(8-bit luma ``(H, W)`` uint8, ``t_ns``, ``seq``, ``meta``).

``tcp://HOST:PORT``
    The frame stream ``polarfuse sim serve`` sends (:mod:`drivers.camera.stream`, whose docstring
    gives the wire format).
``/dev/videoN``, ``v4l2:///dev/videoN``
    A V4L2 capture card: not built yet; such a URL is refused with a message saying so.
"""

from __future__ import annotations

from urllib.parse import urlparse

from drivers.camera.stream import HEADER, MAGIC, VERSION, SeqGaps, TcpFrameSource
from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.types import FrameSource

__all__ = ["HEADER", "MAGIC", "VERSION", "SeqGaps", "TcpFrameSource", "open_camera"]


def open_camera(
    url: str, *, timeout_s: float = 2.0, max_frames: int = 8, clock: Clock = SYSTEM_CLOCK
) -> FrameSource:
    """The frame source for ``url`` (see the module docstring for the schemes).

    Raises ``ValueError`` for a URL no reader takes, and the reader's ``DeviceTimeout`` or
    ``LinkLost`` (naming the URL) when the device does not answer.
    """
    u = urlparse(url)
    if u.scheme == "tcp":
        if not u.hostname or not u.port:
            raise ValueError(f"camera URL {url!r}: expected tcp://HOST:PORT")
        return TcpFrameSource(
            u.hostname, u.port, timeout_s=timeout_s, max_frames=max_frames, clock=clock
        )
    if u.scheme == "v4l2" or url.startswith("/dev/video"):
        raise ValueError(f"camera URL {url!r}: the V4L2 source is not built yet; use tcp://")
    raise ValueError(f"camera URL {url!r}: unknown scheme; known: tcp://HOST:PORT")
