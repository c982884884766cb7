"""The simulated ML-30S: what each of its 51,200 fires reports, frame after frame.

Physics from ``../shared/specs/physics.md`` §3–4, defaults from its §4.7:

* Geometry. Fire directions are the angle table's plus a static per-slot error (σ = 0.025° per
  axis, §4.6): the sim casts along the true beam and encodes only the range, so decoded points
  carry the lateral error a real unit has. The scene is static, so the rays are cast once.
* Signal (§4.5). q = T_path² · ρ_905 · cos θ · O(R) / R² (m⁻²), O(R) = min(1, R²/1 m²); detection
  per fire and frame with P_d(q) = 1 / (1 + exp(−ln(q/q50)/w)); hard limits 0.2–40 m.
* Glass (§3.3–3.4, the ``lidar_opaque`` pane). Within θ_c = 1.5° of the pane normal the echo is
  specular and saturates (reflectivity 255, −3 cm bias); elsewhere the pane returns weakly
  (ρ_d = 0.01). The echo from behind it carries T_905² = 9×10⁻⁴ and, in first-return mode, only
  counts when the pane itself was not detected. A fire's echoes share one detection draw (its
  pulse energy and receiver state), so an echo weaker than a missed one is missed too.
* Reflectivity byte (§4.5): x = k_r·T²·ρ·cos θ·O(R)·(1 + 0.03ε₁) + 0.4ε₂, 0 below 2, else
  clip(round(x), 1, 255); retro-reflectors and the specular patch read ≥ 135.
* Range (§4.3–4.4): walk Δr = −1.0 cm·log10((I + 1)/11), −3 cm more when saturated, then noise
  σ_R = √(a² + c²R²/(I + I0)) drawn as 88 % N(0, (0.9σ_R)²) + 12 % Laplace(1.5σ_R); grazing
  incidence (> 70°) adds the footprint term; finally the 1.5 mm quantum.

* Mixed pixels (§4.5): a 2 mrad footprint across a depth edge merges echoes closer than 0.9 m
  and, beyond, reports one of the two, drawn per frame in proportion to their energy.

Not modelled (said in ``sim/REALISM.md``): mirror ghosts and the clear-float variant, blooming.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from sim.ml30s_wire import (
    N_SLOTS,
    NO_RETURN_FLAGS,
    RANGE_QUANTUM_M,
    RETURN_FLAG_BITS,
    RETURN_FLAG_SHARE,
    AngleTable,
    directions,
)
from sim.raycast import Hits, Tracer
from sim.scene import Scene

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LidarParams:
    """The ML-30S model's parameters (physics.md §4.7); lengths in metres."""

    a_m: float = 0.0055
    c_m: float = 0.0026
    I0: float = 2.6
    core_scale: float = 0.9
    tail_share: float = 0.12
    tail_scale: float = 1.5
    walk_m_per_decade: float = -0.010
    sat_bias_m: float = -0.03
    q50: float = 1e-4
    w: float = 0.35
    k_r: float = 50.0
    I_floor: float = 2.0
    retro_i: int = 135
    r_min_m: float = 0.2
    r_cap_m: float = 40.0
    angle_err_deg: float = 0.025
    divergence_rad: float = 0.002
    near_m: float = 1.0


@dataclass
class LidarShot:
    """One simulated frame, per slot in packet order (51,200 entries each).

    raw19 : uint32, range word in 1.5 mm units (0 = no return).
    flags13 : uint32, the word's low 13 bits.
    reflectivity : uint8.
    range_true_m : float64, geometric range of the surface reported (NaN if none), before walk,
        bias and noise — what truth holds.
    obj : int32, object index of the surface reported (-1 if none).
    """

    raw19: np.ndarray
    flags13: np.ndarray
    reflectivity: np.ndarray
    range_true_m: np.ndarray
    obj: np.ndarray

    @property
    def distance_m(self) -> np.ndarray:
        return self.raw19.astype(np.float64) * RANGE_QUANTUM_M


def detection_probability(q: np.ndarray, *, q50: float, w: float) -> np.ndarray:
    """P_d(q) = 1/(1 + exp(−ln(q/q50)/w)); 0 where q ≤ 0."""
    with np.errstate(divide="ignore"):
        z = np.log(np.maximum(q, 1e-300) / q50) / w
    return np.where(q > 0, 1.0 / (1.0 + np.exp(-np.clip(z, -700, 700))), 0.0)


def range_sigma_m(range_m: np.ndarray, I: np.ndarray, p: LidarParams) -> np.ndarray:
    """σ_R(R, I) = √(a² + c²·R²/(I + I0)), metres (physics.md §4.3)."""
    return np.sqrt(p.a_m**2 + p.c_m**2 * range_m**2 / (I + p.I0))


