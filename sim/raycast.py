"""Ray casting a :class:`~sim.scene.Scene` with Open3D's ``RaycastingScene`` (Embree).

One geometry per scene object (boxes first, then panes), so the hit's geometry id is the object
index. Both sensors use this: the LiDAR casts its 51,200 fire directions, the camera one ray per
output sample. Rays that hit a pane can be continued behind it with :meth:`Tracer.behind`
(the few-millimetre lateral shift of refraction through a 6 mm pane is neglected, physics.md §2.4).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from sim.scene import BANDS, Box, Scene

log = logging.getLogger(__name__)

_BOX_TRIS = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [2, 3, 7], [2, 7, 6], [1, 2, 6], [1, 6, 5], [0, 4, 7], [0, 7, 3]],
    dtype=np.uint32,
)
_UNIT_CORNERS = np.array(
    [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
     [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=float
) / 2
_EPS_M = 1e-4  # restart offset past a pane, well below the 1.5 mm range quantum


@dataclass
class Hits:
    """First hits of N rays.

    t_m : (N,) float64, metres along the unit ray; inf where nothing was hit.
    obj : (N,) int32, object index in ``Tracer.names``; -1 where nothing was hit.
    normal : (N, 3) float64, unit surface normal turned toward the ray's origin.
    point : (N, 3) float64, metres, the hit point (NaN where nothing was hit).
    cos_inc : (N,) float64, cosine of the incidence angle (|n · d|), 0 where nothing was hit.
    """

    t_m: np.ndarray
    obj: np.ndarray
    normal: np.ndarray
    point: np.ndarray
    cos_inc: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.obj >= 0


class Tracer:
    """The scene's triangles in an Embree BVH, plus per-object material lookups."""

    def __init__(self, scene: Scene, *, seed: int = 0) -> None:
        self.scene = scene
        self.seed = seed
        self._rc = o3d.t.geometry.RaycastingScene()
        names: list[str] = []
        for b in scene.boxes:
            v = (_UNIT_CORNERS * np.asarray(b.size_m)) @ b.R_lidar_from_box.T + b.center_m
            self._add(v, _BOX_TRIS)
            names.append(b.name)
        for p in scene.panes:
            self._add(p.corners, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32))
            names.append(p.name)
        self.names = names
        n_box = len(scene.boxes)
        self.is_pane = np.zeros(len(names), bool)
        self.is_pane[n_box:] = True
        mats = [scene.materials[b.material] for b in scene.boxes]
        self._rho = np.zeros((len(names), 3))
        self._rho_905 = np.zeros(len(names))
        self._n = np.full(len(names), 1.5)
        self._tex = np.zeros(len(names))
        self._retro = np.zeros(len(names), bool)
        for i, m in enumerate(mats):
            self._rho[i], self._rho_905[i], self._n[i] = m.rho, m.rho_905, m.n
            self._tex[i], self._retro[i] = m.texture_sigma_ln, m.retro
        for j, p in enumerate(scene.panes):
            self._rho_905[n_box + j], self._n[n_box + j] = p.rho_d_905, p.n_vis
        # Checkerboards: (object index, dark material) pairs.
        self._checker = [
            (i, b, scene.materials[b.checker_dark])
            for i, b in enumerate(scene.boxes) if b.checker_m > 0 and b.checker_dark
        ]

    def _add(self, vertices: np.ndarray, tris: np.ndarray) -> None:
        self._rc.add_triangles(
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(vertices, np.float32)),
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(tris, np.uint32)),
        )

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        """First hits of rays from ``origins`` (N, 3) or (3,) along unit ``dirs`` (N, 3), metres."""
        dirs = np.asarray(dirs, float)
        org = np.broadcast_to(np.asarray(origins, float), dirs.shape)
        rays = np.concatenate([org, dirs], axis=1).astype(np.float32)
        ans = self._rc.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays)))
        t = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t) & (gid != o3d.t.geometry.RaycastingScene.INVALID_ID)
        obj = np.where(hit, gid, -1).astype(np.int32)
        n = ans["primitive_normals"].numpy().astype(np.float64)
        dot = np.einsum("ij,ij->i", n, dirs)
        n = np.where((dot > 0)[:, None], -n, n)
        t = np.where(hit, t, np.inf)
        point = np.where(hit[:, None], org + dirs * np.where(hit, t, 0.0)[:, None], np.nan)
        return Hits(t, obj, n, point, np.where(hit, np.abs(dot), 0.0))

    def behind(self, dirs: np.ndarray, first: Hits) -> Hits:
        """For rays whose first hit is a pane: the next hit beyond it (others: the first hit).

        ``t_m`` of the returned hits is the total distance from the original origin.
        """
        through = first.hit & self.is_pane[np.maximum(first.obj, 0)]
        out = Hits(first.t_m.copy(), first.obj.copy(), first.normal.copy(),
                   first.point.copy(), first.cos_inc.copy())
        if not through.any():
            return out
        idx = np.flatnonzero(through)
        d = np.asarray(dirs, float)[idx]
        nxt = self.cast(first.point[idx] + d * _EPS_M, d)
        out.t_m[idx] = first.t_m[idx] + _EPS_M + nxt.t_m
        out.obj[idx], out.normal[idx] = nxt.obj, nxt.normal
        out.point[idx], out.cos_inc[idx] = nxt.point, nxt.cos_inc
        return out

    def visible_from(self, origin: np.ndarray, points: np.ndarray, *, through_panes: bool = True,
                     tol_m: float = 0.01) -> np.ndarray:
        """Which of ``points`` (N, 3) an eye at ``origin`` (3,) sees: nothing nearer on the line.

        With ``through_panes`` the panes are looked through (the camera sees behind glass).
        A point counts as seen when the first surface on its line of sight lies no nearer than
        ``tol_m`` in front of it. Returns (N,) bool.
        """
        pts = np.asarray(points, float).reshape(-1, 3)
        org = np.asarray(origin, float)
        vec = pts - org
        dist = np.linalg.norm(vec, axis=1)
        dirs = vec / np.maximum(dist, 1e-12)[:, None]
        hits = self.cast(org, dirs)
        if through_panes:
            hits = self.behind(dirs, hits)
        return np.isfinite(dist) & (hits.t_m >= dist - tol_m)

    # -- materials ----------------------------------------------------------------------------
    def albedo(self, hits: Hits) -> np.ndarray:
        """(N, 3) diffuse albedo per camera band (VIS, NIR1, NIR2); 0 where nothing was hit."""
        rho = np.where(hits.hit[:, None], self._rho[np.maximum(hits.obj, 0)], 0.0)
        for i, box, dark in self._checker:
            on = np.flatnonzero(hits.obj == i)
            rho[on[self._black(box, hits.point[on])]] = dark.rho
        return rho

    @staticmethod
    def _black(box: Box, point: np.ndarray) -> np.ndarray:
        """Which of ``point`` (M, 3) on a checkered box fall on its dark squares."""
        local = (point - box.center_m) @ box.R_lidar_from_box
        sq = box.checker_m
        ix = np.floor((local[:, 0] + box.size_m[0] / 2) / sq).astype(int)
        iz = np.floor((local[:, 2] + box.size_m[2] / 2) / sq).astype(int)
        return ((ix + iz) % 2) == 1

    def refractive_index(self, hits: Hits) -> np.ndarray:
        return np.where(hits.hit, self._n[np.maximum(hits.obj, 0)], 1.5)

    def rho_905(self, hits: Hits) -> np.ndarray:
        """(N,) 905 nm reflectance, with the material's static patch texture (10 cm cells).

        The texture is a lognormal factor drawn per (object, 10 cm cell) from a hash of the cell
        and the tracer's seed, so the same patch keeps its reflectance from frame to frame.
        """
        from scipy.special import ndtri

        o = np.maximum(hits.obj, 0)
        rho = np.where(hits.hit, self._rho_905[o], 0.0)
        sig = self._tex[o]
        cell = np.floor(np.nan_to_num(hits.point) / 0.1).astype(np.int64)
        h = (cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791)
        h = (h ^ (o.astype(np.int64) * 2654435761) ^ (self.seed * 97531)).astype(np.uint64)
        h = _splitmix(h)
        u = (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)
        z = ndtri(np.clip(u, 1e-12, 1 - 1e-12))
        for i, box, dark in self._checker:
            on = np.flatnonzero(hits.obj == i)
            rho[on[self._black(box, hits.point[on])]] = dark.rho_905
        return rho * np.exp(sig * z - sig**2 / 2)

    def retro(self, hits: Hits) -> np.ndarray:
        return hits.hit & self._retro[np.maximum(hits.obj, 0)]


def _splitmix(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        x = x + np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


__all__ = ["BANDS", "Hits", "Tracer"]
