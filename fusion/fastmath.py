"""Vectorised float32 arctangent in numpy, for machines where numpy's own is scalar.

numpy's float32 ``arctan2`` is SIMD only with AVX-512 (its SVML path); on an AVX2 machine it runs
one element at a time and takes most of the time of a DoP/AoP image. :func:`atan2` computes it
from whole-array numpy operations, which are SIMD on every x86 machine:

- octant reduction: t = min(|y|, |x|) / max(|y|, |x|) ∈ [0, 1];
- atan(t) ≈ t·P(t²), P of degree 6, fitted minimax on [0, 1] (error 2.5e-7 rad);
- back to the octant: π/2 − r where |y| > |x|, π − r where x is negative (−0 included), and the
  sign of y (±0 included).

Against numpy's float64 ``arctan2`` the error is ≤ 1e-6 rad over the whole plane (signed zeros,
tiny and huge values, infinities; NaN where numpy gives NaN). The work goes in blocks of
:data:`BLOCK` elements, so that the dozen temporaries of a block stay in the core's cache.
"""

from __future__ import annotations

import numpy as np

# t·P(t²) ≈ atan(t) on [0, 1], minimax (Lawson's iteratively re-weighted least squares on 4000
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
        self.t = np.empty(n, np.float32)
        self.s = np.empty(n, np.float32)
        self.m = np.empty(n, bool)


def _block(y: np.ndarray, x: np.ndarray, out: np.ndarray, w: _Work, scale: float) -> None:
    """``out`` = scale·atan2(y, x) for one block (1-D float32 arrays of one length).

    Masked ufuncs (``where=``) and ``copysign`` are not SIMD in numpy, so the octant is undone
    with arithmetic on 0/1 factors and the sign of y is copied as a bit.
    """
    n = len(out)
    ax, ay, t, s, m = w.ax[:n], w.ay[:n], w.t[:n], w.s[:n], w.m[:n]
    np.abs(x, out=ax)
    np.abs(y, out=ay)
    np.minimum(ax, ay, out=t)
    np.maximum(ax, ay, out=s)
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(t, s, out=t)
    np.isnan(t, out=m)
    if m.any():
        # 0/0 (both zero) is the angle of the axis, t = 0; ∞/∞ is the diagonal, t = 1. NaN
        # inputs stay NaN (their max is NaN, neither zero nor infinite).
        np.copyto(t, np.float32(0.0), where=m & (s == 0))
        np.copyto(t, np.float32(1.0), where=m & np.isinf(s))
    np.multiply(t, t, out=s)
    c = np.float32(scale)
    np.multiply(s, np.float32(_ATAN_COEFFS[0]) * c, out=out)
    for k in _ATAN_COEFFS[1:-1]:
        np.add(out, np.float32(k) * c, out=out)
        np.multiply(out, s, out=out)
    np.add(out, np.float32(_ATAN_COEFFS[-1]) * c, out=out)
    np.multiply(out, t, out=out)  # r = atan(t) ∈ [0, π/4]
    # |y| > |x|: r ← π/2 − r, as r + f·(π/2 − 2r) with f ∈ {0, 1}.
    np.greater(ay, ax, out=t)
    _reflect(out, t, s, np.float32(0.5 * np.pi) * c)
    # x < 0 (−0 too): r ← π − r.
    np.signbit(x, out=t)
    _reflect(out, t, s, np.float32(np.pi) * c)
    # r = scale·|atan2(y, x)| here: XOR in y's sign bit (for a negative scale too).
    bits, ybits = out.view(np.uint32), y.view(np.uint32)
    sign = ax.view(np.uint32)
    np.bitwise_and(ybits, _SIGN, out=sign)
    np.bitwise_xor(bits, sign, out=bits)


def _reflect(r: np.ndarray, f: np.ndarray, tmp: np.ndarray, about: np.float32) -> None:
    """r ← about − r where f = 1, r where f = 0 (f a float 0/1 array; tmp scratch)."""
    np.multiply(r, np.float32(-2.0), out=tmp)
    np.add(tmp, about, out=tmp)
    np.multiply(tmp, f, out=tmp)
    np.add(r, tmp, out=r)


def atan2(y: np.ndarray, x: np.ndarray, *, scale: float = 1.0,
          out: np.ndarray | None = None) -> np.ndarray:
    """scale·atan2(y, x), float32, elementwise (module docstring for the method and its error).

    Parameters
    ----------
    y, x : ndarray, same shape, float32 (other dtypes are converted).
    scale : the result's unit per radian (e.g. 180/π for degrees); folded into the polynomial.
    out : ndarray of that shape, float32, C-contiguous, optional — may not alias ``y`` or ``x``.

    Returns
    -------
    ndarray, float32, in [−π, π]·scale.
    """
    yy = np.ascontiguousarray(y, dtype=np.float32)
    xx = np.ascontiguousarray(x, dtype=np.float32)
    if yy.shape != xx.shape:
        raise ValueError(f"y has shape {yy.shape}, x has {xx.shape}")
    if not np.isfinite(scale) or scale == 0:
        raise ValueError(f"scale must be finite and non-zero, got {scale!r}")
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
