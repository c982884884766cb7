"""The ML30S-A1 as it appears on the wire: its angle table and its 1304-byte point packets.

Written from ``../shared/specs/ml30s.md`` alone — §4.1 for the ``.cal`` text file, §2 and §3.1
for the layout, and the simulator checklist of §9 — never by calling the project's decoder, which
the round-trip tests then pin against this encoder.

Slot order (single echo, full resolution, type 0x04): packet ``seq`` (0–159) holds 40 groups of
8 point words; the fire number of (seq, g, k) is ``F = seq·320 + g·8 + k``, which is also the
point index; its calibration row is ``r = seq·40 + g`` and its FOV ``[0, 6, 1, 7, 2, 4, 3, 5][k]``.
Every per-slot array here has 51,200 entries in that order.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

PACKET_BYTES = 1304
PACKETS_PER_FRAME = 160
GROUPS, SLOTS_PER_GROUP = 40, 8
SLOTS_PER_PACKET = GROUPS * SLOTS_PER_GROUP
N_SLOTS = PACKETS_PER_FRAME * SLOTS_PER_PACKET  # 51 200
N_ROWS = 6400
FOV_OF_SLOT = np.array([0, 6, 1, 7, 2, 4, 3, 5])
RANGE_QUANTUM_M = 0.0015
PACKET_INTERVAL_NS = 250_000  # full resolution, §2.5 / §9 item 4
FIRE_INTERVAL_NS = 781.25  # 0.78125 µs between fires inside a packet (§2.5)
FRAME_PERIOD_NS = 100_000_000

# Bits 12–8 of returns in the 2020 A1 sample capture (§2.3, §9 item 3), measured as shares of all
# returns over its 10 frames: 0x0C00 67.8 %, 0x0000 17.4 %, 0x1C00 10.0 %, 0x0400 4.8 %.
RETURN_FLAG_BITS = np.array([0x0C00, 0x0000, 0x1C00, 0x0400], dtype=np.uint32)
RETURN_FLAG_SHARE = np.array([0.678, 0.174, 0.100, 0.048])
NO_RETURN_FLAGS = 0x1800  # every no-return word of that capture

# Bytes 1294–1301 of the A1 sample (§2.6): held constant, as the checklist allows.
STATUS_WORDS = (0x001F, 0x0882, 0x0911, 0xFFFF)
MODE_BYTE_A1 = 0xFF  # byte 1302 of old A1 firmware
TYPE_BYTE_A1 = 0x04  # byte 1303: ML30S-A1, 160 lines


def slot_rows_fovs() -> tuple[np.ndarray, np.ndarray]:
    """Calibration row (0-based) and FOV of each of the 51,200 slots, in packet order."""
    F = np.arange(N_SLOTS)
    return F // SLOTS_PER_GROUP, FOV_OF_SLOT[F % SLOTS_PER_GROUP]


@dataclass(frozen=True)
class AngleTable:
    """An ML30S angle table: ``azimuth_deg`` and ``elevation_deg`` of shape (6400, 8), float32.

    Rows are 0-based (file index − 1), columns FOV 0–7. ``text`` is the file as read, so a session
    can carry it byte for byte.
    """

    azimuth_deg: np.ndarray
    elevation_deg: np.ndarray
    text: bytes

    def slot_angles_deg(self) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth, elevation) of each slot in packet order, (51200,) float32 each, degrees."""
        r, f = slot_rows_fovs()
        return self.azimuth_deg[r, f], self.elevation_deg[r, f]


def read_angle_table(path: str | os.PathLike[str]) -> AngleTable:
    """Read a full-resolution ML30S ``.cal`` file (§4.1: optional ``#``/VERSION/Mode headers,
    then 6400 rows of 17 numbers: index, then azimuth and elevation for FOV 0–7)."""
    p = Path(path)
    text = p.read_bytes()
    rows: list[list[float]] = []
    header_done = False
    for lineno, line in enumerate(text.decode("ascii", "replace").splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if not header_done and (s.startswith("#") or s.startswith("VERSION")
                                or s.startswith("Mode")):
            continue
        header_done = True
        parts = s.split()
        if len(parts) != 17:
            raise ValueError(f"{p}: line {lineno}: expected 17 columns, found {len(parts)}")
        try:
            vals = [float(v) for v in parts]
        except ValueError as exc:
            raise ValueError(f"{p}: line {lineno}: not a number ({exc})") from exc
        if int(vals[0]) != len(rows) + 1:
            raise ValueError(f"{p}: line {lineno}: row index {parts[0]}, expected {len(rows) + 1}")
        rows.append(vals[1:])
    if len(rows) != N_ROWS:
        raise ValueError(f"{p}: {len(rows)} rows; a full ML30S table has {N_ROWS}")
    a = np.asarray(rows, dtype=np.float32).reshape(N_ROWS, 8, 2)
    return AngleTable(np.ascontiguousarray(a[:, :, 0]), np.ascontiguousarray(a[:, :, 1]), text)


def directions(azimuth_deg: np.ndarray, elevation_deg: np.ndarray) -> np.ndarray:
    """Unit vectors (N, 3) in the LiDAR frame for angles in degrees (§3.2: +Y boresight)."""
    az = np.radians(np.asarray(azimuth_deg, float))
    el = np.radians(np.asarray(elevation_deg, float))
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=1)


