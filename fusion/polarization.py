"""Stokes vector, degree and angle of linear polarization from polarizer exposures.

Model
-----
A polarization-insensitive sensor behind a linear polarizer whose transmission axis is at θ
sees (``../shared/specs/physics.md`` §2.2)::

    I(θ) = ½·(T1 + T2)·S0 + ½·(T1 − T2)·(S1·cos 2θ + S2·sin 2θ)

with T1, T2 the principal transmittances (along and across the axis); the extinction ratio is
ER = T1/T2 and an ideal polarizer has T1 = 1, T2 = 0, which gives the usual
S0 = (I0 + I45 + I90 + I135)/2, S1 = I0 − I90, S2 = I45 − I135.

N ≥ 3 exposures at known, arbitrary angles θᵢ (the angles the controller reports it reached, not
the nominal ones; angles may repeat) give the linear system ``I = A·S`` with rows
``Aᵢ = [½(T1+T2), ½(T1−T2)·cos 2θᵢ, ½(T1−T2)·sin 2θᵢ]``. It is solved per pixel in the least-squares
sense with the pseudo-inverse ``A⁺`` (3 × N), computed once, so the whole image is one
(3, N) × (N, H·W) product.

From the Stokes vector::

    DoP = √(S1² + S2²) / S0    in [0, 1]
    AoP = ½·atan2(S2, S1)      in [0°, 180°)

Angles (θ and AoP) are measured in the image plane from +u (the image's horizontal axis, to the
right) toward −v (up on the displayed image), i.e. counter-clockwise as displayed
(physics.md §0). A pixel that cannot be measured — saturated in any exposure, or S0 at or below a
floor — is NaN in DoP and AoP; every other pixel is finite and in range.

Noise
-----
Repeated frames per angle are averaged (:func:`mean_frames`), which also gives the per-pixel
variance of the mean. :func:`stokes_variance` propagates it through ``A⁺``; at low light the
measured DoP is biased upward (the polarized intensity √(S1² + S2²) is Rice-distributed,
physics.md §2.8), and :func:`debias_dop` removes that bias with the modified asymptotic estimator
of Plazas, Montier & Boulanger (2014). :func:`filter_stokes` smooths the Stokes planes with the
paper's Gaussian filter or with an edge-preserving guided filter steered by S0; after the Gaussian,
:func:`filter_variance` gives the smoothed planes' variance for the bias correction.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence
from typing import Literal

import numpy as np

log = logging.getLogger(__name__)

FILTERS = ("none", "gaussian", "guided")
FilterName = Literal["none", "gaussian", "guided"]


def analyzer_matrix(
    angles_deg: Sequence[float] | np.ndarray,
    *,
    extinction_ratio: float | None = None,
    transmission: float = 1.0,
) -> np.ndarray:
    """The (N, 3) matrix ``A`` that maps a Stokes vector to the N analyzer intensities.

    Parameters
    ----------
    angles_deg : sequence of N floats, degrees
        Polarizer transmission-axis angles, image convention (+u toward −v).
    extinction_ratio : float > 1, optional
        ER = T1/T2 of the polarizer; None means ideal (T2 = 0).
    transmission : float in (0, 1]
        T1, the transmittance for light polarized along the axis.

    Returns
    -------
    ndarray of shape (N, 3), float64
    """
    theta = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    if theta.ndim != 1 or not np.all(np.isfinite(theta)):
        raise ValueError(f"angles_deg must be a 1-D sequence of finite angles, got {angles_deg!r}")
    if extinction_ratio is not None and not extinction_ratio > 1.0:
        raise ValueError(f"extinction_ratio must be > 1 (T1/T2), got {extinction_ratio!r}")
    if not 0.0 < transmission <= 1.0:
        raise ValueError(f"transmission must be in (0, 1], got {transmission!r}")
    t1 = transmission
    t2 = 0.0 if extinction_ratio is None else t1 / extinction_ratio
    return np.column_stack(
        [
            np.full_like(theta, 0.5 * (t1 + t2)),
            0.5 * (t1 - t2) * np.cos(2.0 * theta),
            0.5 * (t1 - t2) * np.sin(2.0 * theta),
        ]
    )


def stokes_solver(
    angles_deg: Sequence[float] | np.ndarray,
    *,
    extinction_ratio: float | None = None,
    transmission: float = 1.0,
) -> np.ndarray:
    """The (3, N) pseudo-inverse ``A⁺`` that turns N analyzer intensities into (S0, S1, S2).

    Raises ``ValueError`` when the angles do not determine the Stokes vector (fewer than three
    distinct angles modulo 180°).
    """
    a = analyzer_matrix(angles_deg, extinction_ratio=extinction_ratio, transmission=transmission)
    if a.shape[0] < 3:
        raise ValueError(f"angles_deg: need at least 3 exposures, got {a.shape[0]}")
    sv = np.linalg.svd(a, compute_uv=False)
    if sv[-1] < 1e-6 * sv[0]:
        raise ValueError(
            f"angles_deg {[round(float(a), 3) for a in np.ravel(angles_deg)]} do not determine "
            "the Stokes vector: need at least 3 distinct angles modulo 180°"
        )
    return np.linalg.pinv(a)


def _as_stack(images: Sequence[np.ndarray] | np.ndarray, name: str = "images") -> np.ndarray:
    """An (N, H, W) array from a sequence of equal 2-D arrays, with messages naming the culprit."""
    if isinstance(images, np.ndarray):
        if images.ndim != 3:
            raise ValueError(f"{name} must be (N, H, W) or a sequence of 2-D arrays, got shape "
                             f"{images.shape}")
        return images
    arrays = [np.asarray(im) for im in images]
    if not arrays:
        raise ValueError(f"{name} is empty")
    first = arrays[0]
    for i, im in enumerate(arrays):
        if im.ndim != 2:
            raise ValueError(f"{name}[{i}] must be 2-D (H, W), got shape {im.shape}")
        if im.shape != first.shape:
            raise ValueError(f"{name}[{i}] has shape {im.shape}, {name}[0] has {first.shape}")
        if im.dtype != first.dtype:
            raise ValueError(f"{name}[{i}] has dtype {im.dtype}, {name}[0] has {first.dtype}")
    return np.stack(arrays)


def stokes(
    images: Sequence[np.ndarray] | np.ndarray,
    angles_deg: Sequence[float] | np.ndarray,
    *,
    extinction_ratio: float | None = None,
    transmission: float = 1.0,
    saturation: float | None = None,
) -> np.ndarray:
    """Least-squares Stokes vector per pixel from exposures at known polarizer angles.

    Parameters
    ----------
    images : sequence of N arrays of shape (H, W), or ndarray of shape (N, H, W)
        Analyzer intensities, any real dtype (all the same), e.g. DN. N ≥ 3.
    angles_deg : sequence of N floats, degrees
        The angle each image was taken at (as reached; may repeat), image convention.
    extinction_ratio : float > 1, optional
        Polarizer T1/T2; None means ideal.
    transmission : float in (0, 1]
        Polarizer T1. With the ideal defaults S0 is the incident intensity in the images' units.
    saturation : float, optional
        Pixels at or above this value in any image are NaN in all three planes. Default: the
        dtype's maximum for integer input, no saturation for float input.

    Returns
    -------
    ndarray of shape (3, H, W), float32
        S0, S1, S2 in the images' units.
    """
    stack, pinv, saturation = _stokes_inputs(images, angles_deg, extinction_ratio, transmission,
                                             saturation)
    # One compiled pass (fusion.fastmath): a float32 BLAS product with N = 3 or 4 is memory
    # bound and took 2.4 ms for a PAL frame set, and the saturation mask another pass.
    from fusion import fastmath  # numba's import (~0.5 s) only where Stokes are computed

    s = np.empty((3, *stack.shape[1:]), np.float32)
    fastmath.stokes_into(stack, pinv, saturation=saturation, out=s)
    return s


def _stokes_inputs(images: Sequence[np.ndarray] | np.ndarray,
                   angles_deg: Sequence[float] | np.ndarray, extinction_ratio: float | None,
                   transmission: float, saturation: float | None,
                   ) -> tuple[np.ndarray, np.ndarray, float | None]:
    """:func:`stokes`'s arguments checked: the (N, H, W) stack, the float32 solver, and the
    saturation level with its dtype default."""
    stack = _as_stack(images)
    n = stack.shape[0]
    if len(angles_deg) != n:
        raise ValueError(f"angles_deg has {len(angles_deg)} angles for {n} images")
    pinv = _solver_f32(angles_deg, extinction_ratio, transmission)
    if saturation is None and np.issubdtype(stack.dtype, np.integer):
        saturation = float(np.iinfo(stack.dtype).max)
    return stack, pinv, saturation


def _solver_f32(angles_deg: Sequence[float] | np.ndarray, extinction_ratio: float | None,
                transmission: float) -> np.ndarray:
    """:func:`stokes_solver` as float32, remembered per set of angles: its two SVDs cost 0.15 ms,
    a tenth of a PAL frame set's Stokes, and a session solves the same angles frame after
    frame."""
    angles = np.asarray(angles_deg, dtype=np.float64)
    if angles.ndim != 1:  # not a key; stokes_solver refuses it, naming the angles
        return stokes_solver(angles_deg, extinction_ratio=extinction_ratio,
                             transmission=transmission).astype(np.float32)
    return _cached_solver_f32(tuple(angles.tolist()), extinction_ratio, transmission)


@functools.lru_cache(maxsize=64)
def _cached_solver_f32(angles_deg: tuple[float, ...], extinction_ratio: float | None,
                       transmission: float) -> np.ndarray:
    pinv = stokes_solver(angles_deg, extinction_ratio=extinction_ratio,
                         transmission=transmission).astype(np.float32)
    pinv.flags.writeable = False  # shared between calls
    return pinv


def dop_aop(stokes: np.ndarray, *, s0_floor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Degree and angle of linear polarization from a Stokes image.

    Parameters
    ----------
    stokes : ndarray of shape (3, H, W)
        S0, S1, S2 as from :func:`stokes`.
    s0_floor : float ≥ 0
        Pixels with S0 at or below this (same units as S0) are NaN: their DoP is undefined.

    Returns
    -------
    dop : ndarray of shape (H, W), float32, in [0, 1]
        Clipped at 1 (noise can push √(S1² + S2²) past S0). NaN where unmeasurable.
    aop_deg : ndarray of shape (H, W), float32, degrees in [0, 180)
        ½·atan2(S2, S1), from +u toward −v. NaN where unmeasurable.
    """
    s = np.asarray(stokes)
    if s.ndim != 3 or s.shape[0] != 3:
        raise ValueError(f"stokes must have shape (3, H, W), got {s.shape}")
    _check_s0_floor(s0_floor)
    from fusion import fastmath

    s = np.ascontiguousarray(s, dtype=np.float32)
    dop = np.empty(s.shape[1:], np.float32)
    aop = np.empty(s.shape[1:], np.float32)
    # One compiled pass: as whole-array numpy operations this was ~30 passes over the image,
    # with numpy's float32 arctangent scalar without AVX-512 (fusion.fastmath).
    fastmath.dop_aop_into(s[0].reshape(-1), s[1].reshape(-1), s[2].reshape(-1),
                          s0_floor=float(s0_floor), dop=dop.reshape(-1), aop_deg=aop.reshape(-1))
    return dop, aop


