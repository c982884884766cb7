"""Vectorised float32 arctangent in numpy, for machines where numpy's own is scalar.

numpy's float32 ``arctan2`` is SIMD only with AVX-512 (its SVML path); on an AVX2 machine it runs
one element at a time and takes most of the time of a DoP/AoP image. :func:`atan2` computes it
from whole-array numpy operations, which are SIMD on every x86 machine:

- reduction to [−1, 1] without an octant swap: atan(|y|/|x|) = π/4 + atan(v),
  v = (|y| − |x|)/(|y| + |x|);
- atan(v) ≈ v·P(v²), P of degree 6, fitted minimax on [0, 1] (error 2.5e-7 rad);
- back to the half-plane and the sign: 3π/4 − atan(v) where x is negative (−0 included), and
  the sign of y (±0 included), both as bit operations. Zeros over zeros, infinities over
  infinities, NaN and sums past the float32 range are the few elements handed to numpy's own
  arctan2.

Against numpy's float64 ``arctan2`` the error is ≤ 1e-6 rad over the whole plane (signed zeros,
tiny and huge values, infinities; NaN where numpy gives NaN). The work goes in blocks of
:data:`BLOCK` elements, so that the dozen temporaries of a block stay in the core's cache.
"""

from __future__ import annotations

import numpy as np

# v·P(v²) ≈ atan(v) on [−1, 1], minimax (Lawson's iteratively re-weighted least squares on 4000
# Chebyshev nodes), max error 2.47e-7 rad; highest power first, for Horner's rule.
_ATAN_COEFFS = (0.00681178, -0.03360419, 0.07962364, -0.1323334, 0.19807815, -0.33317368,
                0.99999611)
# Elements per block: 64 Ki float32 is 256 KiB per temporary; fewer, larger blocks lose to the
# cache, more, smaller ones to the per-call cost of each ufunc (measured: 16 Ki 4.1 ms, 64 Ki
# 2.8 ms, 128 Ki 2.7 ms, 256 Ki 3.0 ms, the whole 720 × 576 frame at once 6.4 ms).
BLOCK = 65536


_SIGN = np.uint32(0x80000000)


class _Work:
    """Scratch arrays for one block, reused from block to block."""

    def __init__(self, n: int) -> None:
        self.ax = np.empty(n, np.float32)
        self.ay = np.empty(n, np.float32)
        self.v = np.empty(n, np.float32)
        self.s = np.empty(n, np.float32)


def _block(y: np.ndarray, x: np.ndarray, out: np.ndarray, w: _Work, scale: float) -> None:
    """``out`` = scale·atan2(y, x) for one block (1-D float32 arrays of one length).

    Masked ufuncs (``where=``) and ``copysign`` are not SIMD in numpy, so the half-plane and
    the sign are set with bit operations on the float32 patterns.
    """
    n = len(out)
    ax, ay, v, s = w.ax[:n], w.ay[:n], w.v[:n], w.s[:n]
    np.abs(x, out=ax)
    np.abs(y, out=ay)
    # atan(|y|/|x|) = π/4 + atan(v), v = (|y| − |x|)/(|y| + |x|) ∈ [−1, 1]: no octant swap.
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        np.add(ay, ax, out=s)
        np.subtract(ay, ax, out=v)
        np.divide(v, s, out=v)
    # max() propagates NaN (0/0, ∞/∞, a NaN input) and sees a sum past the float32 range.
    special = not (np.isfinite(v.max()) and np.isfinite(s.max()))
    np.multiply(v, v, out=s)
    c = np.float32(scale)
    np.multiply(s, np.float32(_ATAN_COEFFS[0]) * c, out=out)
    for k in _ATAN_COEFFS[1:-1]:
        np.add(out, np.float32(k) * c, out=out)
        np.multiply(out, s, out=out)
    np.add(out, np.float32(_ATAN_COEFFS[-1]) * c, out=out)
    np.multiply(out, v, out=out)  # p = atan(v) ∈ [−π/4, π/4]
    # atan2(|y|, x) = π/4 + p for x ≥ 0 and 3π/4 − p for x < 0 (−0 too): flip p's sign bit with
    # x's, and the offset π/2 − q with q = ±π/4 carrying x's sign bit.
    bits, sx = out.view(np.uint32), s.view(np.uint32)
    np.bitwise_and(x.view(np.uint32), _SIGN, out=sx)
    np.bitwise_xor(bits, sx, out=bits)
    np.bitwise_or(sx, np.float32(0.25 * np.pi * scale).view(np.uint32), out=sx)
    np.add(out, np.float32(0.5 * np.pi) * c, out=out)
    np.subtract(out, s, out=out)
    # r ∈ [0, π]·scale; the last rounding can leave −1e-8 for y = 0, x > 0.
    np.abs(out, out=out)
    # OR in y's sign bit.
    sign = v.view(np.uint32)
    np.bitwise_and(y.view(np.uint32), _SIGN, out=sign)
    np.bitwise_or(bits, sign, out=bits)
    if special:
        # Both zero (0/0), both infinite (∞/∞), a NaN, or |y| + |x| past the float32 range:
        # those few elements from numpy's own arctan2, in float64.
        with np.errstate(over="ignore"):
            np.add(ay, ax, out=s)
        bad = ~np.isfinite(s) | (s == 0)
        yb, xb = y[bad].astype(np.float64), x[bad].astype(np.float64)
        out[bad] = (np.arctan2(yb, xb) * scale).astype(np.float32)


def atan2(y: np.ndarray, x: np.ndarray, *, scale: float = 1.0,
          out: np.ndarray | None = None) -> np.ndarray:
    """scale·atan2(y, x), float32, elementwise (module docstring for the method and its error).

    Parameters
    ----------
    y, x : ndarray, same shape, float32 (other dtypes are converted).
    scale : the result's unit per radian, > 0 (e.g. 180/π for degrees); folded into the
        polynomial.
    out : ndarray of that shape, float32, C-contiguous, optional — may not alias ``y`` or ``x``.

    Returns
    -------
    ndarray, float32, in [−π, π]·scale.
    """
    yy = np.ascontiguousarray(y, dtype=np.float32)
    xx = np.ascontiguousarray(x, dtype=np.float32)
    if yy.shape != xx.shape:
        raise ValueError(f"y has shape {yy.shape}, x has {xx.shape}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be finite and > 0, got {scale!r}")
    if out is None:
        out = np.empty(yy.shape, np.float32)
    elif out.shape != yy.shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous float32 array of shape {yy.shape}")
    fy, fx, fo = yy.reshape(-1), xx.reshape(-1), out.reshape(-1)
    w = _Work(min(BLOCK, fo.size))
    for i in range(0, fo.size, BLOCK):
        j = min(i + BLOCK, fo.size)
        _block(fy[i:j], fx[i:j], fo[i:j], w, scale)
    return out