def encode_frame(
    raw19: np.ndarray, flags13: np.ndarray, *, t0_ns: int,
    packet_interval_ns: int = PACKET_INTERVAL_NS, status_words: np.ndarray | None = None,
) -> np.ndarray:
    """The 160 packets of one frame, byte for byte (§9).

    Parameters
    ----------
    raw19 : (51200,) integer, range in 1.5 mm units, 0 = no return, < 2¹⁹.
    flags13 : (51200,) integer, the word's low 13 bits (reflectivity in 7–0, flags in 12–8).
    t0_ns : device (PTP) time of packet 0, ns; packet ``seq`` is stamped ``t0 + seq·interval``.
    status_words : the four words of bytes 1294–1301, (4,) or (160, 4); None: the A1 sample's
        constants (§2.6 allows replaying a capture's or holding them constant).

    Returns
    -------
    ndarray of shape (160, 1304), uint8 — one UDP payload per row, in sequence order.
    """
    raw19 = np.asarray(raw19)
    flags13 = np.asarray(flags13)
    if raw19.shape != (N_SLOTS,) or flags13.shape != (N_SLOTS,):
        raise ValueError(f"raw19 and flags13 must have shape ({N_SLOTS},)")
    if raw19.min() < 0 or raw19.max() >= 1 << 19:
        raise ValueError("raw19 out of range 0..2^19-1")
    if flags13.min() < 0 or flags13.max() >= 1 << 13:
        raise ValueError("flags13 out of range 0..2^13-1")
    out = np.zeros((PACKETS_PER_FRAME, PACKET_BYTES), np.uint8)
    seq = np.arange(PACKETS_PER_FRAME)
    # 1. frame flag; 2. echo count 1, PTP time base, 12-bit seq.
    out[:, 0:2] = 0xCC
    out[0, 0:2] = 0xAA
    out[:, 2] = (1 << 6) | 0x20 | (seq >> 8)
    out[:, 3] = seq & 0xFF
    # 3. point words, big-endian, already in packet order.
    words = (raw19.astype(np.uint32) << np.uint32(13)) | flags13.astype(np.uint32)
    out[:, 4:1284] = words.astype(">u4").view(np.uint8).reshape(PACKETS_PER_FRAME, 1280)
    # 4. PTP timestamp: 48-bit seconds, ms and µs words.
    t_us = (t0_ns + seq * packet_interval_ns) // 1000
    sec, rem_us = np.divmod(t_us, 1_000_000)
    ms, us = np.divmod(rem_us, 1000)
    sec_bytes = sec.astype(">u8").view(np.uint8).reshape(-1, 8)[:, 2:8]
    out[:, 1284:1290] = sec_bytes
    out[:, 1290:1292] = ms.astype(">u2").view(np.uint8).reshape(-1, 2)
    out[:, 1292:1294] = us.astype(">u2").view(np.uint8).reshape(-1, 2)
    # 5. status words; 6. mode and type bytes.
    status = np.asarray(STATUS_WORDS if status_words is None else status_words)
    if status.shape not in ((4,), (PACKETS_PER_FRAME, 4)):
        raise ValueError(f"status_words must have shape (4,) or ({PACKETS_PER_FRAME}, 4)")
    words16 = np.ascontiguousarray(np.broadcast_to(status, (PACKETS_PER_FRAME, 4)), ">u2")
    out[:, 1294:1302] = words16.view(np.uint8).reshape(PACKETS_PER_FRAME, 8)
    out[:, 1302] = MODE_BYTE_A1
    out[:, 1303] = TYPE_BYTE_A1
    return out


def fire_offsets_ns() -> np.ndarray:
    """(51200,) int64: each fire's time after packet 0 of its frame (SDK rule, §2.5)."""
    F = np.arange(N_SLOTS)
    seq, f_in_packet = np.divmod(F, SLOTS_PER_PACKET)
    return seq * PACKET_INTERVAL_NS + np.trunc(f_in_packet * FIRE_INTERVAL_NS).astype(np.int64)


HEARTBEAT_BYTES = 138
HEARTBEAT_PORT = 55000


def encode_heartbeat(
    *, serial: str, lidar_ip: str, dest_ip: str, dest_port: int, echo_mode: int = 0x01,
    downsample: int = 0, time_sync: int = 1,
) -> bytes:
    """The 138-byte ML30S heartbeat (§7.3, sent about once a second to UDP 55000).

    Fields the table documents are filled (tag, version, serial, lidar IP, data port, time sync,
    destination IP, subnet mask, echo mode, retro parameters, downsample mode); the diagnostic
    words read 0xFF… as in the sample captures; the rest is zero.
    """
    import ipaddress

    if len(serial) > 18:
        raise ValueError(f"serial: {serial!r} is longer than 18 characters")
    b = bytearray(HEARTBEAT_BYTES)
    b[0:12] = b"ZVSHEARTBEAT"
    b[12:14] = (1).to_bytes(2, "big")
    b[14:32] = serial.encode("ascii").ljust(18, b"\x00")
    b[32:36] = bytes([0x00, 0x01, 0x05, 0x00])  # FPGA version of the sample
    b[48:52] = bytes([0x40, 0x00, 0x00, 0x19])  # embedded version of the sample
    b[56] = 0xFF
    b[57:61] = b"\xff\xff\xff\xff"
    b[61] = 0xFF
    b[64:68] = ipaddress.IPv4Address(lidar_ip).packed
    b[68:72] = int(dest_port).to_bytes(4, "big")
    b[72] = time_sync
    b[73:77] = ipaddress.IPv4Address(dest_ip).packed
    b[78:82] = ipaddress.IPv4Address("255.255.255.0").packed
    b[92] = echo_mode
    b[94], b[95] = 135, 40  # retro parameters of the sample
    b[97] = downsample
    return bytes(b)
