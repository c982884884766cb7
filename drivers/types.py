"""Records that cross rooms (DESIGN.md, "Data that crosses rooms"), and the one source interface.

Timestamps are host wall-clock nanoseconds, read from the source's :class:`~drivers.clock.Clock`
(``time.time_ns()`` for the system clock), unless a name says otherwise; a device's own clock is
kept beside the host time, never in its place.

Sources
-------
Every camera and LiDAR source — live device, recording, replay, simulation — satisfies
:class:`Source` (``FrameSource`` for cameras, ``LidarSource`` for LiDARs):

``read(timeout_s=None) -> item``
    The next item. ``timeout_s`` None waits as long as the source's own default (a live source:
    until the item comes; a recording: never waits). Raises ``DeviceTimeout`` when none came in
    time, ``EndOfStream`` when nothing more will come (recording ended, source closed),
    ``LinkLost`` when the device or socket went away, ``ValueError`` for data that cannot be
    decoded (the message names the source).
``for item in source``
    ``read()`` until ``EndOfStream``; any other error propagates.
``is_live``
    True for a device on a wire (items come at the device's pace, can be lost), False for a file.
``url``
    What the source reads, for messages (``udp://0.0.0.0:2368``, ``tcp://…``, a path).
``clock``
    The :class:`~drivers.clock.Clock` the source stamps and waits on (``SYSTEM_CLOCK`` unless
    given ``clock=`` at construction).
``counters() -> dict``
    Running accounting, JSON-safe: at least ``items`` (delivered so far) and ``dropped`` (items
    the bounded queue threw away because the consumer lagged); each source adds its own.
``close()``, context manager
    Stop any reader thread and release the device; idempotent.

Solver internals (the LiDAR's frame assembler) are not part of the interface; a source may
expose them as attributes, but callers that hold "a source" use ``counters()``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from drivers.errors import EndOfStream

if TYPE_CHECKING:
    from typing import Self

    from drivers.clock import Clock

T_co = TypeVar("T_co", covariant=True)


@dataclass(frozen=True)
class Frame:
    """One camera frame as the capture card delivers it.

    image : ndarray of shape (H, W), uint8 — the card's 8-bit luma, rows top to bottom.
    t_ns : host wall-clock time of arrival, ns.
    seq : the source's frame sequence number (gaps mean dropped frames).
    meta : source-specific extras (device timestamp, polarizer angle at exposure, ...).
    """

    image: np.ndarray
    t_ns: int
    seq: int
    meta: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Source(Protocol[T_co]):
    """A stream of items (camera frames, LiDAR frames): see "Sources" in the module docstring."""

    url: str
    is_live: bool
    clock: Clock

    def read(self, timeout_s: float | None = None) -> T_co: ...

    def __iter__(self) -> Iterator[T_co]: ...

    def counters(self) -> dict[str, Any]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Any: ...

    def __exit__(self, *exc: object) -> None: ...


class SourceBase:
    """Iteration and the context manager for a class that defines ``read`` and ``close``."""

    def read(self, timeout_s: float | None = None) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def __iter__(self) -> Iterator[Any]:
        while True:
            try:
                item = self.read()
            except EndOfStream:
                return
            yield item

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@runtime_checkable
class FrameSource(Source[Frame], Protocol):
    """A camera: the V4L2 card, the sim's frame stream, a replayed session."""


@dataclass(frozen=True)
class AngleReport:
    """Where the polarizer is, as the controller reported it.

    deg : mechanical angle reported by the controller, degrees.
    moving : True while a move is in progress.
    t_ns : host wall-clock time the report arrived, ns.
    device_ms : the controller's own clock in the report, ms (None when the report had none).
    """

    deg: float
    moving: bool
    t_ns: int
    device_ms: int | None = None


@dataclass
class LidarStats:
    """Packet accounting for one frame or a whole capture (DESIGN.md definitions).

    missing: a slot between the first and last packet received that never came.
    malformed: a datagram on the data port that is not a valid packet.
    """

    received: int = 0
    missing: int = 0
    duplicated: int = 0
    out_of_order: int = 0
    malformed: int = 0

    def add(self, other: LidarStats) -> None:
        self.received += other.received
        self.missing += other.missing
        self.duplicated += other.duplicated
        self.out_of_order += other.out_of_order
        self.malformed += other.malformed

    def as_dict(self) -> dict[str, int]:
        return {
            "received": self.received,
            "missing": self.missing,
            "duplicated": self.duplicated,
            "out_of_order": self.out_of_order,
            "malformed": self.malformed,
        }


@dataclass
class LidarFrame:
    """Every slot of one LiDAR frame, so the arrays line up like a range image.

    All arrays have length N = slots per frame (51,200 for a full ML30S frame), in packet order.

    xyz : (N, 3) float32, metres, LiDAR frame (axes as in ``drivers.ml30s``).
    distance : (N,) float32, metres; 0 means no return.
    reflectivity : (N,) uint8, the raw reflectivity byte.
    flags : (N,) uint16, the raw low 13 bits of each point word.
    point_index : (N,) int32, the slot's index in packet order, as the vendor tools number points.
    missing : (N,) bool, the slot's packet never arrived.
    valid : (N,) bool, a return in a packet that arrived.
    t_ns : (N,) int64, device time of the fire, ns.
    frame_id : the frame's sequence number in the source.
    stats : packet counts for this frame.
    """

    xyz: np.ndarray
    distance: np.ndarray
    reflectivity: np.ndarray
    flags: np.ndarray
    point_index: np.ndarray
    missing: np.ndarray
    valid: np.ndarray
    t_ns: np.ndarray
    frame_id: int
    stats: LidarStats = field(default_factory=LidarStats)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_slots(self) -> int:
        return int(self.distance.shape[0])

    @property
    def complete(self) -> bool:
        """True when no packet of the frame is missing."""
        return not bool(self.missing.any())


@runtime_checkable
class LidarSource(Source[LidarFrame], Protocol):
    """A LiDAR: the live UDP port, a pcap recording, a replay."""
