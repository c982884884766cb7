"""Camera frame sources: ``open_camera(url)`` picks the reader from the URL.

Every reader is a :class:`~drivers.types.FrameSource` (``read(timeout_s)``, iteration,
``is_live``, ``counters()``, ``close()``, a context manager) yielding :class:`~drivers.types.Frame`
(8-bit luma ``(H, W)`` uint8, ``t_ns``, ``seq``, ``meta``).

``tcp://HOST:PORT``
    The frame stream ``polarfuse sim serve`` sends (:mod:`drivers.camera.stream`, whose docstring
    gives the wire format).
``/dev/videoN``, ``v4l2:///dev/videoN``, ``v4l2://CARD`` (a card name, ``stk1160``)
    A V4L2 capture card (:mod:`drivers.camera.v4l2`). Options as a query:
    ``?std=pal|ntsc&input=N&format=UYVY|YUYV`` (default PAL, input 0, the card's format).
"""

from __future__ import annotations

from urllib.parse import parse_qs, urlparse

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
    if u.scheme == "v4l2" or (not u.scheme and u.path.startswith("/dev/")):
        return _open_v4l2(url, timeout_s=timeout_s, max_frames=max_frames, clock=clock)
    raise ValueError(
        f"camera URL {url!r}: unknown scheme; known: tcp://HOST:PORT, /dev/videoN, v4l2://CARD"
    )


def _open_v4l2(url: str, *, timeout_s: float, max_frames: int, clock: Clock) -> FrameSource:
    from drivers.camera.v4l2 import V4l2Source

    u = urlparse(url)
    device = u.path if u.scheme != "v4l2" or not u.netloc else u.netloc
    query = {k: v[-1] for k, v in parse_qs(u.query).items()}
    unknown = set(query) - {"std", "input", "format"}
    if unknown:
        raise ValueError(f"camera URL {url!r}: unknown option {sorted(unknown)[0]!r}; "
                         "known: std, input, format")  # fmt: skip
    try:
        input_index = int(query.get("input", "0"))
    except ValueError:
        raise ValueError(f"camera URL {url!r}: input={query['input']!r} is not a number") from None
    return V4l2Source(
        device, input_index=input_index, standard=query.get("std", "pal").lower(),
        pixel_format=query.get("format"), max_frames=max_frames, timeout_s=timeout_s, clock=clock,
    )  # fmt: skip
