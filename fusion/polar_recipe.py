"""The polarization recipe the command line, the GUI and the capture path share: raw exposures
at known polarizer angles → Stokes → optional smoothing → DoP and AoP → optional low-light bias
correction of DoP (each step in :mod:`fusion.polarization`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from fusion import mosaic, polarization
from fusion.mosaic import MethodName
from fusion.polarization import FilterName


@dataclass(frozen=True)
class PolarImage:
    """What :func:`analyse` makes of one set of exposures.

    stokes : ndarray (3, H, W), float32 — S0, S1, S2 (smoothed when a filter was asked), DN.
    dop : ndarray (H, W), float32 in [0, 1] — bias-corrected when ``bias_corrected``.
    aop_deg : ndarray (H, W), float32, degrees in [0, 180), from +u toward −v.
    angles_deg : the polarizer angle of each exposure, degrees.
    filter : the smoothing used ("none", "gaussian", "guided").
    bias_corrected : DoP had the low-light (Rice) bias removed (a noise σ was given).
    DoP and AoP are NaN where a pixel is unmeasurable (saturated, or S0 ≤ the floor).
    """

    stokes: np.ndarray
    dop: np.ndarray
    aop_deg: np.ndarray
    angles_deg: tuple[float, ...]
    filter: str
    bias_corrected: bool

    @property
    def measured_fraction(self) -> float:
        """Share of pixels with a finite DoP."""
        return float(np.isfinite(self.dop).mean())

    @property
    def dop_median(self) -> float | None:
        """Median DoP over the measured pixels, None when none is."""
        measured = np.isfinite(self.dop)
        return float(np.median(self.dop[measured])) if measured.any() else None


@dataclass(frozen=True)
class PolarOptions:
    """How :func:`analyse` turns raw exposures into Stokes, DoP and AoP.

    black_level : DN subtracted from every exposure first.
    saturation : raw DN at or above which a pixel is unmeasurable; None: the integer type's
        maximum, no saturation for float input.
    extinction_ratio : polarizer T1/T2 (> 1), None for ideal.
    s0_floor : DoP/AoP are NaN where S0 ≤ this, DN (≥ 0).
    filter, sigma_px, radius_px : smoothing of the Stokes planes
        (:func:`fusion.polarization.filter_stokes`).
    noise_dn : per-exposure noise σ, DN (> 0); when given, DoP is bias-corrected with the
        variance the filter leaves (not with the guided filter, whose variance is unknown).
    """

    black_level: float = 0.0
    saturation: float | None = None
    extinction_ratio: float | None = None
    s0_floor: float = 0.0
    filter: FilterName = "none"
    sigma_px: float = 1.5
    radius_px: int = 4
    noise_dn: float | None = None


def analyse(
    raw: np.ndarray, angles_deg: Sequence[float], options: PolarOptions | None = None
) -> PolarImage:
    """Stokes, DoP and AoP of N raw exposures, as ``polarfuse polar`` computes them.

    Parameters
    ----------
    raw : ndarray (N, H, W), uint8, uint16 or float32, DN as the camera gave them.
    angles_deg : N polarizer angles, degrees (as reached; may repeat).
    options : :class:`PolarOptions` (default: its defaults).

    Raises ``ValueError`` naming the option.
    """
    o = options or PolarOptions()
    black_level, saturation, extinction_ratio = o.black_level, o.saturation, o.extinction_ratio
    s0_floor, filter, sigma_px, radius_px, noise_dn = (o.s0_floor, o.filter, o.sigma_px,
                                                      o.radius_px, o.noise_dn)
    stack = np.asarray(raw)
    if stack.ndim != 3:
        raise ValueError(f"raw must be (N, H, W), got shape {stack.shape}")
    if not s0_floor >= 0:
        raise ValueError(f"s0_floor must be >= 0, got {s0_floor}")
    if noise_dn is not None and not noise_dn > 0:
        raise ValueError(f"noise_dn must be > 0, got {noise_dn}")
    if noise_dn is not None and filter == "guided":
        raise ValueError("noise_dn: bias correction needs filter none or gaussian (the guided "
                         "filter's noise gain follows the image, so no variance is known)")
    if saturation is None and np.issubdtype(stack.dtype, np.integer):
        saturation = float(np.iinfo(stack.dtype).max)
    images = stack.astype(np.float32) - np.float32(black_level)
    level = None if saturation is None else saturation - black_level
    if filter == "none":  # nothing between the Stokes planes and DoP/AoP: one pass over memory
        s, dop, aop = polarization.stokes_dop_aop(images, angles_deg,
                                                  extinction_ratio=extinction_ratio,
                                                  saturation=level, s0_floor=s0_floor)
        raw_s = s
    else:
        raw_s = polarization.stokes(images, angles_deg, extinction_ratio=extinction_ratio,
                                    saturation=level)
        s = polarization.filter_stokes(raw_s, method=filter, sigma_px=sigma_px,
                                       radius_px=radius_px)
        dop, aop = polarization.dop_aop(s, s0_floor=s0_floor)
    if noise_dn is not None:
        var = np.full(images.shape, noise_dn**2, dtype=np.float32)
        svar = polarization.stokes_variance(var, angles_deg, extinction_ratio=extinction_ratio)
        # The smoothed planes carry less noise than the raw ones; correcting them with the raw
        # variance would push DoP below the truth.
        svar = polarization.filter_variance(svar, raw_s, method=filter, sigma_px=sigma_px)
        dop = polarization.debias_dop(s, svar, s0_floor=s0_floor)
    return PolarImage(stokes=s, dop=dop, aop_deg=aop,
                      angles_deg=tuple(float(a) for a in angles_deg), filter=filter,
                      bias_corrected=noise_dn is not None)


def analyse_mosaic(
    raw: np.ndarray, *, demosaic: MethodName = "edge-aware", options: PolarOptions | None = None
) -> PolarImage:
    """:func:`analyse` of one IMX250MZR mosaic, demosaiced (:func:`fusion.mosaic.demosaic`).

    Parameters
    ----------
    raw : ndarray (H, W), uint8, uint16 or float32 — the sensor's raw mosaic, DN.
    demosaic : "bilinear" or "edge-aware".
    options : as for :func:`analyse`; the saturation is judged on the raw samples (default:
        the integer type's maximum), and every pixel a saturated sample reaches through the
        demosaic (:func:`fusion.mosaic.footprint_px`) is unmeasurable.
    """
    o = options or PolarOptions()
    r = np.asarray(raw)
    saturation = o.saturation
    if saturation is None and np.issubdtype(r.dtype, np.integer):
        saturation = float(np.iinfo(r.dtype).max)
    stack = mosaic.demosaic(r, method=demosaic)
    if saturation is not None:
        import cv2

        hot = (r >= saturation).astype(np.uint8)
        if hot.any():
            reach = 2 * mosaic.footprint_px(demosaic) + 1
            spoilt = cv2.dilate(hot, np.ones((reach, reach), np.uint8)).astype(bool)
            # NaN passes through the Stokes solve as unmeasurable, as a saturated pixel does.
            stack[:, spoilt] = np.nan
    return analyse(stack, mosaic.ANGLES_DEG, replace(o, saturation=saturation))
