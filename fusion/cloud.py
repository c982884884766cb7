"""A LiDAR point cloud that keeps the sensor's slot layout, with small verbs that return new clouds.

Every point remembers the slot (fire) it came from, in the LiDAR's packet order, so a cloud is
also a range image: :meth:`Cloud.to_slots` scatters any per-point value back into the sensor's
``n_slots`` layout, and verbs keep the slot of every point they keep.

Accumulation (:func:`accumulate`). K frames of one static scene give, per slot, the valid returns
r_k (k ≤ K). Their robust mean is the mean of the returns within ``clip_sigma`` robust standard
deviations (1.4826·MAD, floored at ``floor_m``) of the slot's median; its standard error is
s/√n over the n returns kept. Gaussian noise on a fixed geometry therefore falls as 1/√K, while
the Laplace tail and the odd mixed-pixel echo of a depth edge are dropped.

Frames and units: LiDAR frame (X right, Y boresight, Z up), metres; ``dirs_lidar`` are unit
vectors of each slot's beam, so a point is ``dirs_lidar[slot] · range_m``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

SOURCE_LIDAR = 0
SOURCE_IMAGE = 1


@dataclass(frozen=True)
class Cloud:
    """N points with their slot of origin.

    xyz_m : (N, 3) float64, metres, LiDAR frame.
    intensity : (N,) float32, mean reflectivity byte of the returns kept (0–255).
    slot : (N,) int64, slot index in the LiDAR's packet order; -1 for points with no slot
        (image-derived points).
    n_slots : slots per frame of the sensor (51,200 for an ML-30S).
    range_sigma_m : (N,) float64, standard error of the point's range, metres (NaN: unknown).
    n_returns : (N,) int32, returns averaged into the point.
    source : (N,) uint8, :data:`SOURCE_LIDAR` or :data:`SOURCE_IMAGE`.
    """

    xyz_m: np.ndarray
    intensity: np.ndarray
    slot: np.ndarray
    n_slots: int
    range_sigma_m: np.ndarray
    n_returns: np.ndarray
    source: np.ndarray

    def __post_init__(self) -> None:
        n = self.xyz_m.shape[0]
        if self.xyz_m.shape != (n, 3):
            raise ValueError(f"xyz_m: expected shape (N, 3), got {self.xyz_m.shape}")
        for name in ("intensity", "slot", "range_sigma_m", "n_returns", "source"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name}: expected shape ({n},), got {getattr(self, name).shape}")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_points(cls, xyz_m: np.ndarray, *, intensity: np.ndarray | None = None,
                    slot: np.ndarray | None = None, n_slots: int = 0,
                    range_sigma_m: np.ndarray | None = None,
                    source: int = SOURCE_LIDAR) -> Cloud:
        """A cloud from plain arrays; absent fields get neutral values (no slot, unknown σ)."""
        xyz = np.asarray(xyz_m, np.float64).reshape(-1, 3)
        n = xyz.shape[0]
        return cls(
            xyz,
            np.zeros(n, np.float32) if intensity is None else np.asarray(intensity, np.float32),
            np.full(n, -1, np.int64) if slot is None else np.asarray(slot, np.int64),
            int(n_slots),
            np.full(n, np.nan) if range_sigma_m is None else np.asarray(range_sigma_m, float),
            np.ones(n, np.int32),
            np.full(n, source, np.uint8),
        )

    @property
    def n(self) -> int:
        return int(self.xyz_m.shape[0])

    @property
    def range_m(self) -> np.ndarray:
        """(N,) float64, distance from the LiDAR origin, metres."""
        return np.linalg.norm(self.xyz_m, axis=1)

    # -- verbs (each returns a new cloud) ------------------------------------------------------
    def select(self, index: np.ndarray) -> Cloud:
        """The points at ``index`` (integer indices or a boolean mask of length N)."""
        idx = np.asarray(index)
        if idx.dtype == bool and idx.shape != (self.n,):
            raise ValueError(f"index: a mask must have length {self.n}, got {idx.shape}")
        return replace(self, xyz_m=self.xyz_m[idx], intensity=self.intensity[idx],
                       slot=self.slot[idx], range_sigma_m=self.range_sigma_m[idx],
                       n_returns=self.n_returns[idx], source=self.source[idx])

    def drop_invalid(self) -> Cloud:
        """Points with finite coordinates and a range above zero."""
        ok = np.all(np.isfinite(self.xyz_m), axis=1) & (self.range_m > 0)
        return self.select(ok)

    def range_gate(self, lo_m: float, hi_m: float) -> Cloud:
        """Points with lo_m ≤ range ≤ hi_m (metres from the LiDAR origin)."""
        if not 0 <= lo_m < hi_m:
            raise ValueError(f"range_gate: need 0 <= lo_m < hi_m, got {lo_m}, {hi_m}")
        r = self.range_m
        return self.select((r >= lo_m) & (r <= hi_m))

    def crop_box(self, lo_m: np.ndarray, hi_m: np.ndarray) -> Cloud:
        """Points inside the axis-aligned box lo_m ≤ xyz ≤ hi_m (each (3,), metres)."""
        lo, hi = np.asarray(lo_m, float), np.asarray(hi_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo > hi):
            raise ValueError(f"crop_box: lo_m and hi_m must be (3,) with lo <= hi, got {lo}, {hi}")
        return self.select(np.all((self.xyz_m >= lo) & (self.xyz_m <= hi), axis=1))

    def remove_statistical_outlier(self, *, nb_neighbors: int = 12, std_ratio: float = 3.0
                                   ) -> tuple[Cloud, np.ndarray]:
        """Drop points whose mean distance to their ``nb_neighbors`` nearest neighbours exceeds
        the cloud's mean of that distance by ``std_ratio`` standard deviations (Open3D's rule).

        Returns the kept cloud and the kept indices into this cloud.
        """
        if nb_neighbors < 1 or not std_ratio > 0:
            raise ValueError(f"remove_statistical_outlier: nb_neighbors >= 1 and std_ratio > 0, "
                             f"got {nb_neighbors}, {std_ratio}")
        if self.n <= nb_neighbors:
            return self, np.arange(self.n)
        _, kept = self.to_open3d().remove_statistical_outlier(nb_neighbors, std_ratio)
        idx = np.asarray(kept, np.int64)
        return self.select(idx), idx

    def segment_plane(self, *, distance_m: float, iterations: int = 300, seed: int = 0,
                      normal_hint: np.ndarray | None = None, max_angle_deg: float = 90.0
                      ) -> tuple[np.ndarray, np.ndarray]:
        """The plane with the most points within ``distance_m`` (RANSAC, then least squares).

        Parameters
        ----------
        distance_m : inlier distance, metres.
        iterations : RANSAC samples of 3 points (seeded by ``seed``: reproducible).
        normal_hint, max_angle_deg : keep only planes whose normal lies within this angle of
            ``normal_hint`` (either sense), e.g. the floor with hint +Z.

        Returns
        -------
        plane : (4,) float64 [a, b, c, d], unit normal (a, b, c), a·x + b·y + c·z + d = 0, with the
            normal turned toward the LiDAR origin (d > 0). NaNs when no plane was found.
        inliers : (M,) int64 indices of the inlier points.
        """
        return fit_plane_ransac(self.xyz_m, distance_m=distance_m, iterations=iterations,
                                seed=seed, normal_hint=normal_hint, max_angle_deg=max_angle_deg)

    def concat(self, other: Cloud) -> Cloud:
        """This cloud's points followed by ``other``'s (the slot layout of this one)."""
        return Cloud(np.concatenate([self.xyz_m, other.xyz_m]),
                     np.concatenate([self.intensity, other.intensity]),
                     np.concatenate([self.slot, other.slot]), max(self.n_slots, other.n_slots),
                     np.concatenate([self.range_sigma_m, other.range_sigma_m]),
                     np.concatenate([self.n_returns, other.n_returns]),
                     np.concatenate([self.source, other.source]))

    def to_slots(self, values: np.ndarray, *, fill: Any = np.nan) -> np.ndarray:
        """Scatter per-point ``values`` (N, ...) into the sensor layout (n_slots, ...), ``fill``
        where no point of this cloud came from the slot: the cloud as a range image."""
        v = np.asarray(values)
        out = np.full((self.n_slots, *v.shape[1:]), fill,
                      dtype=np.result_type(v.dtype, np.min_scalar_type(fill)))
        has = self.slot >= 0
        out[self.slot[has]] = v[has]
        return out

    # -- Open3D at the edge ---------------------------------------------------------------------
    def to_open3d(self) -> Any:
        """An ``open3d.geometry.PointCloud`` of the points (intensity/255 as grey colours)."""
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.xyz_m))
        grey = np.repeat(np.clip(self.intensity, 0, 255)[:, None] / 255.0, 3, axis=1)
        pcd.colors = o3d.utility.Vector3dVector(grey.astype(np.float64))
        return pcd

    @classmethod
    def from_open3d(cls, pcd: Any) -> Cloud:
        """A cloud from an ``open3d.geometry.PointCloud`` (grey colours back to intensity)."""
        xyz = np.asarray(pcd.points, np.float64)
        inten = (np.asarray(pcd.colors)[:, 0] * 255.0 if pcd.has_colors()
                 else np.zeros(xyz.shape[0]))
        return cls.from_points(xyz, intensity=inten)


def accumulate(dirs_lidar: np.ndarray, range_m: np.ndarray, intensity: np.ndarray, *,
               min_returns: int = 1, clip_sigma: float = 3.0, floor_m: float = 0.01) -> Cloud:
    """One point per slot from K frames: the robust mean of the slot's valid returns.

    Parameters
    ----------
    dirs_lidar : (S, 3) float, unit beam direction of each slot, LiDAR frame.
    range_m : (K, S) float, metres; 0 or NaN where the slot had no return in that frame.
    intensity : (K, S) reflectivity bytes of the same returns.
    min_returns : slots with fewer valid returns than this are dropped.
    clip_sigma : returns farther than this many robust σ from the slot's median are not averaged.
    floor_m : lower bound of the robust σ (1.4826·MAD is 0 for two equal quantised returns).

    Returns
    -------
    Cloud with one point per kept slot; ``range_sigma_m`` is the standard error of its mean,
    s/√n over the n returns kept (NaN where n = 1).
    """
    dirs = np.asarray(dirs_lidar, np.float64)
    R = np.asarray(range_m, np.float64)
    inten = np.asarray(intensity, np.float64)
    if R.ndim == 1:
        R, inten = R[None], inten[None]
    if (dirs.ndim != 2 or dirs.shape[1] != 3 or R.shape[1] != dirs.shape[0]
            or R.shape != inten.shape):
        raise ValueError(f"accumulate: dirs_lidar (S, 3), range_m and intensity (K, S); got "
                         f"{dirs.shape}, {R.shape}, {inten.shape}")
    if min_returns < 1 or not clip_sigma > 0 or floor_m < 0:
        raise ValueError("accumulate: min_returns >= 1, clip_sigma > 0, floor_m >= 0")
    R = np.where(np.isfinite(R) & (R > 0), R, np.nan)
    n_valid = np.sum(np.isfinite(R), axis=0)
    cols = np.flatnonzero(n_valid >= min_returns)
    Rc, Ic = R[:, cols], inten[:, cols]
    med = _column_median(Rc, n_valid[cols])
    mad = _column_median(np.abs(Rc - med), n_valid[cols])
    sig = np.maximum(1.4826 * mad, floor_m)
    keep = np.isfinite(Rc) & (np.abs(Rc - med) <= clip_sigma * sig)
    n = keep.sum(axis=0)
    mean = np.where(keep, Rc, 0.0).sum(axis=0) / np.maximum(n, 1)
    dev2 = np.where(keep, (Rc - mean) ** 2, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        se = np.where(n > 1, np.sqrt(dev2 / np.maximum(n - 1, 1) / n), np.nan)
    i_mean = np.where(keep, Ic, 0.0).sum(axis=0) / np.maximum(n, 1)
    return Cloud(dirs[cols] * mean[:, None], i_mean.astype(np.float32), cols.astype(np.int64),
                 int(dirs.shape[0]), se, n.astype(np.int32),
                 np.full(cols.size, SOURCE_LIDAR, np.uint8))


def _column_median(a: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Median of each column of (K, M) ``a`` over its ``n`` finite entries (NaN sorts last):
    one sort, where ``nanmedian`` takes a slow masked path."""
    srt = np.sort(a, axis=0)
    lo = np.take_along_axis(srt, ((n - 1) // 2)[None], axis=0)[0]
    hi = np.take_along_axis(srt, (n // 2)[None], axis=0)[0]
    return 0.5 * (lo + hi)


def fit_plane_ransac(xyz_m: np.ndarray, *, distance_m: float, iterations: int = 300,
                     seed: int = 0, normal_hint: np.ndarray | None = None,
                     max_angle_deg: float = 90.0) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC plane of (N, 3) points; see :meth:`Cloud.segment_plane` for the contract."""
    if not distance_m > 0 or iterations < 1:
        raise ValueError(f"segment_plane: distance_m > 0 and iterations >= 1, got "
                         f"{distance_m}, {iterations}")
    pts = np.asarray(xyz_m, np.float64)
    none = (np.full(4, np.nan), np.zeros(0, np.int64))
    if pts.shape[0] < 3:
        return none
    rng = np.random.default_rng(seed)
    tri = pts[rng.integers(0, pts.shape[0], (iterations, 3))]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 1e-9
    nrm = nrm[ok] / ln[ok, None]
    d = -np.einsum("ij,ij->i", nrm, tri[ok, 0])
    if normal_hint is not None:
        hint = np.asarray(normal_hint, float) / np.linalg.norm(normal_hint)
        good = np.abs(nrm @ hint) >= np.cos(np.radians(max_angle_deg))
        nrm, d = nrm[good], d[good]
    if nrm.shape[0] == 0:
        return none
    # Score the candidates on a fixed random subset (a plane's share of 4000 points ranks it
    # as well as its share of all of them), in blocks so the matrix stays small.
    sub = pts if pts.shape[0] <= 4000 else pts[rng.choice(pts.shape[0], 4000, replace=False)]
    counts = np.zeros(nrm.shape[0], np.int64)
    for s in range(0, sub.shape[0], 2000):
        counts += (np.abs(sub[s:s + 2000] @ nrm.T + d) <= distance_m).sum(axis=0)
    best = int(np.argmax(counts))
    plane = np.append(nrm[best], d[best])
    for _ in range(3):  # least-squares refits on the inliers
        inl = np.flatnonzero(np.abs(pts @ plane[:3] + plane[3]) <= distance_m)
        if inl.size < 3:
            return none
        c = pts[inl].mean(axis=0)
        _, _, vt = np.linalg.svd(pts[inl] - c, full_matrices=False)
        n = vt[2]
        plane = np.append(n, -n @ c)
    if plane[3] < 0:
        plane = -plane
    inl = np.flatnonzero(np.abs(pts @ plane[:3] + plane[3]) <= distance_m)
    return plane, inl
