"""A frame's point words to per-slot arrays in a few compiled loops (numba, cached on disk).

:func:`drivers.ml30s.frames.decode_frame` as whole-array numpy made a dozen passes over the
frame's 51,200 slots (shifts, masks, a float64 distance, three float64 multiplies cast into
float32 columns, the missing/valid masks, the per-slot times): 0.59 ms a frame, 0.32 ms here,
with the same arithmetic (float64 distance and direction products, rounded to float32 once),
so the frames are bit-identical. Compiled code is cached beside the module (or in the user's
cache), so only a machine's first run compiles it (~1 s).
"""

from __future__ import annotations

import numba
import numpy as np

from drivers.ml30s.packet import POINTS_PER_PACKET, RANGE_UNIT_M


@numba.njit(cache=True, nogil=True)
def _decode(words, filled, t_dev_ns, axes, time_offset_ns, xyz, distance, reflectivity, flags,
            missing, valid, t_ns):
    # A loop per kind of output, each over slices from 0: one loop doing everything ran at
    # 0.24 ms a frame, these at 0.16 (LLVM keeps each SIMD).
    w = words.reshape(-1)
    n = w.size
    x, y, z = axes[0], axes[1], axes[2]
    flat = xyz.reshape(-1)
    for i in range(n):
        distance[i] = np.float32((w[i] >> 13) * RANGE_UNIT_M)
    for i in range(n):
        d = (w[i] >> 13) * RANGE_UNIT_M  # float64, rounded once per axis, as before
        flat[3 * i] = np.float32(x[i] * d)
        flat[3 * i + 1] = np.float32(y[i] * d)
        flat[3 * i + 2] = np.float32(z[i] * d)
    for i in range(n):
        f = np.uint16(w[i] & 0x1FFF)
        flags[i] = f
        reflectivity[i] = np.uint8(f & 0xFF)  # the low byte
    for p in range(words.shape[0]):
        present = filled[p]
        keep = np.int64(1) if present else np.int64(0)  # an absent packet's slots: t_ns 0
        t0 = t_dev_ns[p]
        lo, hi = p * POINTS_PER_PACKET, (p + 1) * POINTS_PER_PACKET
        wp, off, miss, val, tt = w[lo:hi], time_offset_ns[lo:hi], missing[lo:hi], \
            valid[lo:hi], t_ns[lo:hi]
        for j in range(POINTS_PER_PACKET):
            miss[j] = not present
            val[j] = (wp[j] >= 1 << 13) & present  # a return (raw range > 0) that arrived
            tt[j] = (t0 + off[j]) * keep


def decode_slots(
    words: np.ndarray, filled: np.ndarray, t_dev_ns: np.ndarray, axes: np.ndarray | None,
    time_offset_ns: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-slot arrays of a frame from its point words.

    Parameters
    ----------
    words : (P, 320) uint32, native order (:func:`drivers.ml30s.packet.point_words`).
    filled : (P,) bool; t_dev_ns : (P,) int64, each packet's device time.
    axes : (3, P·320) float64 unit directions by axis, or None (xyz is left NaN).
    time_offset_ns : (P·320,) int64, each slot's fire time after its packet's.

    Returns
    -------
    xyz (N, 3) float32, distance (N,) float32, reflectivity uint8, flags uint16, missing bool,
    valid bool, t_ns int64: as :class:`drivers.types.LidarFrame` holds them.
    """
    n = words.size
    out = (np.empty((n, 3), np.float32), np.empty(n, np.float32), np.empty(n, np.uint8),
           np.empty(n, np.uint16), np.empty(n, np.bool_), np.empty(n, np.bool_),
           np.empty(n, np.int64))
    if axes is None:
        # Without a table the products are NaN: NaN directions give NaN xyz for every slot.
        # Read-only as a table's are, so both take the one compiled specialisation.
        axes = np.full((3, n), np.nan)
        axes.setflags(write=False)
    _decode(words, filled, t_dev_ns, axes, time_offset_ns, *out)
    return out


def ready() -> None:
    """Load the compiled kernel now (or, on a machine's first run, compile it: ~1 s), not at
    the first frame: a live receiver must not stall reading while packets arrive."""
    axes = np.zeros((3, POINTS_PER_PACKET))
    axes.setflags(write=False)
    decode_slots(np.zeros((1, POINTS_PER_PACKET), np.uint32), np.ones(1, np.bool_),
                 np.zeros(1, np.int64), axes, np.zeros(POINTS_PER_PACKET, np.int64))
