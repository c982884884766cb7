"""ML-30S point packets: layout per model and mode, and pure, vectorised decoding.

Wire format: ``shared/specs/ml30s.md`` §2. A point packet is one 1304-byte UDP payload, all fields
big-endian:

=========  ====  ===========================================================================
offset     size  field
=========  ====  ===========================================================================
0          2     frame flag: 0xAAAA on seq 0 (frame start), 0xCCCC otherwise (0xBBBB accepted)
2          1     bits 7–6 echo count (1, 2); bit 5 PTP time format; bits 3–0 seq bits 11–8
3          1     seq bits 7–0
4          1280  320 point words: bits 31–13 range in 1.5 mm units (0 = no return),
                 bits 12–0 flags (bits 7–0 reflectivity, 9–8 return type, 12–10 undocumented)
1284       10    device time: PTP (48-bit s, ms, µs) or GPS calendar (Y M D h m s, ms, µs)
1294       8     status words (undocumented, kept raw by nobody)
1302       1     downsample code for type 0x80 (0 none, 1 = 1/2, 2 = 1/4)
1303       1     type byte: the model (0x04/0x08 ML30S, 0x80 ML30S downsampled,
                 0x09/0x0A ML30S 190-line, 0x0B/0x0C ML30S+)
=========  ====  ===========================================================================

A frame's slots are numbered in packet order, ``point_index = seq × 320 + g × K + k`` for group
``g`` and slot ``k`` of a group of K, which is how the vendor tools number points. Each slot maps
to a calibration row and field of view (FOV 0–7) by the model's table (§2.7, §3.1), which
:func:`slot_tables` builds for a whole frame at once.
"""

from __future__ import annotations

import calendar
import dataclasses
import functools
import logging
import struct
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

PACKET_LEN = 1304
POINTS_PER_PACKET = 320
RANGE_UNIT_M = 0.0015
FLAG_START = 0xAAAA
FLAG_OTHER = 0xCCCC
FLAG_ALT = 0xBBBB  # accepted by the vendor SDK, meaning undocumented; treated as "not a start"
FRAME_PERIOD_NS = 100_000_000  # 10 Hz for every model of the family

# Slot k of an 8-slot group of the ML30S carries FOV ML30S_FOV[k]: lower and upper bands alternate.
ML30S_FOV = np.array([0, 6, 1, 7, 2, 4, 3, 5], dtype=np.int8)

MODEL_ML30S = "ML30S"
MODEL_ML30S_PLUS = "ML30S+"
MODEL_ML30S_PLUS_EP1 = "ML30S+ EP1"

_DOWNSAMPLE_CODES = {0: 1, 1: 2, 2: 4}
_PTP_TIME = struct.Struct(">HIHH")  # 48-bit seconds as high 16 + low 32 bits, ms, µs


@dataclass(frozen=True, eq=False)
class Layout:
    """How one capture mode lays its points into packets and frames.

    model : ``"ML30S"``, ``"ML30S+"`` or ``"ML30S+ EP1"``.
    type_byte : byte 1303 of the packets.
    downsample : 1, 2 or 4 (device-side downsampling of rows).
    echo : 1 (single return) or 2 (dual return).
    groups, per_group : groups per packet and slots per group (groups × per_group = 320).
    packets : packets per frame.
    rows : calibration rows the frame uses (6400, 3200, 1600; 7600 in 190-line mode).
    fire_interval_ns : time between fires, for per-point device time.
    """

    model: str
    type_byte: int
    downsample: int
    echo: int
    groups: int
    per_group: int
    packets: int
    rows: int
    fire_interval_ns: float

    # A stream compares and hashes its layout several times a frame (the open frames', the
    # table caches' keys); the generated methods build a 9-tuple each time. The tuple and
    # its hash are kept, never pickled (a str's hash differs between processes).
    def __eq__(self, other: object) -> bool:
        if self is other:
            return True
        if other.__class__ is not self.__class__:
            return NotImplemented
        return self._key == other._key

    def __hash__(self) -> int:
        return self._hash

    @functools.cached_property
    def _key(self) -> tuple[object, ...]:
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self))

    @functools.cached_property
    def _hash(self) -> int:
        return hash(self._key)

    def __getstate__(self) -> dict[str, object]:
        return {k: v for k, v in self.__dict__.items() if k not in ("_key", "_hash")}

    @property
    def n_slots(self) -> int:
        """Slots (returns) per full frame, e.g. 51,200."""
        return self.packets * POINTS_PER_PACKET

    @property
    def name(self) -> str:
        parts = [self.model]
        if self.downsample > 1:
            parts.append(f"1/{self.downsample}")
        parts.append("dual echo" if self.echo == 2 else "single echo")
        return ", ".join(parts)


