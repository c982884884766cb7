"""A frame's packets to per-slot arrays in compiled loops (numba, cached on disk).

:func:`drivers.ml30s.frames.decode_frame` as whole-array numpy made a dozen passes over the
frame's 51,200 slots (shifts, masks, a float64 distance, three float64 multiplies cast into
float32 columns, the missing/valid masks, the per-slot times): 0.59 ms a frame. Here one packet
is decoded at a time, its 320 point words read big-endian straight from the packet bytes into
a word buffer that stays in L1, then a loop per kind of output over the packet's slots (so
LLVM keeps each SIMD). The arithmetic is the same as the numpy version's (float64 distance and
direction products, rounded to float32 once), so the frames are bit-identical.

What a frame costs is mostly memory traffic: 1.2 MB of float64 directions read and 1.5 MB of
outputs written, with the pcap stream evicting both between frames. So nothing else is read
a slot: the words are not first copied out into a native uint32 array, a slot's fire time
comes from a 320-entry table (every packet of a layout fires its slots at the same offsets)
instead of a frame-long int64 one, and an absent packet's row is never read (its slots are
written as zero words), so the assembler need not clear a frame's buffer.

Compiled code is cached beside the module (or in the user's cache), so only a machine's
first run compiles it (~1 s); :func:`ready` (run by ``app.warmup``) does that up front.
"""

from __future__ import annotations

import numba
import numpy as np

from drivers.ml30s.packet import PACKET_LEN, POINTS_PER_PACKET, RANGE_UNIT_M

_WORDS_AT = 4  # byte offset of a packet's first point word


@numba.njit(cache=True, nogil=True)
def _decode(packets, filled, t_dev_ns, axes, offset_ns, xyz, distance, reflectivity, flags,
            missing, valid, t_ns):
    K = POINTS_PER_PACKET
    x, y, z = axes[0], axes[1], axes[2]
    flat = xyz.reshape(-1)
    w = np.empty(K, np.uint32)
    for p in range(packets.shape[0]):
        present = filled[p]
        row = packets[p]
        if present:
            for j in range(K):
                b = _WORDS_AT + 4 * j
                w[j] = (np.uint32(row[b]) << 24) | (np.uint32(row[b + 1]) << 16) | (
                    np.uint32(row[b + 2]) << 8) | np.uint32(row[b + 3])
        else:
            w[:] = 0
        lo, hi = p * K, (p + 1) * K
        xs, ys, zs, dist, out = x[lo:hi], y[lo:hi], z[lo:hi], distance[lo:hi], flat[3 * lo:3 * hi]
        for j in range(K):
            d = (w[j] >> 13) * RANGE_UNIT_M  # float64, rounded once per output
            dist[j] = np.float32(d)
            out[3 * j] = np.float32(xs[j] * d)
            out[3 * j + 1] = np.float32(ys[j] * d)
            out[3 * j + 2] = np.float32(zs[j] * d)
        fl, rf = flags[lo:hi], reflectivity[lo:hi]
        for j in range(K):
            f = np.uint16(w[j] & 0x1FFF)
            fl[j] = f
            rf[j] = np.uint8(f & 0xFF)  # the low byte
        keep = np.int64(1) if present else np.int64(0)  # an absent packet's slots: t_ns 0
        t0 = t_dev_ns[p]
        miss, val, tt = missing[lo:hi], valid[lo:hi], t_ns[lo:hi]
        for j in range(K):
            miss[j] = not present
            val[j] = w[j] >= 1 << 13  # a return (raw range > 0); an absent packet's words are 0
            tt[j] = (t0 + offset_ns[j]) * keep


def _frozen(a: np.ndarray, dtype: type) -> np.ndarray:
    """``a`` as a read-only C-contiguous array of ``dtype`` (a view when it already is one),
    so every caller's arrays take the one compiled specialisation :func:`ready` loads."""
    if a.dtype == dtype and not a.flags.writeable and a.flags.c_contiguous:
        return a  # the cached tables
    v: np.ndarray = np.ascontiguousarray(a, dtype=dtype).view()
    v.setflags(write=False)
    return v


def decode_slots(
    packets: np.ndarray, filled: np.ndarray, t_dev_ns: np.ndarray, axes: np.ndarray | None,
    offset_ns: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-slot arrays of a frame from its packets.

    Parameters
    ----------
    packets : (P, 1304) uint8, row ``seq`` = the packet of that seq; rows not ``filled`` are
        not read (their slots decode as zero words).
    filled : (P,) bool; t_dev_ns : (P,) int64, each packet's device time.
    axes : (3, P·320) float64 unit directions by axis, or None (xyz is left NaN).
    offset_ns : (320,) int64, each slot's fire time after its packet's (the same for every
        packet of a layout: ``slot_tables(layout).time_offset_ns[:320]``).

    Returns
    -------
    xyz (N, 3) float32, distance (N,) float32, reflectivity uint8, flags uint16, missing bool,
    valid bool, t_ns int64: as :class:`drivers.types.LidarFrame` holds them.
    """
    if packets.ndim != 2 or packets.shape[1] != PACKET_LEN:
        raise ValueError(f"packets of shape {packets.shape}: expected (P, {PACKET_LEN})")
    P = packets.shape[0]
    if offset_ns.shape != (POINTS_PER_PACKET,):
        raise ValueError(f"offset_ns of shape {offset_ns.shape}: expected ({POINTS_PER_PACKET},)")
    n = P * POINTS_PER_PACKET
    out = (np.empty((n, 3), np.float32), np.empty(n, np.float32), np.empty(n, np.uint8),
           np.empty(n, np.uint16), np.empty(n, np.bool_), np.empty(n, np.bool_),
           np.empty(n, np.int64))
    if axes is None:
        # Without a table the products are NaN: NaN directions give NaN xyz for every slot.
        axes = np.full((3, n), np.nan)
    if axes.shape != (3, n):
        raise ValueError(f"axes of shape {axes.shape}: expected (3, {n})")
    _decode(_frozen(packets, np.uint8), _frozen(filled, np.bool_), _frozen(t_dev_ns, np.int64),
            _frozen(axes, np.float64), _frozen(offset_ns, np.int64), *out)
    return out


def ready() -> None:
    """Load the compiled kernel now (or, on a machine's first run, compile it: ~1 s), not at
    the first frame: a live receiver must not stall reading while packets arrive."""
    decode_slots(np.zeros((1, PACKET_LEN), np.uint8), np.ones(1, np.bool_),
                 np.zeros(1, np.int64), np.zeros((3, POINTS_PER_PACKET)),
                 np.zeros(POINTS_PER_PACKET, np.int64))