def _check_s0_floor(s0_floor: float) -> None:
    if not s0_floor >= 0:
        # Below 0 a pixel with S0 ≤ 0 would get a negative or infinite DoP.
        raise ValueError(f"s0_floor must be >= 0, got {s0_floor!r}")


def stokes_dop_aop(
    images: Sequence[np.ndarray] | np.ndarray,
    angles_deg: Sequence[float] | np.ndarray,
    *,
    extinction_ratio: float | None = None,
    transmission: float = 1.0,
    saturation: float | None = None,
    s0_floor: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`stokes`, then :func:`dop_aop` of it, in one pass over memory.

    The arrays are those of the two calls, element for element; each row's Stokes planes are read
    back from the core's cache rather than from memory (a PAL frame set's three planes are 5 MB,
    past this machine kind's L2), which is most of the second call's time. Use the two calls
    where the Stokes image is filtered in between.

    Parameters
    ----------
    images, angles_deg, extinction_ratio, transmission, saturation : as for :func:`stokes`.
    s0_floor : as for :func:`dop_aop`.

    Returns
    -------
    stokes : ndarray (3, H, W), float32
    dop : ndarray (H, W), float32
    aop_deg : ndarray (H, W), float32
    """
    stack, pinv, saturation = _stokes_inputs(images, angles_deg, extinction_ratio, transmission,
                                             saturation)
    _check_s0_floor(s0_floor)
    from fusion import fastmath

    h, w = stack.shape[1:]
    s = np.empty((3, h, w), np.float32)
    dop = np.empty((h, w), np.float32)
    aop = np.empty((h, w), np.float32)
    fastmath.stokes_dop_aop_into(stack, pinv, saturation=saturation, s0_floor=float(s0_floor),
                                 out=s, dop=dop, aop_deg=aop)
    return s, dop, aop


def mean_frames(frames: Sequence[np.ndarray] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Average repeated frames taken at one polarizer angle, with the variance of the mean.

    Parameters
    ----------
    frames : sequence of F ≥ 2 arrays (H, W) or ndarray (F, H, W)
        Repeated exposures of a static scene at one angle.

    Returns
    -------
    mean : ndarray (H, W), float32
    var_of_mean : ndarray (H, W), float32
        Unbiased per-pixel sample variance divided by F (units²).
    """
    stack = _as_stack(frames, "frames")
    f = stack.shape[0]
    if f < 2:
        raise ValueError(f"frames: need at least 2 repeated frames to estimate noise, got {f}")
    return _mean_var(stack, with_var=True)


def frame_mean(frames: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    """The per-pixel average of F ≥ 1 frames (H, W), float32: :func:`mean_frames`'s mean, to the
    bit, without its variance."""
    stack = _as_stack(frames, "frames")
    return _mean_var(stack, with_var=False)[0]


def _mean_var(stack: np.ndarray, *, with_var: bool) -> tuple[np.ndarray, np.ndarray]:
    # One compiled pass a row (fusion.fastmath), float64 inside as numpy's mean and var(ddof=1)
    # are, so the same values; as numpy calls these took 0.3-0.6 s of a capture's end for 8
    # frames an angle and held the interpreter lock between their passes.
    from fusion import fastmath

    if not np.issubdtype(stack.dtype, np.number) or np.issubdtype(stack.dtype, np.complexfloating):
        raise ValueError(f"frames must be real numbers, got dtype {stack.dtype}")
    stack = np.ascontiguousarray(stack)
    mean = np.empty(stack.shape[1:], np.float32)
    var = np.empty(stack.shape[1:], np.float32) if with_var else None
    fastmath.mean_var_into(stack, mean=mean, var=var)
    return mean, (mean if var is None else var)


def stokes_variance(
    image_variance: Sequence[np.ndarray] | np.ndarray,
    angles_deg: Sequence[float] | np.ndarray,
    *,
    extinction_ratio: float | None = None,
    transmission: float = 1.0,
) -> np.ndarray:
    """Per-pixel variance of (S0, S1, S2) from independent per-image variances.

    ``var(S_k) = Σᵢ (A⁺)ₖᵢ² · var(Iᵢ)`` for independent exposures.

    Parameters
    ----------
    image_variance : N arrays (H, W) or ndarray (N, H, W)
        Variance of each image given to :func:`stokes` (e.g. ``var_of_mean`` from
        :func:`mean_frames`), units².
    angles_deg : as for :func:`stokes`.

    Returns
    -------
    ndarray of shape (3, H, W), float32, units².
    """
    var = _as_stack(image_variance, "image_variance")
    n, h, w = var.shape
    if len(angles_deg) != n:
        raise ValueError(f"angles_deg has {len(angles_deg)} angles for {n} variance images")
    pinv = stokes_solver(angles_deg, extinction_ratio=extinction_ratio, transmission=transmission)
    out = (pinv**2).astype(np.float32) @ var.reshape(n, h * w).astype(np.float32, copy=False)
    return out.reshape(3, h, w)


def debias_dop(stokes: np.ndarray, stokes_var: np.ndarray, *, s0_floor: float = 0.0) -> np.ndarray:
    """DoP with the low-light (Rice) bias removed.

    The measured polarized fraction p̂ = √(S1² + S2²)/S0 of a pixel with true p and per-component
    noise σ = √((var S1 + var S2)/2)/S0 is Rice-distributed and biased upward (for p = 0 its
    median is 1.177·σ, physics.md §2.8). The modified asymptotic estimator (Plazas, Montier &
    Boulanger, A&A 570, A2, 2014)::

        p_MAS = p̂ − σ²·(1 − exp(−p̂²/σ²)) / (2·p̂)

    is continuous and never negative. Its mean is nearly unbiased for p/σ ≳ 2 (at p/σ = 2 a
    fifth of the raw bias is left, at 3 about 1 %), but at p/σ = 1 half of it remains; at p = 0
    it leaves a small positive residue (median 0.86·σ) instead of 1.18·σ.

    Parameters
    ----------
    stokes : ndarray (3, H, W)
    stokes_var : ndarray (3, H, W)
        Variance of each Stokes plane (:func:`stokes_variance`).
    s0_floor : as for :func:`dop_aop`.

    Returns
    -------
    ndarray (H, W), float32 in [0, 1], NaN where unmeasurable.
    """
    if np.shape(stokes_var) != np.shape(stokes):
        raise ValueError(
            f"stokes_var has shape {np.shape(stokes_var)}, stokes has {np.shape(stokes)}"
        )
    dop, _ = dop_aop(stokes, s0_floor=s0_floor)
    s0 = np.asarray(stokes, dtype=np.float32)[0]
    var = np.asarray(stokes_var, dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma2 = 0.5 * (var[1] + var[2]) / (s0 * s0)
        ratio = np.where(sigma2 > 0, dop * dop / sigma2, np.inf)
        corr = sigma2 * (-np.expm1(-ratio)) / (2.0 * dop)
    corr = np.where(dop > 0, corr, 0.0)
    out = np.clip(dop - corr, 0.0, 1.0).astype(np.float32)
    out[np.isnan(dop)] = np.nan
    return out


def filter_stokes(
    stokes: np.ndarray,
    *,
    method: FilterName = "gaussian",
    sigma_px: float = 1.5,
    radius_px: int = 4,
    eps: float = 1e-2,
) -> np.ndarray:
    """Smooth the Stokes planes, leaving NaN pixels NaN and ignoring them in their neighbours.

    Parameters
    ----------
    stokes : ndarray (3, H, W)
    method : {"none", "gaussian", "guided"}
        ``gaussian``: the paper's filter, a Gaussian of ``sigma_px`` on each plane.
        ``guided``: He, Sun & Tang's guided filter (a local linear model of each plane in S0 over
        a (2·radius_px + 1)² window), which keeps edges that S0 shows; ``eps`` is its
        regulariser relative to the variance of S0 over the image.
    sigma_px : float > 0, pixels (gaussian)
    radius_px : int ≥ 1, pixels (guided)
    eps : float > 0 (guided)

    Returns
    -------
    ndarray (3, H, W), float32
    """
    import cv2

    s = np.asarray(stokes, dtype=np.float32)
    if s.ndim != 3 or s.shape[0] != 3:
        raise ValueError(f"stokes must have shape (3, H, W), got {s.shape}")
    if method not in FILTERS:
        raise ValueError(f"method must be one of {FILTERS}, got {method!r}")
    if method == "none":
        return s.copy()
    bad = np.isnan(s).any(axis=0)
    valid: np.ndarray = np.asarray(~bad, dtype=np.float32)
    filled = np.where(bad, np.float32(0.0), s)

    if method == "gaussian":
        kernel = _gaussian_kernel(sigma_px, s.shape[1:])

        def smooth(x: np.ndarray) -> np.ndarray:
            return _separable(x, kernel)
    else:
        if int(radius_px) < 1:
            raise ValueError(f"radius_px must be >= 1, got {radius_px!r}")
        _check_window("radius_px", radius_px, int(radius_px), s.shape[1:])
        if not eps > 0:
            raise ValueError(f"eps must be > 0, got {eps!r}")
        k = 2 * int(radius_px) + 1

        def smooth(x: np.ndarray) -> np.ndarray:
            return cv2.boxFilter(x, -1, (k, k), normalize=True, borderType=cv2.BORDER_REFLECT)

    # Normalised convolution: average only over measured neighbours.
    with np.errstate(divide="ignore", invalid="ignore"):
        weight = smooth(valid)

        def mean(x: np.ndarray) -> np.ndarray:
            return np.asarray(smooth(np.asarray(x * valid)) / weight)

        if method == "gaussian":
            out = np.stack([mean(filled[i]) for i in range(3)])
        else:
            guide = filled[0]
            m_g = mean(guide)
            var_g = mean(guide * guide) - m_g * m_g
            scale = float(np.var(guide[~bad])) if (~bad).any() else 1.0
            reg = np.float32(eps * max(scale, 1e-12))
            out = np.empty_like(filled)
            for i in range(3):
                m_p = mean(filled[i])
                cov = mean(guide * filled[i]) - m_g * m_p
                a = cov / (var_g + reg)
                b = m_p - a * m_g
                out[i] = mean(a) * guide + mean(b)
    out[:, bad] = np.nan
    return out.astype(np.float32, copy=False)


def _check_window(name: str, value: float, radius: int, shape: tuple[int, ...]) -> None:
    """Refuse a filter window whose radius exceeds half the image's shorter side.

    Beyond that the window sees the whole image from every pixel (the smoothing is a constant),
    while its cost grows with the radius without bound (a huge one exhausts time or memory).
    """
    limit = min(shape) // 2
    if radius > limit:
        raise ValueError(f"{name} {value:g} gives a window radius of {radius} px; at most "
                         f"{limit} px (half the shorter side of the {shape[1]}x{shape[0]} image)")


def _gaussian_kernel(sigma_px: float, shape: tuple[int, ...]) -> np.ndarray:
    """The 1-D unit-sum Gaussian (radius ⌈4σ⌉) that ``filter_stokes`` uses, float64, refused
    when it would not fit an image of ``shape`` (H, W) (:func:`_check_window`)."""
    import cv2

    if not sigma_px > 0:
        raise ValueError(f"sigma_px must be > 0, got {sigma_px!r}")
    if not np.isfinite(sigma_px):
        raise ValueError(f"sigma_px must be finite, got {sigma_px!r}")
    radius = int(np.ceil(4.0 * sigma_px))
    _check_window("sigma_px", sigma_px, radius, shape)
    return np.asarray(cv2.getGaussianKernel(2 * radius + 1, sigma_px, cv2.CV_64F)).ravel()


def _separable(x: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    import cv2

    return np.asarray(cv2.sepFilter2D(np.asarray(x, dtype=np.float32), -1, kernel, kernel,
                                      borderType=cv2.BORDER_REFLECT))


def filter_variance(
    stokes_var: np.ndarray,
    stokes: np.ndarray,
    *,
    method: FilterName = "gaussian",
    sigma_px: float = 1.5,
) -> np.ndarray:
    """Variance of the Stokes planes after :func:`filter_stokes`, for :func:`debias_dop`.

    Smoothing averages the noise down (a Gaussian of σ px keeps 1/(4π·σ²) of white noise's
    variance), so the bias correction of filtered Stokes must use the filtered variance: the
    unfiltered one over-corrects and pushes DoP below the truth. For the normalised Gaussian
    ``out = G(x·m)/G(m)`` (m: measured pixels) this is ``G²(var·m)/G(m)²`` with G² the squared
    kernel, exact for independent pixels away from the border; within 4σ of it the reflected
    pixels count twice and the variance there is underestimated by up to a factor 2.

    Parameters
    ----------
    stokes_var : ndarray (3, H, W), units² — variance of the unfiltered planes
        (:func:`stokes_variance`).
    stokes : ndarray (3, H, W) — the unfiltered Stokes image; its NaN pixels are left out, as
        :func:`filter_stokes` leaves them out.
    method : {"none", "gaussian"}
        The guided filter is not linear in the data (its gain follows the local contrast of
        S0), so its output variance has no closed form and it is refused.
    sigma_px : float > 0, pixels — as given to :func:`filter_stokes`.

    Returns
    -------
    ndarray (3, H, W), float32, units²; NaN where ``stokes`` is NaN.
    """
    var = np.asarray(stokes_var, dtype=np.float32)
    if var.ndim != 3 or var.shape[0] != 3 or np.shape(stokes) != var.shape:
        raise ValueError(f"stokes_var has shape {var.shape}, stokes has {np.shape(stokes)}; "
                         "both must be (3, H, W)")
    if method not in ("none", "gaussian"):
        raise ValueError(f"method: the variance after the {method!r} filter is not known; "
                         "bias correction needs method 'none' or 'gaussian'")
    bad = np.isnan(stokes).any(axis=0)
    if method == "none":
        out = var.copy()
    else:
        kernel = _gaussian_kernel(sigma_px, var.shape[1:])
        valid = np.asarray(~bad, dtype=np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            weight = _separable(valid, kernel)
            out = np.stack([_separable(np.where(bad, 0.0, var[i]) * valid, kernel**2)
                            for i in range(3)]) / (weight * weight)
    out[:, bad] = np.nan
    return out.astype(np.float32, copy=False)
