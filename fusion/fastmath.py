"""Compiled per-pixel kernels: a float32 arctangent, Stokes from exposures, DoP and AoP.

numpy's float32 ``arctan2`` is SIMD only with AVX-512 (its SVML path); on an AVX2 machine it runs
one element at a time and takes most of the time of a DoP/AoP image. Written as whole-array
numpy operations instead, the Stokes + DoP + AoP of a PAL frame set is ~50 passes over memory of
~0.09 ms each (in cache or not: numpy's per-pass cost on this machine kind), so it cannot go
below ~4.5 ms; OpenCV's ``phase`` is one SIMD pass but only good to 1.7e-4 rad. These kernels,
compiled with numba (cached on disk, so only the first run on a machine compiles them), do the
whole computation in one pass per function, with the same arithmetic as the numpy version had.
:func:`stokes_dop_aop_into` chains the two a row at a time, so that DoP and AoP read each row's
Stokes planes from the core's cache, not back from memory (a PAL set's planes are 5 MB).

The arctangent (:func:`atan2`):

- reduction to [−1, 1] without an octant swap: atan(|y|/|x|) = π/4 + atan(v),
  v = (|y| − |x|)/(|y| + |x|);
- atan(v) ≈ v·P(v²), P of degree 6, fitted minimax on [0, 1] (error 2.5e-7 rad);
- back to the half-plane and the sign: 3π/4 − atan(v) where x is negative (−0 included), and
  the sign of y (±0 included). Zeros over zeros, infinities over infinities, NaN and sums past
  the float32 range are the few elements computed by the float64 ``atan2`` instead.

Against numpy's float64 ``arctan2`` the error is ≤ 1e-6 rad over the whole plane (signed zeros,
tiny and huge values, infinities; NaN where numpy gives NaN). Every kernel is single-threaded: a
caller that wants cores splits the image.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# v·P(v²) ≈ atan(v) on [−1, 1], minimax (Lawson's iteratively re-weighted least squares on 4000
# Chebyshev nodes), max error 2.47e-7 rad; highest power first, for Horner's rule.
_ATAN_COEFFS = (0.00681178, -0.03360419, 0.07962364, -0.1323334, 0.19807815, -0.33317368,
                0.99999611)

# error_model="numpy": a float division by zero gives inf/NaN as numpy does, not an exception.
# cache=True: compiled code is kept beside the module (or in the user's cache when that is not
# writable), so a process pays ~1 s of compilation only the first time on a machine.
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")
_inline = numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")

_F32 = np.float32


def _constants(scale: float) -> tuple[np.float32, ...]:
    """The polynomial's coefficients times ``scale``, then π/4·scale and π/2·scale, float32."""
    c = _F32(scale)
    return (*(_F32(k) * c for k in _ATAN_COEFFS), _F32(0.25 * np.pi * scale),
            _F32(0.5 * np.pi) * c)


@_inline
def _atan2_fast(y, x, k):
    """scale·atan2(y, x) for float32 y, x, with ``k`` from :func:`_constants`; NaN where
    |y| + |x| is zero, infinite or NaN (:func:`_atan2_special` gives those)."""
    ax = abs(x)
    ay = abs(y)
    s = ay + ax
    # + (s − s): 0 for a finite sum, NaN for an infinite one, so that every special element
    # (0/0, ∞/∞, a NaN, a sum past float32's range) comes out NaN and one test finds them all.
    v = (ay - ax) / s + (s - s)
    z = v * v
    p = z * k[0]
    p = (p + k[1]) * z
    p = (p + k[2]) * z
    p = (p + k[3]) * z
    p = (p + k[4]) * z
    p = (p + k[5]) * z
    p = (p + k[6]) * v  # atan(v) ∈ [−π/4, π/4]
    # atan2(|y|, x) = π/4 + p for x ≥ 0 and 3π/4 − p for x < 0 (−0 too).
    q = k[7]
    if math.copysign(1.0, x) < 0.0:
        p = -p
        q = -q
    r = abs((p + k[8]) - q)  # the last rounding can leave −1e-8 for y = 0, x > 0
    return math.copysign(r, y)


