"""2D–3D correspondences (pixel ↔ LiDAR point).

Pixels in OpenCV's convention ((0, 0) = centre of the top-left pixel), metres in the LiDAR frame,
the pixel's standard deviation in pixels, DoP in [0, 1], AoP in degrees and the LiDAR's
reflectivity byte (0–255). The PAIRS.csv file they are read from is the command line's
(:mod:`app.io_calib`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Pairs:
    """N correspondences.

    uv_px : ndarray (N, 2), float64, pixels.
    xyz_m : ndarray (N, 3), float64, metres, LiDAR frame.
    sigma_px : ndarray (N,) or None — per-pair pixel standard deviation (None: 1 px each).
    dop : ndarray (N,) or None — degree of linear polarization at the pixel, [0, 1].
    aop_deg : ndarray (N,) or None — angle of polarization at the pixel, degrees.
    intensity : ndarray (N,) or None — LiDAR reflectivity byte, 0–255.
    source : where the pairs came from, for messages.
    """

    uv_px: np.ndarray
    xyz_m: np.ndarray
    sigma_px: np.ndarray | None = None
    dop: np.ndarray | None = None
    aop_deg: np.ndarray | None = None
    intensity: np.ndarray | None = None
    source: str = "pairs"

    def __post_init__(self) -> None:
        uv = np.asarray(self.uv_px, dtype=np.float64)
        xyz = np.asarray(self.xyz_m, dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"{self.source}: uv_px must be (N, 2), got {uv.shape}")
        if xyz.shape != (uv.shape[0], 3):
            raise ValueError(f"{self.source}: xyz_m must be ({uv.shape[0]}, 3), got {xyz.shape}")
        object.__setattr__(self, "uv_px", uv)
        object.__setattr__(self, "xyz_m", xyz)
        for name in ("sigma_px", "dop", "aop_deg", "intensity"):
            value = getattr(self, name)
            if value is not None:
                arr = np.asarray(value, dtype=np.float64).ravel()
                if arr.shape != (uv.shape[0],):
                    raise ValueError(
                        f"{self.source}: {name} has {arr.size} values for {uv.shape[0]} pairs"
                    )
                object.__setattr__(self, name, arr)
        for name, arr in self._columns().items():
            bad = np.flatnonzero(~np.isfinite(arr).all(axis=1) if arr.ndim == 2
                                 else ~np.isfinite(arr))
            if bad.size:
                raise ValueError(f"{self.source}: row {bad[0]}: non-finite {name}")
        if self.sigma_px is not None and np.any(self.sigma_px <= 0):
            bad_row = int(np.flatnonzero(self.sigma_px <= 0)[0])
            raise ValueError(f"{self.source}: row {bad_row}: sigma_px must be > 0")

    def _columns(self) -> dict[str, np.ndarray]:
        cols = {"uv_px": self.uv_px, "xyz_m": self.xyz_m}
        for name in ("sigma_px", "dop", "aop_deg", "intensity"):
            value = getattr(self, name)
            if value is not None:
                cols[name] = value
        return cols

    def __len__(self) -> int:
        return int(self.uv_px.shape[0])

    @property
    def sigma(self) -> np.ndarray:
        """Per-pair pixel σ, 1 px where none was given, shape (N,)."""
        return np.ones(len(self)) if self.sigma_px is None else self.sigma_px

    @property
    def has_polarization(self) -> bool:
        return self.dop is not None and self.aop_deg is not None and self.intensity is not None

    def subset(self, index: np.ndarray) -> Pairs:
        """The pairs at ``index`` (integer or boolean array)."""

        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[index]

        return Pairs(
            self.uv_px[index],
            self.xyz_m[index],
            pick(self.sigma_px),
            pick(self.dop),
            pick(self.aop_deg),
            pick(self.intensity),
            self.source,
        )
