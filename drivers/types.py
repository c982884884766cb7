"""Records that cross rooms (DESIGN.md, "Data that crosses rooms").

Timestamps are host wall-clock nanoseconds (``time.time_ns()``) unless a name says otherwise; a
device's own clock is kept beside the host time, never in its place.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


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
class FrameSource(Protocol):
    """What the V4L2 camera, the sim camera and a replayed session all satisfy."""

    is_live: bool

    def __iter__(self) -> Iterator[Frame]: ...

    def __enter__(self) -> FrameSource: ...

    def __exit__(self, *exc: object) -> None: ...

    def close(self) -> None: ...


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