def layout_of(type_byte: int, mode_byte: int, echo: int, *, ep1: bool = False) -> Layout:
    """The layout a packet's type byte, mode byte and echo count announce.

    Parameters
    ----------
    type_byte, mode_byte : bytes 1303 and 1302 of the packet.
    echo : 1 or 2 (byte 2 bits 7–6).
    ep1 : the ML30S+ B1 "EP1" (40 ms) variant, which packets cannot tell apart (spec §1.1).

    Raises
    ------
    ValueError : an unknown or unsupported type byte, mode byte or echo count.
    """
    if echo not in (1, 2):
        raise ValueError(f"echo count {echo}: expected 1 or 2")
    if type_byte in (0x04, 0x08, 0x80, 0x09, 0x0A):
        ds = 1
        if type_byte == 0x80:
            if mode_byte not in _DOWNSAMPLE_CODES:
                raise ValueError(f"type 0x80 with downsample code 0x{mode_byte:02x}: unknown")
            ds = _DOWNSAMPLE_CODES[mode_byte]
        lines = 190 if type_byte in (0x09, 0x0A) else 160
        packets = lines * echo // ds
        return Layout(
            model=MODEL_ML30S, type_byte=type_byte, downsample=ds, echo=echo,
            groups=40 // echo, per_group=8 * echo, packets=packets, rows=lines * 40 // ds,
            # 51,200 fires in 40 ms at full resolution: 250 µs per 320-fire packet (spec §2.5).
            fire_interval_ns=781.25 * ds,
        )  # fmt: skip
    if type_byte in (0x0B, 0x0C):
        # byte 1302 does not mean downsampling here (the ML30S+ sample carries 0x01 at 160 packets).
        if ep1:
            return Layout(
                model=MODEL_ML30S_PLUS_EP1, type_byte=type_byte, downsample=1, echo=echo,
                groups=40 // echo, per_group=8 * echo, packets=160 * echo, rows=6400,
                fire_interval_ns=781.25,
            )  # fmt: skip
        return Layout(
            model=MODEL_ML30S_PLUS, type_byte=type_byte, downsample=1, echo=echo,
            groups=80 // echo, per_group=4 * echo, packets=160 * echo, rows=6400,
            # Packets come every 500 µs in the sample (320 fires each); the spec gives no
            # per-fire figure for this model [INF].
            fire_interval_ns=1562.5,
        )  # fmt: skip
    raise ValueError(f"type byte 0x{type_byte:02x}: not an ML-30S family point packet")


@dataclass(frozen=True)
class SlotTables:
    """Per-slot facts for a whole frame of one layout, in packet order (arrays of N = n_slots).

    row : int32, calibration row (0-based).
    fov : int8, field of view 0–7.
    fire_in_packet : int16, fire number within the packet (both returns of a fire share it).
    return_index : int8, 0 for the first return slot of a fire, 1 for the second (dual echo).
    time_offset_ns : int64, device time of the fire after the packet's timestamp.
    """

    row: np.ndarray
    fov: np.ndarray
    fire_in_packet: np.ndarray
    return_index: np.ndarray
    time_offset_ns: np.ndarray


