"""What the live views draw, computed off the GUI thread: frame averages, a low-light contrast
stretch, and the LiDAR's frame as a panorama. Pure numpy, no Qt.

At 10⁻³ lx the camera's 8-bit frames sit a few DN above the black level with shot noise of the
same size, so a fixed 0–255 display is black. :func:`stretch_u8` maps a low and a high percentile
of the (averaged) frame to 0 and 255 with a gamma below 1, which lifts the shadows where the
scene is; averaging N frames divides the noise by √N before the stretch amplifies it.
"""

from __future__ import annotations

import math

import numpy as np


class FrameAverager:
    """Running mean of the last ``n`` frames: one add and one subtract per frame.

    Parameters
    ----------
    n : frames averaged, 1..256.
    """

    MAX_N = 256

    def __init__(self, n: int = 1) -> None:
        self._frames: list[np.ndarray] = []
        self._sum: np.ndarray | None = None
        self.n = 1
        self.set_n(n)

    def set_n(self, n: int) -> None:
        if not 1 <= int(n) <= self.MAX_N:
            raise ValueError(f"n: {n!r} frames; must be 1..{self.MAX_N}")
        self.n = int(n)
        while len(self._frames) > self.n:
            old = self._frames.pop(0)
            assert self._sum is not None
            self._sum -= old

    def push(self, image: np.ndarray) -> np.ndarray:
        """Add one frame ((H, W) uint8); returns the mean of the last n, (H, W) float32, DN.

        A frame of another shape restarts the average.
        """
        if self._sum is None or self._sum.shape != image.shape:
            self._frames.clear()
            self._sum = np.zeros(image.shape, np.float32)
        self._frames.append(image)
        self._sum += image
        if len(self._frames) > self.n:
            self._sum -= self._frames.pop(0)
        return self._sum / np.float32(len(self._frames))

    @property
    def count(self) -> int:
        """Frames in the current mean."""
        return len(self._frames)


def stretch_u8(image: np.ndarray, *, lo_pct: float = 0.5, hi_pct: float = 99.8,
               gamma: float = 0.5, step: int = 4) -> np.ndarray:
    """Map percentiles ``lo_pct``..``hi_pct`` of ``image`` to 0..255 with ``gamma``.

    Parameters
    ----------
    image : ndarray of shape (H, W), any real dtype, DN.
    lo_pct, hi_pct : percentiles (0..100, lo < hi) that become 0 and 255.
    gamma : exponent applied to the normalised value (< 1 lifts the shadows), > 0.
    step : the percentiles are taken on every ``step``-th pixel each way (speed; ≥ 1).

    Returns
    -------
    ndarray of shape (H, W), uint8. A flat image maps to 0.
    """
    if not 0 <= lo_pct < hi_pct <= 100:
        raise ValueError(f"lo_pct, hi_pct: {lo_pct!r}, {hi_pct!r}; need 0 <= lo < hi <= 100")
    if not gamma > 0:
        raise ValueError(f"gamma: {gamma!r}; must be > 0")
    if step < 1:
        raise ValueError(f"step: {step!r}; must be >= 1")
    sample = np.asarray(image[::step, ::step], np.float32)
    lo, hi = np.percentile(sample, [lo_pct, hi_pct])
    if not hi > lo:
        return np.zeros(image.shape, np.uint8)
    x = (np.asarray(image, np.float32) - np.float32(lo)) * np.float32(1.0 / (hi - lo))
    np.clip(x, 0.0, 1.0, out=x)
    if gamma != 1.0:
        np.power(x, np.float32(gamma), out=x)
    return (x * np.float32(255.0) + np.float32(0.5)).astype(np.uint8)


def panorama(azimuth_rad: np.ndarray, elevation_rad: np.ndarray, values: np.ndarray,
             valid: np.ndarray, *, shape: tuple[int, int] = (150, 320),
             extent_deg: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """A frame's slots binned by direction into an image: azimuth across, elevation up.

    Parameters
    ----------
    azimuth_rad, elevation_rad : (N,) float, radians, each slot's direction (the angle table's,
        ``Calibration.angles_rad``), LiDAR frame: azimuth from +Y toward +X, elevation up.
    values : (N,) what to draw (reflectivity, range_m, ...). valid : (N,) bool, slots with a
        return.
    shape : (rows, cols) of the image.
    extent_deg : (az_min, az_max, el_min, el_max) the image covers; None: the slots' own.

    Returns
    -------
    ndarray of shape ``shape``, float32: row 0 is the highest elevation, column 0 the leftmost
    azimuth (as the device sees the scene); NaN where no valid slot falls. Where several fall
    in one pixel the nearest-to-last in packet order wins.
    """
    rows, cols = shape
    if rows < 1 or cols < 1:
        raise ValueError(f"shape: {shape!r}; must be positive")
    az = np.degrees(np.asarray(azimuth_rad, np.float64))
    el = np.degrees(np.asarray(elevation_rad, np.float64))
    if extent_deg is None:
        extent_deg = (float(az.min()), float(az.max()), float(el.min()), float(el.max()))
    az0, az1, el0, el1 = extent_deg
    if not (az1 > az0 and el1 > el0):
        raise ValueError(f"extent_deg: {extent_deg!r}; need min < max on both axes")
    c = np.floor((az - az0) / (az1 - az0) * cols).astype(np.int64)
    r = np.floor((el1 - el) / (el1 - el0) * rows).astype(np.int64)
    keep = np.asarray(valid, bool) & (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
    out = np.full(shape, np.nan, np.float32)
    out[r[keep], c[keep]] = np.asarray(values)[keep]
    return out


def colour_levels(image: np.ndarray) -> tuple[float, float]:
    """(low, high) display levels of an image with NaN holes: its 1st and 99th percentiles."""
    finite = image[np.isfinite(image)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(finite, [1, 99]))
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def fps_of(t_ns: list[int]) -> float:
    """Frames per second from the arrival times of consecutive frames (0 with fewer than 2)."""
    if len(t_ns) < 2 or t_ns[-1] <= t_ns[0]:
        return 0.0
    return (len(t_ns) - 1) / ((t_ns[-1] - t_ns[0]) / 1e9)


def is_finite_number(x: float | None) -> bool:
    return x is not None and math.isfinite(x)