class LidarSim:
    """An ML-30S in a scene: ray geometry cast once, noise drawn per frame.

    Parameters
    ----------
    scene : the bench scene (LiDAR at the origin of its frame).
    table : the angle table the device reports with (and the sim fires along, plus error).
    seed : seeds the static angle errors and the frame-to-frame draws.
    """

    def __init__(self, scene: Scene, table: AngleTable, *, params: LidarParams | None = None,
                 seed: int = 0) -> None:
        self.p = params or LidarParams()
        self.table = table
        rng = np.random.default_rng([seed, 905])
        az, el = table.slot_angles_deg()
        err = rng.normal(0.0, self.p.angle_err_deg, (N_SLOTS, 2))
        self.true_azimuth_deg = az.astype(np.float64) + err[:, 0]
        self.true_elevation_deg = el.astype(np.float64) + err[:, 1]
        self.dirs = directions(self.true_azimuth_deg, self.true_elevation_deg)
        self.tracer = Tracer(scene, seed=seed)
        self.first = self.tracer.cast(np.zeros(3), self.dirs)
        self.behind = self.tracer.behind(self.dirs, self.first)
        self._rng = np.random.default_rng([seed, 1])
        self._static()

    def _static(self) -> None:
        """Per-slot quantities that do not change between frames."""
        f, b, tr = self.first, self.behind, self.tracer
        on_pane = f.hit & tr.is_pane[np.maximum(f.obj, 0)]
        self.on_pane = on_pane
        pane_of = {i: tr.scene.panes[i - len(tr.scene.boxes)]
                   for i in np.flatnonzero(tr.is_pane)}
        cos_c = np.ones(N_SLOTS)
        t905 = np.ones(N_SLOTS)
        extra = np.zeros(N_SLOTS)
        for i, pane in pane_of.items():
            m = f.obj == i
            cos_c[m] = math.cos(math.radians(pane.specular_half_angle_deg))
            t905[m] = pane.t_905
            # Optical path inside the glass: n·d/cos θ_t in place of d/cos θ_i (§3.3).
            ci = f.cos_inc[m]
            ct = np.sqrt(1 - (1 - ci**2) / pane.n_905**2)
            d = pane.thickness_mm / 1000
            extra[m] = pane.n_905 * d / ct - d / np.maximum(ci, 1e-6)
        self.specular = on_pane & (f.cos_inc >= cos_c)
        R1 = np.where(f.hit, f.t_m, np.inf)
        self.range1 = R1
        self.q1 = self._q(R1, tr.rho_905(f), f.cos_inc, 1.0)
        self.x1 = self._x(R1, tr.rho_905(f), f.cos_inc, 1.0)
        R2 = np.where(on_pane & b.hit, b.t_m + extra, np.inf)
        self.range2 = R2
        self.q2 = self._q(R2, tr.rho_905(b), b.cos_inc, t905**2)
        self.x2 = self._x(R2, tr.rho_905(b), b.cos_inc, t905**2)
        self.retro1 = tr.retro(f) | self.specular
        self.cos1, self.cos2 = f.cos_inc, b.cos_inc
        self._mixed_pixels()

    def _mixed_pixels(self) -> None:
        """Footprints that straddle a depth edge (physics.md §4.5), from 4 sub-rays per fire.

        Four rays at the corners of a square inscribed in the beam (radius = divergence/2)
        sample the footprint. Spread below 2 cm: the centre ray stands. Up to 0.9 m (the
        pulse-pair resolution) the echoes merge: the energy-weighted mean range, static.
        Beyond: two echoes; per frame the reported one is drawn with probability ∝ its energy.
        Fires touching a pane keep the glass model of the centre ray.
        """
        p, f, tr = self.p, self.first, self.tracer
        d = self.dirs
        e1 = np.cross(d, [0.0, 0.0, 1.0])
        e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-12)
        e2 = np.cross(e1, d)
        r = p.divergence_rad / 2 / math.sqrt(2)
        subs = []
        for a, c in ((r, r), (r, -r), (-r, r), (-r, -r)):
            dk = d + a * e1 + c * e2
            subs.append(dk / np.linalg.norm(dk, axis=1, keepdims=True))
        hits = [tr.cast(np.zeros(3), dk) for dk in subs]
        Rk = np.stack([h.t_m for h in hits])  # (4, N)
        qk = np.stack([self._q(h.t_m, tr.rho_905(h), h.cos_inc, 1.0) for h in hits]) / 4
        xk = np.stack([self._x(h.t_m, tr.rho_905(h), h.cos_inc, 1.0) for h in hits]) / 4
        pane_any = np.stack([h.hit & tr.is_pane[np.maximum(h.obj, 0)] for h in hits]).any(axis=0)
        ok = f.hit & ~self.on_pane & ~pane_any & np.isfinite(Rk).all(axis=0)
        spread = np.where(ok, Rk.max(axis=0) - Rk.min(axis=0), 0.0)
        merge = ok & (spread >= 0.02) & (spread < 0.9)
        w = np.maximum(qk.sum(axis=0), 1e-300)
        self.range1 = np.where(merge, (qk * Rk).sum(axis=0) / w, self.range1)
        self.q1 = np.where(merge, qk.sum(axis=0), self.q1)
        self.x1 = np.where(merge, xk.sum(axis=0), self.x1)
        self.mixed = ok & (spread >= 0.9)
        near = Rk < Rk.min(axis=0) + 0.45

        def cluster(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            q = np.where(mask, qk, 0.0)
            e = q.sum(axis=0)
            rng_m = (q * np.where(mask, Rk, 0.0)).sum(axis=0) / np.maximum(e, 1e-300)
            return rng_m, e, np.where(mask, xk, 0.0).sum(axis=0)

        self.near = cluster(near)
        self.far = cluster(~near)
        self.p_near = self.near[1] / np.maximum(self.near[1] + self.far[1], 1e-300)

    def _overlap(self, R: np.ndarray) -> np.ndarray:
        return np.minimum(1.0, (R / self.p.near_m) ** 2)

    def _q(self, R: np.ndarray, rho: np.ndarray, cos: np.ndarray, T2: np.ndarray | float
           ) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            q = T2 * rho * cos * self._overlap(R) / R**2
        ok = np.isfinite(R) & (self.p.r_min_m <= R) & (self.p.r_cap_m >= R)
        return np.where(ok, np.nan_to_num(q), 0.0)

    def _x(self, R: np.ndarray, rho: np.ndarray, cos: np.ndarray, T2: np.ndarray | float
           ) -> np.ndarray:
        o = self._overlap(np.nan_to_num(R, posinf=0.0))
        return np.nan_to_num(self.p.k_r * T2 * rho * cos * o)

    def frame(self) -> LidarShot:
        """Draw one frame: detection, echo selection, reflectivity, walk, noise, quantum."""
        p, rng = self.p, self._rng
        n = N_SLOTS
        # Mixed pixels: which of the two echoes this frame reports.
        pick_near = rng.random(n) < self.p_near
        mixed = self.mixed
        range1 = np.where(mixed, np.where(pick_near, self.near[0], self.far[0]), self.range1)
        q1 = np.where(mixed, np.where(pick_near, self.near[1], self.far[1]), self.q1)
        x1 = np.where(mixed, np.where(pick_near, self.near[2], self.far[2]), self.x1)
        pd1 = detection_probability(q1, q50=p.q50, w=p.w)
        pd1 = np.where(self.specular & (q1 > 0), 1.0, pd1)  # saturating echo (§3.2 item 1)
        # One detection draw per fire: the echoes of one fire share its pulse energy and the
        # receiver's state, so a weaker echo is not detected where a stronger one was missed.
        u = rng.random(n)
        det1 = u < pd1
        # First-return mode: the transmitted echo counts only where the pane went undetected.
        pd2 = detection_probability(self.q2, q50=p.q50, w=p.w)
        det2 = self.on_pane & ~det1 & (u < pd2)
        use2 = det2
        ret = det1 | det2
        R = np.where(use2, self.range2, range1)
        x = np.where(use2, self.x2, x1)
        cos = np.where(use2, self.cos2, self.cos1)
        sat = ~use2 & self.retro1
        x = x * (1 + 0.03 * rng.standard_normal(n)) + 0.4 * rng.standard_normal(n)
        I = np.where(x < p.I_floor, 0.0, np.clip(np.round(x), 1, 255))
        I = np.where(sat, np.where(self.specular, 255.0, np.clip(np.maximum(I, p.retro_i), 0, 255)),
                     I)
        Rf = np.where(ret, R, 0.0)
        walk = p.walk_m_per_decade * np.log10((I + 1) / 11) + np.where(sat, p.sat_bias_m, 0.0)
        sigma = range_sigma_m(Rf, I, p)
        tan = np.sqrt(np.maximum(1 - cos**2, 0)) / np.maximum(cos, 1e-6)
        graze = cos < math.cos(math.radians(70))
        foot = p.divergence_rad * Rf * tan
        walk = walk + np.where(graze, 0.1 * foot, 0.0)
        core = rng.standard_normal(n) * p.core_scale * sigma
        tail = rng.laplace(0.0, p.tail_scale * sigma)
        noise = np.where(rng.random(n) < p.tail_share, tail, core)
        noise = noise + np.where(graze, 0.25 * foot * rng.standard_normal(n), 0.0)
        d = Rf + walk + noise
        raw = np.where(ret, np.round(d / RANGE_QUANTUM_M), 0)
        raw = np.clip(raw, 0, (1 << 19) - 1).astype(np.uint32)
        ret = ret & (raw > 0)
        flag_bits = RETURN_FLAG_BITS[rng.choice(4, size=n, p=RETURN_FLAG_SHARE)]
        refl = np.where(ret, I, 0).astype(np.uint8)
        flags = np.where(ret, flag_bits | refl, NO_RETURN_FLAGS).astype(np.uint32)
        obj = np.where(ret, np.where(use2, self.behind.obj, self.first.obj), -1).astype(np.int32)
        return LidarShot(raw, flags, refl, np.where(ret, R, np.nan), obj)

    def hits_for_truth(self) -> Hits:
        """The first surface each true beam meets (the static geometry truth describes)."""
        return self.first