@_inline
def _is_special(y, x):
    s = abs(y) + abs(x)
    return not (s != 0.0 and s - s == 0.0)


@_inline
def _atan2_special(y, x, scale):
    return np.float32(math.atan2(np.float64(y), np.float64(x)) * scale)


BLOCK = 2048  # elements per chunk: a chunk with a special one is scanned again from L1


@_inline
def _specials(y, x, idx):
    """Indices of the elements of y (and x), at most ``idx.size``, that :func:`_atan2_fast`
    leaves NaN, into ``idx``; returns how many. Found without a branch: with one, LLVM computes the
    float64 atan2 for every element and throws most away (16 ms a frame)."""
    m = 0
    for i in range(y.size):
        idx[m] = i
        m += _is_special(y[i], x[i])
    return m


@_jit
def _atan2_kernel(y, x, out, k, scale):
    idx = np.empty(BLOCK, np.int64)
    for start in range(0, out.size, BLOCK):
        # Slices and a loop from 0: LLVM leaves a loop over range(start, stop) scalar (5×).
        yc, xc, oc = y[start:start + BLOCK], x[start:start + BLOCK], out[start:start + BLOCK]
        # The loop stays SIMD as long as its only test is the NaN flag (an or-reduction).
        special = False
        for i in range(oc.size):
            r = _atan2_fast(yc[i], xc[i], k)
            oc[i] = r
            special |= r != r
        if special:
            for i in idx[:_specials(yc, xc, idx)]:
                oc[i] = _atan2_special(yc[i], xc[i], scale)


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
    _atan2_kernel(yy.reshape(-1), xx.reshape(-1), out.reshape(-1), _constants(scale),
                  float(scale))
    return out


@_inline
def _aop_deg(r):
    """AoP from r = (90/π)·atan2(S2, −S1): 90° − r, with the rounding at the ends folded to 0°."""
    a = np.float32(90.0) - r
    if a >= 180.0 or a < 0.0:
        a = np.float32(0.0)
    return a


@_inline
def _dop_aop_span(a0, a1, a2, floor, dc, tc, k, scale, idx):
    """DoP and AoP (degrees) of at most ``idx.size`` elements of flat float32 Stokes planes;
    S0 ≤ ``floor`` is NaN in both.

    atan2(S2, −S1) = 180° − atan2(S2, S1) (mod 360°), so AoP = 90° − ½·atan2(S2, −S1), which
    lands in [0°, 180°] without a branch.
    """
    nan = np.float32(np.nan)
    special = False
    for i in range(a0.size):
        a, b, c = a0[i], a1[i], a2[i]
        mag = np.float32(math.sqrt(b * b + c * c))
        # min(√(S1² + S2²), S0)/S0 is min(DoP, 1) where S0 > 0; a NaN in either stays NaN.
        d = (a if mag > a else mag) / a
        r = _atan2_fast(c, -b, k)
        special |= r != r
        t = _aop_deg(r)
        if a <= floor:  # NaN S0 compares False and gives NaN by itself
            d = nan
            t = nan
        dc[i] = d
        tc[i] = t
    if special:
        for i in idx[:_specials(a2, a1, idx)]:
            if not a0[i] <= floor:
                tc[i] = _aop_deg(_atan2_special(a2[i], -a1[i], scale))


@_jit
def _dop_aop_kernel(s0, s1, s2, floor, dop, aop, k, scale):
    """:func:`_dop_aop_span` over whole flat planes, a chunk of ``BLOCK`` at a time."""
    idx = np.empty(BLOCK, np.int64)
    for start in range(0, s0.size, BLOCK):
        end = start + BLOCK
        _dop_aop_span(s0[start:end], s1[start:end], s2[start:end], floor, dop[start:end],
                      aop[start:end], k, scale, idx)


