"""The calibration record: what a solved LiDAR → camera calibration is, and how it maps points.

x_cam = R·x_lidar + t (metres), then the pinhole with OpenCV's distortion (:mod:`fusion.camera`).
For ``paper-polar`` each LiDAR point is first moved along its ray by the range correction δr, a
linear function of the DoP, AoP and LiDAR intensity seen at it (:class:`RangeCorrection`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusion.camera import Camera, project

METHODS = ("dlt", "wls", "pnp-lm", "paper-polar")
DEFAULT_METHOD = "pnp-lm"


def range_features(
    dop: np.ndarray | None, aop_deg: np.ndarray | None, intensity: np.ndarray | None, *,
    source: str = "points",
) -> np.ndarray:
    """[1, DoP, AoP/180, I/255] per point, shape (N, 4), float64.

    Parameters
    ----------
    dop : ndarray (N,), [0, 1]. aop_deg : ndarray (N,), degrees. intensity : ndarray (N,), 0–255.
    source : where the points came from, for the message when a feature is missing.
    """
    if dop is None or aop_deg is None or intensity is None:
        raise ValueError(f"{source}: method paper-polar needs the columns dop, aop and intensity")
    dop = np.asarray(dop, dtype=np.float64)
    aop = np.asarray(aop_deg, dtype=np.float64)
    inten = np.asarray(intensity, dtype=np.float64)
    return np.column_stack([np.ones(len(dop)), dop, (aop % 180.0) / 180.0, inten / 255.0])


@dataclass(frozen=True)
class PointFeatures:
    """What the camera sees at each LiDAR point, for the paper-polar range correction.

    dop : ndarray (N,), [0, 1]. aop_deg : ndarray (N,), degrees. intensity : ndarray (N,), the
    LiDAR's reflectivity byte, 0–255.
    """

    dop: np.ndarray
    aop_deg: np.ndarray
    intensity: np.ndarray

    def matrix(self) -> np.ndarray:
        """:func:`range_features`, (N, 4)."""
        return range_features(self.dop, self.aop_deg, self.intensity)


@dataclass(frozen=True)
class RangeCorrection:
    """δr = offset_m + per_dop_m·DoP + per_aop_m·AoP/180° + per_intensity_m·I/255 (metres)."""

    offset_m: float
    per_dop_m: float
    per_aop_m: float
    per_intensity_m: float

    @property
    def coefficients(self) -> np.ndarray:
        return np.array([self.offset_m, self.per_dop_m, self.per_aop_m, self.per_intensity_m])

    def delta_m(self, features: np.ndarray) -> np.ndarray:
        """δr per point, metres, shape (N,), from :func:`range_features` (N, 4)."""
        return np.asarray(features) @ self.coefficients


def to_cam(
    r: np.ndarray, t: np.ndarray, xyz_m: np.ndarray, rc: RangeCorrection | None,
    features: np.ndarray | None = None,
) -> np.ndarray:
    """x_cam (N, 3), metres, of LiDAR points (N, 3), range-corrected along each ray when ``rc``."""
    xyz = np.asarray(xyz_m, dtype=np.float64)
    if rc is not None:
        if features is None:
            raise ValueError("xyz_m: a paper-polar calibration needs each point's dop, aop_deg "
                             "and intensity")
        rng_m = np.linalg.norm(xyz, axis=1, keepdims=True)
        xyz = xyz + xyz / np.where(rng_m > 0, rng_m, 1.0) * rc.delta_m(features)[:, None]
    return xyz @ np.asarray(r).T + np.ravel(t)


@dataclass(frozen=True)
class Calibration:
    """A LiDAR → camera calibration and how well it fits its pairs.

    K : ndarray (3, 3), pixels. dist : ndarray (5,), (k1, k2, p1, p2, k3).
    R : ndarray (3, 3); t : ndarray (3,), metres — x_cam = R·x_lidar + t.
    M : ndarray (3, 4) = K·[R | t], third row's first three entries of unit norm.
    method : one of :data:`METHODS` (or what a document read back says).
    residuals_px : ndarray (N,), Euclidean reprojection error of every input pair, pixels
        (empty for a calibration read from a document without them).
    inliers : ndarray (N,), bool — pairs the final fit used (empty likewise).
    K_given : the intrinsics were supplied (not estimated).
    range_correction : paper-polar only.
    M_polar : ndarray (3, 7), paper-polar only.
    ransac_threshold_px : ndarray (N,) or None — per-pair inlier threshold, robust methods.
    size : (width, height) of the image in pixels, or None when unknown.
    """

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    M: np.ndarray
    method: str
    residuals_px: np.ndarray
    inliers: np.ndarray
    K_given: bool = False
    range_correction: RangeCorrection | None = None
    M_polar: np.ndarray | None = None
    ransac_threshold_px: np.ndarray | None = field(default=None, repr=False)
    size: tuple[int, int] | None = None

    @property
    def camera(self) -> Camera:
        return Camera(K=self.K, dist=self.dist, size=self.size)

    def to_camera_frame(
        self, xyz_lidar_m: np.ndarray, features: PointFeatures | None = None
    ) -> np.ndarray:
        """x_cam (N, 3), metres, of LiDAR points (N, 3, metres).

        ``features`` (each point's DoP, AoP, intensity) are needed, and used, only by a
        paper-polar calibration's range correction.
        """
        feats = None
        if self.range_correction is not None:
            if features is None:
                raise ValueError("xyz_lidar_m: a paper-polar calibration needs each point's "
                                 "features (dop, aop_deg, intensity)")
            feats = features.matrix()
        return to_cam(self.R, self.t, xyz_lidar_m, self.range_correction, feats)

    def project(self, xyz_lidar_m: np.ndarray, features: PointFeatures | None = None) -> np.ndarray:
        """Pixels (N, 2) where LiDAR points (N, 3, metres) land; NaN behind the camera.

        ``features`` as for :meth:`to_camera_frame`.
        """
        return project(self.to_camera_frame(xyz_lidar_m, features), self.camera)