def slot_tables(layout: Layout) -> SlotTables:
    """Row, FOV, fire and time offset of every slot of a frame (spec §2.7 and §3.1)."""
    P, G, K = layout.packets, layout.groups, layout.per_group
    grids = np.meshgrid(np.arange(P), np.arange(G), np.arange(K), indexing="ij")
    seq, g, k = (a.ravel() for a in grids)
    fov: np.ndarray
    if layout.model == MODEL_ML30S:
        if layout.echo == 1:
            j, ret = k, np.zeros_like(k)
        else:
            # Blocks of four slots: (fire 2b, 1st), (fire 2b+1, 1st), (fire 2b, 2nd), (2b+1, 2nd).
            j, ret = 2 * (k // 4) + (k % 4) % 2, (k % 4) // 2
        row = seq * G + g
        fov = ML30S_FOV[j]
        fire = g * (K // layout.echo) + j
    elif layout.model == MODEL_ML30S_PLUS:
        # Both returns of a fire sit side by side; the first half of the packets carries FOVs
        # 0–3 and the second half FOVs 4–7 over the same rows.
        j, ret = k // layout.echo, k % layout.echo
        half = P // 2
        row = (seq % half) * G + g
        fov = j + 4 * (seq >= half)
        fire = g * (K // layout.echo) + j
    else:
        j, ret = k // layout.echo, k % layout.echo
        row = seq * G + g
        fov = j
        fire = g * (K // layout.echo) + j
    offset = np.floor(fire * layout.fire_interval_ns).astype(np.int64)
    return SlotTables(
        row=row.astype(np.int32),
        fov=np.asarray(fov, dtype=np.int8),
        fire_in_packet=fire.astype(np.int16),
        return_index=ret.astype(np.int8),
        time_offset_ns=offset,
    )


# ------------------------------------------------------------------------------------ headers


def packet_time_ns(buf: bytes, *, gps_year_base: int = 2000) -> int:
    """Device time of one packet from its timestamp bytes 1284–1293, ns.

    PTP format (byte 2 bit 5 set): 48-bit seconds, ms, µs — ns since the device clock's epoch.
    GPS format: year, month, day, hour, minute, second, ms, µs — ns since the Unix epoch (UTC).
    ``gps_year_base`` is added to the year byte: the vendor's ROS driver reads it as years since
    2000, its SDK as years since 1900 (spec §2.5); no capture settles it.
    """
    hi, lo, ms, us = _PTP_TIME.unpack_from(buf, 1284)
    if buf[2] & 0x20:
        sec = hi << 32 | lo
    else:
        y, mo, d, h, mi, se = buf[1284:1290]
        sec = calendar.timegm((y + gps_year_base, min(max(mo, 1), 12), max(d, 1), h, mi, se))
    sub_ns = (ms * 1000 + us) * 1000
    return sec * 1_000_000_000 + sub_ns


@dataclass(frozen=True)
class Headers:
    """Header fields of P packets (arrays of length P).

    flag : uint16 frame flag; seq : int32; echo : int8; ptp : bool; t_ns : int64 device time;
    mode_byte, type_byte : uint8.
    """

    flag: np.ndarray
    seq: np.ndarray
    echo: np.ndarray
    ptp: np.ndarray
    t_ns: np.ndarray
    mode_byte: np.ndarray
    type_byte: np.ndarray


def decode_headers(packets: np.ndarray, *, gps_year_base: int = 2000) -> Headers:
    """Header fields of a stack of packets.

    Parameters
    ----------
    packets : (P, 1304) uint8, one packet per row.
    """
    p = np.asarray(packets, dtype=np.uint8)
    if p.ndim != 2 or p.shape[1] != PACKET_LEN:
        raise ValueError(f"packets of shape {p.shape}: expected (P, {PACKET_LEN})")
    b2 = p[:, 2]
    t_ns = [packet_time_ns(row.tobytes(), gps_year_base=gps_year_base) for row in p]
    return Headers(
        flag=(p[:, 0].astype(np.uint16) << 8) | p[:, 1],
        seq=((b2.astype(np.int32) & 0x0F) << 8) | p[:, 3],
        echo=(b2 >> 6).astype(np.int8),
        ptp=(b2 & 0x20) != 0,
        t_ns=np.array(t_ns, dtype=np.int64),
        mode_byte=p[:, 1302].copy(),
        type_byte=p[:, 1303].copy(),
    )


def point_words(packets: np.ndarray) -> np.ndarray:
    """The 320 point words of each packet, native uint32, shape (P, 320)."""
    p = np.asarray(packets, dtype=np.uint8)
    return p[:, 4:1284].view(">u4").astype(np.uint32)


def split_words(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(raw range in 1.5 mm units as uint32, raw low-13-bit flags as uint16) of point words."""
    w = np.asarray(words, dtype=np.uint32)
    return w >> 13, (w & 0x1FFF).astype(np.uint16)


# ---------------------------------------------------------------------------- single packets


@dataclass(frozen=True)
class Packet:
    """One decoded point packet (for tools and tests; frames decode packets in bulk).

    words : (320,) uint32 point words; distance_m : (320,) float64; flags : (320,) uint16;
    reflectivity : (320,) uint8; the rest as in :class:`Headers`, scalars.
    """

    flag: int
    seq: int
    echo: int
    ptp: bool
    t_ns: int
    mode_byte: int
    type_byte: int
    layout: Layout
    words: np.ndarray
    distance_m: np.ndarray
    flags: np.ndarray

    @property
    def reflectivity(self) -> np.ndarray:
        return (self.flags & 0xFF).astype(np.uint8)


def check_packet(
    buf: bytes, *, ep1: bool = False, layouts: dict[tuple[int, int, int], Layout] | None = None
) -> tuple[str | None, Layout | None]:
    """Why ``buf`` is not a valid point packet (None when it is), and its layout.

    A valid packet is 1304 bytes, starts with a known frame flag that agrees with its seq
    (0xAAAA exactly on seq 0, 0xCCCC elsewhere, 0xBBBB anywhere), names a known model and
    echo count, and has a seq below the layout's packets per frame. ``layouts`` is a caller's
    dict that keeps the layouts met so far (a stream meets one or two), sparing their
    construction per packet.
    """
    if len(buf) != PACKET_LEN:
        return f"length {len(buf)} B, not {PACKET_LEN}", None
    flag = (buf[0] << 8) | buf[1]
    if flag not in (FLAG_START, FLAG_OTHER, FLAG_ALT):
        return f"unknown frame flag 0x{flag:04x}", None
    seq = ((buf[2] & 0x0F) << 8) | buf[3]
    # 0xAAAA marks seq 0 and 0xCCCC every other packet; 0xBBBB is undocumented, so any seq.
    if (flag == FLAG_START and seq != 0) or (flag == FLAG_OTHER and seq == 0):
        return f"frame flag 0x{flag:04x} on seq {seq}", None
    key = (buf[1303], buf[1302], buf[2] >> 6)
    layout = layouts.get(key) if layouts is not None else None
    if layout is None:
        try:
            layout = layout_of(*key, ep1=ep1)
        except ValueError as exc:
            return str(exc), None
        if layouts is not None:
            layouts[key] = layout
    if seq >= layout.packets:
        return f"seq {seq} beyond the {layout.packets} packets of {layout.name}", None
    return None, layout


def decode_packet(buf: bytes, *, ep1: bool = False, gps_year_base: int = 2000) -> Packet:
    """Decode one point packet.

    Raises
    ------
    ValueError : ``buf`` is not a valid point packet (the message says why).
    """
    why, layout = check_packet(buf, ep1=ep1)
    if why is not None or layout is None:
        raise ValueError(f"not an ML-30S point packet: {why}")
    arr = np.frombuffer(buf, dtype=np.uint8).reshape(1, PACKET_LEN)
    h = decode_headers(arr, gps_year_base=gps_year_base)
    words = point_words(arr)[0]
    raw, flags = split_words(words)
    return Packet(
        flag=int(h.flag[0]), seq=int(h.seq[0]), echo=int(h.echo[0]), ptp=bool(h.ptp[0]),
        t_ns=int(h.t_ns[0]), mode_byte=int(h.mode_byte[0]), type_byte=int(h.type_byte[0]),
        layout=layout, words=words, distance_m=raw * RANGE_UNIT_M, flags=flags,
    )  # fmt: skip