def dop_aop_into(s0: np.ndarray, s1: np.ndarray, s2: np.ndarray, *, s0_floor: float,
                 dop: np.ndarray, aop_deg: np.ndarray) -> None:
    """Fill ``dop`` and ``aop_deg`` from Stokes planes: the arithmetic of
    :func:`fusion.polarization.dop_aop`, which checks the arguments (all 1-D, C-contiguous,
    float32, one length)."""
    _dop_aop_kernel(s0, s1, s2, np.float32(s0_floor), dop, aop_deg, _constants(90.0 / np.pi),
                    90.0 / np.pi)


@_inline
def _stokes_row(stack, pinv, saturation, check, out, flags, r):
    """out[k, r] = Σᵢ pinv[k, i]·stack[i, r] for row ``r`` in float32 (each exposure rounded to
    float32 first), so that the planes' partial sums stay in the core's cache; NaN in all planes
    where an exposure is at or above ``saturation`` (when ``check``; a NaN exposure makes the
    pixel's maximum NaN, which compares below)."""
    n, _, w = stack.shape
    nan = np.float32(np.nan)
    o0, o1, o2 = out[0, r], out[1, r], out[2, r]
    p0, p1, p2 = pinv[0, 0], pinv[1, 0], pinv[2, 0]
    row = stack[0, r]
    for c in range(w):
        v = np.float32(row[c])
        o0[c] = p0 * v
        o1[c] = p1 * v
        o2[c] = p2 * v
    for i in range(1, n):
        p0, p1, p2 = pinv[0, i], pinv[1, i], pinv[2, i]
        row = stack[i, r]
        for c in range(w):
            v = np.float32(row[c])
            o0[c] += p0 * v
            o1[c] += p1 * v
            o2[c] += p2 * v
    if check:
        # Saturated: some exposure ≥ saturation and none NaN (numpy's maximum of the
        # exposures would be NaN, which compares below), as flags, so that it stays SIMD.
        hit, nan_in = flags[0], flags[1]
        for c in range(w):
            hit[c] = False
            nan_in[c] = False
        for i in range(n):
            row = stack[i, r]
            for c in range(w):
                hit[c] |= row[c] >= saturation
                nan_in[c] |= row[c] != row[c]
        for c in range(w):
            if hit[c] and not nan_in[c]:
                o0[c] = nan
                o1[c] = nan
                o2[c] = nan


@_jit
def _stokes_kernel(stack, pinv, saturation, check, out, flags):
    """:func:`_stokes_row` for every row."""
    for r in range(stack.shape[1]):
        _stokes_row(stack, pinv, saturation, check, out, flags, r)


@_jit
def _stokes_dop_aop_kernel(stack, pinv, saturation, check, out, flags, floor, dop, aop, k,
                           scale):
    """Stokes, then DoP and AoP, a row at a time: each row's S0, S1, S2 are read back from the
    core's cache while they are still there, not from memory in a second pass."""
    idx = np.empty(BLOCK, np.int64)
    w = stack.shape[2]
    for r in range(stack.shape[1]):
        _stokes_row(stack, pinv, saturation, check, out, flags, r)
        for start in range(0, w, BLOCK):
            end = start + BLOCK
            _dop_aop_span(out[0, r, start:end], out[1, r, start:end], out[2, r, start:end],
                          floor, dop[r, start:end], aop[r, start:end], k, scale, idx)


def _saturation_test(stack: np.ndarray, saturation: float | None
                     ) -> tuple[bool, float | np.generic]:
    """Whether to test for saturation, and the level to test ``stack`` against."""
    check = saturation is not None
    level = 0.0 if saturation is None else float(saturation)
    threshold: float | np.generic = level
    if check and np.issubdtype(stack.dtype, np.integer):
        # Compared in the images' own integer type, which keeps the test SIMD (1.3 ms a PAL
        # frame set as float64): v ≥ s ⟺ v ≥ ⌈s⌉ for an integer v.
        info = np.iinfo(stack.dtype)
        if not level <= info.max:  # above every value, or NaN: nothing saturates
            return False, stack.dtype.type(0)
        threshold = stack.dtype.type(info.min if level <= info.min else math.ceil(level))
    return check, threshold


def stokes_into(stack: np.ndarray, pinv: np.ndarray, *, saturation: float | None,
                out: np.ndarray) -> None:
    """Fill ``out`` (3, H, W) float32 with ``pinv`` (3, N) float32 applied to ``stack``
    (N, H, W, any real dtype) per pixel: the arithmetic of :func:`fusion.polarization.stokes`,
    which checks the arguments."""
    flags = np.empty((2, stack.shape[2]), np.bool_)
    check, threshold = _saturation_test(stack, saturation)
    _stokes_kernel(stack, pinv, threshold, check, out, flags)


def stokes_dop_aop_into(stack: np.ndarray, pinv: np.ndarray, *, saturation: float | None,
                        s0_floor: float, out: np.ndarray, dop: np.ndarray,
                        aop_deg: np.ndarray) -> None:
    """:func:`stokes_into`, then :func:`dop_aop_into` on its result (``dop`` and ``aop_deg``
    (H, W) float32, C-contiguous), in one pass over memory: the arithmetic of
    :func:`fusion.polarization.stokes_dop_aop`, which checks the arguments."""
    flags = np.empty((2, stack.shape[2]), np.bool_)
    check, threshold = _saturation_test(stack, saturation)
    _stokes_dop_aop_kernel(stack, pinv, threshold, check, out, flags, np.float32(s0_floor), dop,
                           aop_deg, _constants(90.0 / np.pi), 90.0 / np.pi)


@_inline
def _row_sum(stack, r, acc):
    """acc = Σᵢ stack[i, r] in float64, frame after frame (the order of numpy's sum over the
    first axis, so the same roundings)."""
    row = stack[0, r]
    for c in range(acc.size):
        acc[c] = np.float64(row[c])
    for i in range(1, stack.shape[0]):
        row = stack[i, r]
        for c in range(acc.size):
            acc[c] += np.float64(row[c])


@_jit
def _mean_var_kernel(stack, mean, var, with_var):
    """Per pixel over the first axis: the mean, and (when ``with_var``) the unbiased variance of
    the mean, float64 inside, as numpy's ``mean`` and ``var(ddof=1)`` compute them: a sum, then
    the sum of squared deviations from that mean, each divided at the end."""
    f, h, w = stack.shape
    acc = np.empty(w, np.float64)
    mu = np.empty(w, np.float64)
    for r in range(h):
        _row_sum(stack, r, acc)
        for c in range(w):
            mu[c] = acc[c] / f
            mean[r, c] = np.float32(mu[c])
        if with_var:
            for c in range(w):
                acc[c] = 0.0
            for i in range(f):
                row = stack[i, r]
                for c in range(w):
                    d = np.float64(row[c]) - mu[c]
                    acc[c] += d * d
            for c in range(w):
                var[r, c] = np.float32(acc[c] / (f - 1) / f)


def mean_var_into(stack: np.ndarray, *, mean: np.ndarray, var: np.ndarray | None) -> None:
    """Fill ``mean`` (H, W) float32 with the per-pixel mean of ``stack`` (F, H, W, any real
    dtype) and ``var`` (or skip it: None) with the variance of that mean: the arithmetic of
    :func:`fusion.polarization.mean_frames`, which checks the arguments. One pass a row, with
    the interpreter lock released: a capture's averages run beside a live display."""
    with_var = var is not None
    _mean_var_kernel(stack, mean, mean if var is None else var, with_var)
