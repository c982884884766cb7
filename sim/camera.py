"""The simulated WAT-902H2 behind a rotating polarizer, through a PAL capture card (720 × 576).

Physics from ``../shared/specs/physics.md`` §1–2 and §5.3, defaults from §7.

Scene radiance (§2.5, §2.6). Every surface is lit by uniform, unpolarized hemispherical ambient
light of illuminance E (the same on both sides of the pane). In units of E/π, a dielectric of
albedo ρ_b and index n seen at view angle θ from its normal has

    S0 = ρ_b·(1 − R̄) + R̄,     P = (R_s − R_p)/2 − ρ_b·(1 − R̄)·DoP_d(θ)

(R̄ = (R_s + R_p)/2; the surface term polarized ⊥ the plane of incidence, the body term ∥ it;
P > 0 means an s-excess). The Umov effect follows from the sum. Three bands are rendered (VIS,
NIR1, NIR2), because the pane and the polarizer differ between them.

The pane (§2.3–2.4). A camera ray hitting the pane sees M_T·S_behind + M_R·S_front: a Fresnel slab
with internal absorption, a pure diattenuator in its s/p frame, per band with its normal-incidence
transmittance ``t_cam``. The room mirrored in the pane is traced too; its own (weak) polarization
is dropped, only its brightness enters M_R.

Analyzer (§2.2). Per band I(θ) = k_u·[S0 + D·(S1 cos2θ + S2 sin2θ)] with the broadband film's band
values; θ is the polarizer's TRUE axis angle, averaged over each 20 ms field (§5.3), so a move
during an exposure lowers the modulation and a frame whose fields differ shows combing.

Image formation (§1.2–1.7). Electrons N_e = t_eq·A_pix·Σ_b η_b·E·T_lens/(4N²)·cos⁴φ·V(r)·I_b; lens
PSF (Gaussian 0.7 px), Brown–Conrady distortion (k1 −0.20, k2 +0.05) through the ray directions of
each output sample; PRNU, dark current with DSNU and hot pixels, Poisson, optical-black clamp, read
noise, column offsets; AGC (settled; railed at its +24 dB ceiling at night: g = 1.45 DN/e⁻);
white clip; horizontal luma low-pass (σ 0.6 sample); Y = 16 + V + ADC noise, rounded, clipped to
[1, 254]. No black clip: noise passes below black into the decoder, as on the real chain.

Simplifications (listed in ``sim/REALISM.md``): rays are cast on the 720 × 576 output grid rather
than the 752 × 582 photodiode grid (no resampling step, no line jitter, no 2-row field binning).

Truth (``truth_arrays``): the noise-free Stokes images in DN (after the optics, the analyzer's k_u
and D, the gain and the luma filter, black level removed) — what an ideal measurement with this
polarizer and camera gain gives: S0 = (I0 + I45 + I90 + I135)/2, S1 = I0 − I90, S2 = I45 − I135.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from drivers.types import Frame
from sim.raycast import Hits, Tracer
from sim.scene import Scene

log = logging.getLogger(__name__)

FIELD_S = 0.020
FRAME_S = 0.040
MOVING_THRESHOLD_DEG = 1e-3  # a field sweeping more than this is "moving" in the index
_FIELD_SAMPLES = 32  # angle samples averaged over one field (midpoint rule, < 1e-3 error)


@dataclass(frozen=True)
class CameraParams:
    """The camera chain's parameters (physics.md §7); units in the names.

    eta_band : e⁻ s⁻¹ µm⁻² per lx of the whole 3200 K illuminant, per band (VIS, NIR1, NIR2).
    pol_t1, pol_d : the broadband film's principal transmittance and diattenuation per band.
    agc : ``"auto"``: the AGC holds the frame's mean video level at ``agc_target_dn`` above
        black, never above its ceiling ``agc_db`` (at night it sits on the ceiling, physics.md
        §1.5); ``"fixed"``: the gain is ``agc_db``. Only the settled gain is modelled, not the
        loop's 0.3 s dynamics.
    """

    width: int = 720
    height: int = 576
    fx_px: float = 885.0
    fy_px: float = 964.0
    cx_px: float = 360.0
    cy_px: float = 288.0
    dist: tuple[float, float, float, float, float] = (-0.20, 0.05, 0.0, 0.0, 0.0)
    f_number: float = 1.4
    t_lens: float = 0.90
    psf_sigma_px: float = 0.7
    vignetting_r2: float = 0.35
    t_eq_s: float = 0.040
    pixel_area_um2: float = 71.4
    eta_band: tuple[float, float, float] = (5.98e3, 5.26e3, 2.89e3)
    pol_t1: tuple[float, float, float] = (0.86, 0.90, 0.915)
    pol_d: tuple[float, float, float] = (0.996, 0.933, 0.654)
    dark_e: float = 1.45
    dsnu_sigma_ln: float = 0.3
    hot_fraction: float = 2e-4
    prnu: float = 0.01
    read_e: float = 12.0
    column_e: float = 0.3
    q_white_0db_e: float = 2400.0
    agc_db: float = 24.0
    agc: str = "auto"
    agc_target_dn: float = 110.0
    white_clip: float = 1.05
    gamma: float = 1.0
    adc_sigma_dn: float = 0.5
    luma_sigma_px: float = 0.6
    black_dn: float = 16.0

    @property
    def gain_dn_per_e(self) -> float:
        """The ceiling gain: g = 219 DN / Q_white, Q_white = Q_white(0 dB) / 10^(agc_db/20)."""
        return 219.0 / (self.q_white_0db_e / 10 ** (self.agc_db / 20))

    def __post_init__(self) -> None:
        if self.agc not in ("auto", "fixed"):
            raise ValueError(f"agc: {self.agc!r} is not one of 'auto', 'fixed'")

    @property
    def camera_matrix(self) -> np.ndarray:
        return np.array([[self.fx_px, 0, self.cx_px], [0, self.fy_px, self.cy_px], [0, 0, 1.0]])

    @property
    def k_u(self) -> np.ndarray:
        """Per-band transmittance for unpolarized light, (T1 + T2)/2 with T2 = T1·(1−D)/(1+D)."""
        T1, D = np.asarray(self.pol_t1), np.asarray(self.pol_d)
        return T1 * (1 + (1 - D) / (1 + D)) / 2

    def luma_kernel(self) -> np.ndarray:
        """The horizontal luma low-pass as a normalised odd-length kernel (empty if σ is 0)."""
        if self.luma_sigma_px <= 0:
            return np.ones(1)
        half = max(1, math.ceil(3 * self.luma_sigma_px))
        x = np.arange(-half, half + 1)
        k = np.exp(-0.5 * (x / self.luma_sigma_px) ** 2)
        return k / k.sum()


def fresnel_rs_rp(cos_i: np.ndarray, n: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Intensity reflectances (R_s, R_p) of one air → dielectric surface (physics.md §2.3)."""
    cos_i = np.clip(cos_i, 0.0, 1.0)
    sin2 = 1 - cos_i**2
    cos_t = np.sqrt(np.maximum(1 - sin2 / np.asarray(n) ** 2, 0.0))
    rs = (cos_i - n * cos_t) / (cos_i + n * cos_t)
    rp = (n * cos_i - cos_t) / (n * cos_i + cos_t)
    return rs**2, rp**2


def diffuse_dop(cos_v: np.ndarray, n: np.ndarray | float) -> np.ndarray:
    """DoP of body (diffuse) reflection at view angle θ (physics.md §2.5, Atkinson & Hancock)."""
    s2 = 1 - np.clip(cos_v, 0, 1) ** 2
    n = np.asarray(n, float)
    num = (n - 1 / n) ** 2 * s2
    den = 2 + 2 * n**2 - (n + 1 / n) ** 2 * s2 + 4 * np.clip(cos_v, 0, 1) * np.sqrt(n**2 - s2)
    return num / den


def _psi_s(dirs_lidar: np.ndarray, normals: np.ndarray, R_cam: np.ndarray) -> np.ndarray:
    """Image-plane angle (from +u toward −v) of the s direction (⊥ plane of incidence), radians."""
    s = np.cross(dirs_lidar, normals)
    s_cam = s @ R_cam.T
    return np.arctan2(-s_cam[:, 1], s_cam[:, 0])


def _rot(S1: np.ndarray, S2: np.ndarray, psi: np.ndarray, sign: float
         ) -> tuple[np.ndarray, np.ndarray]:
    """Stokes (S1, S2) into (sign +1) or out of (sign −1) the frame whose 0° lies at ``psi``."""
    c, s = np.cos(2 * psi), np.sin(2 * psi)
    if sign > 0:
        return S1 * c + S2 * s, -S1 * s + S2 * c
    return S1 * c - S2 * s, S1 * s + S2 * c


def surface_stokes(tracer: Tracer, hits: Hits, dirs_lidar: np.ndarray, R_cam: np.ndarray
                   ) -> np.ndarray:
    """(3, N, 3) Stokes [S0, S1, S2] × ray × band of lit surfaces, in units of E/π."""
    rho = tracer.albedo(hits)  # (N, 3)
    n = tracer.refractive_index(hits)[:, None]
    cos = hits.cos_inc[:, None]
    Rs, Rp = fresnel_rs_rp(cos, n)
    Rbar = (Rs + Rp) / 2
    body = rho * (1 - Rbar)
    S0 = np.where(hits.hit[:, None], body + Rbar, 0.0)
    P = np.where(hits.hit[:, None], (Rs - Rp) / 2 - body * diffuse_dop(cos, n), 0.0)
    psi = _psi_s(dirs_lidar, hits.normal, R_cam)[:, None]
    return np.stack([S0, P * np.cos(2 * psi), P * np.sin(2 * psi)])


def _slab(cos_i: np.ndarray, n: float, tau0: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fresnel slab with internal transmittance (physics.md §2.3), per ray × band.

    Returns T_s, T_p, C (the transmitted cross term), R_s, R_p of the whole pane.
    """
    Rs, Rp = fresnel_rs_rp(cos_i, n)
    cos_t = np.sqrt(1 - (1 - cos_i**2) / n**2)
    tau = tau0[None, :] ** (1 / cos_t)
    Ts, Tp = 1 - Rs, 1 - Rp
    A = Ts**2 * tau / (1 - Rs**2 * tau**2)
    B = Tp**2 * tau / (1 - Rp**2 * tau**2)
    C = Ts * Tp * tau / (1 - Rs * Rp * tau**2)
    RsS = Rs + Ts**2 * Rs * tau**2 / (1 - Rs**2 * tau**2)
    RpS = Rp + Tp**2 * Rp * tau**2 / (1 - Rp**2 * tau**2)
    return A, B, C, RsS, RpS


def internal_tau(t_slab: np.ndarray, n: float) -> np.ndarray:
    """Internal transmittance τ that gives slab transmittance ``t_slab`` at normal incidence."""
    R = ((n - 1) / (n + 1)) ** 2
    T = 1 - R
    t = np.asarray(t_slab, float)
    # t·R²·τ² + T²·τ − t = 0
    return (-(T**2) + np.sqrt(T**4 + 4 * t**2 * R**2)) / (2 * t * R**2)


_POISSON_DIRECT_MAX = 24.0  # larger means go to numpy's sampler (PTRS); see PoissonCdf
_POISSON_DENSE_UNTIL = 64  # the CDF is tabled over all samples until 1/64 of its mass is left
_POISSON_TABLE_MAX = 40  # terms tabled at most (a mean of 24 has 1/64 left by its 37th)


class PoissonCdf:
    """Poisson draws of fixed means ``lam`` (any shape, ≥ 0) as float32, by inverting one uniform
    per sample through the Poisson CDF; the CDF's first terms are tabled once, so every further
    draw from the same means (a frame of a still polarizer) costs one comparison per term.

    numpy draws each small-mean variate by a scalar loop (~50 ns each); here the CDF is built
    term by term over the whole array at once, until less than 1/64 of its mass is left (≈10
    terms at the few-electron means of a night frame), and each draw then finishes the few
    samples beyond that term by term. Means above ``_POISSON_DIRECT_MAX`` (hot pixels, bright
    scenes) are drawn by numpy. The CDF is summed in float32: its rounding (≤ 1e-6) moves the
    distribution by less than that, and a sample whose uniform lies above what float32 can sum
    to stops where the remaining mass is < 1e-9.
    """

    def __init__(self, lam: np.ndarray) -> None:
        flat = np.asarray(lam, np.float32).ravel()
        self.shape = np.shape(lam)
        self._hot = np.flatnonzero(flat > _POISSON_DIRECT_MAX)
        self._hot_lam = flat[self._hot].astype(np.float64)
        self._small = flat.copy()
        self._small[self._hot] = 0.0
        term = np.exp(-self._small)  # P(k = i), from i = 0
        table = np.empty((_POISSON_TABLE_MAX, flat.size), np.float32)  # F(0), F(1), …
        table[0] = term
        rows = 1
        left = np.float32(1.0 - 1.0 / _POISSON_DENSE_UNTIL)
        while rows < _POISSON_TABLE_MAX and np.mean(table[rows - 1]) < left:
            term *= self._small
            term *= np.float32(1.0 / rows)
            np.add(table[rows - 1], term, out=table[rows])
            rows += 1
        self._cdfs = table[:rows]
        self._term = term  # P(k = K), K the last tabled term, for the tail
        self._short = np.empty(flat.size, bool)

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """One draw per mean, float32, the shape of ``lam``."""
        n = self._small.size
        u = rng.random(n, dtype=np.float32)
        k = np.zeros(n, np.int16)  # counts ≤ a few × _POISSON_DIRECT_MAX; adds a bool fast
        short = self._short
        for cdf in self._cdfs:
            np.greater(u, cdf, out=short)
            k += short
        _finish(k, u, short, self._small, self._term, self._cdfs[-1], len(self._cdfs) - 1)
        out = k.astype(np.float32)
        if self._hot.size:
            out[self._hot] = rng.poisson(self._hot_lam)
        return out.reshape(self.shape)


def _finish(k: np.ndarray, u: np.ndarray, short: np.ndarray, lam: np.ndarray, term: np.ndarray,
            cdf: np.ndarray, i: int) -> None:
    """The samples whose uniform is beyond F(i) (``short``; k = i + 1 so far), term by term."""
    idx = np.flatnonzero(short)
    lam_s, u_s, term_s, cdf_s = lam[idx], u[idx], term[idx], cdf[idx]
    while idx.size:
        i += 1
        term_s = term_s * lam_s / np.float32(i)
        cdf_s = cdf_s + term_s
        done = (u_s <= cdf_s) | ((term_s < 1e-9) & (i > lam_s))
        k[idx[done]] = i
        keep = ~done
        idx, lam_s, u_s = idx[keep], lam_s[keep], u_s[keep]
        term_s, cdf_s = term_s[keep], cdf_s[keep]


def poisson_f32(lam: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Poisson draws of mean ``lam`` (any shape, ≥ 0) as float32, for means drawn from once:
    the CDF inversion of ``PoissonCdf`` with its terms summed in place rather than tabled."""
    flat = np.asarray(lam, np.float32).ravel()
    n = flat.size
    hot = np.flatnonzero(flat > _POISSON_DIRECT_MAX)
    small = flat.copy()
    small[hot] = 0.0
    u = rng.random(n, dtype=np.float32)
    term = np.exp(-small)
    cdf = term.copy()
    k = np.zeros(n, np.int16)
    short = np.empty(n, bool)
    i = 0
    while True:  # over all samples while many are short of their uniform
        np.greater(u, cdf, out=short)
        if np.count_nonzero(short) <= n // _POISSON_DENSE_UNTIL:
            break
        k += short
        i += 1
        term *= small
        term *= np.float32(1.0 / i)
        cdf += term
    k += short  # those left are beyond F(i) too
    _finish(k, u, short, small, term, cdf, i)
    out = k.astype(np.float32)
    if hot.size:
        out[hot] = rng.poisson(flat[hot].astype(np.float64))
    return out.reshape(np.shape(lam))


_SPARSE_SHARE = 1 / 16  # thinned events while they number fewer than this share of the pixels


@dataclass
class PolarizedPart:
    """The part of a frame's mean electrons that the analyzer's angle changes, drawn as events.

    Per pixel the mean is ``λ(c, s) = max(B0 + c·B1 + s·B2, 0)`` for the field's mean
    ``(c, s) = (⟨cos 2θ⟩, ⟨sin 2θ⟩)``, ``|(c, s)| ≤ 1``. It never goes below
    ``floor = max(B0 − h, 0)``, ``h = hypot(B1, B2)``, nor above ``floor + 2h``. So a Poisson draw
    of λ is, exactly, a draw of ``floor`` (fixed: one ``PoissonCdf``) plus a draw of ``λ − floor``;
    and that is a Poisson process of the fixed means ``2h`` thinned per event with probability
    ``(λ − floor) / 2h``. The fixed process is a Poisson total spread over the pixels in
    proportion to ``2h`` (its cumulative sum made once): at night a few thousand events a frame,
    each thinned where it landed, instead of a pass per term of a CDF over every pixel.
    """

    B: tuple[np.ndarray, np.ndarray, np.ndarray]
    floor: np.ndarray
    floor_cdf: PoissonCdf
    two_h: np.ndarray
    cum: np.ndarray
    width: int

    @classmethod
    def build(cls, B0: np.ndarray, B1: np.ndarray, B2: np.ndarray) -> PolarizedPart:
        h = np.hypot(B1, B2)
        floor = np.maximum(B0 - h, 0.0).astype(np.float32)
        two_h = (2 * h).astype(np.float32)
        cum = np.cumsum(two_h.ravel(), dtype=np.float64)
        return cls((B0.ravel(), B1.ravel(), B2.ravel()), floor, PoissonCdf(floor), two_h.ravel(),
                   cum, B0.shape[1])

    @property
    def sparse(self) -> bool:
        return bool(self.cum.size) and float(self.cum[-1]) <= _SPARSE_SHARE * self.cum.size

    def draw(self, cs: Sequence[tuple[float, float]], rng: np.random.Generator) -> np.ndarray:
        """One frame's electrons, float32 (H, W); ``cs`` per field: even rows, odd rows."""
        k = self.floor_cdf.draw(rng)
        total = float(self.cum[-1])
        n_events = int(rng.poisson(total))
        at = np.searchsorted(self.cum, rng.random(n_events) * total, side="right")
        np.minimum(at, self.cum.size - 1, out=at)  # a uniform that rounds up to the total
        parity = (at // self.width) & 1
        c = np.where(parity == 0, cs[0][0], cs[1][0])
        s = np.where(parity == 0, cs[0][1], cs[1][1])
        B0, B1, B2 = (b[at].astype(np.float64) for b in self.B)
        lam = np.maximum(B0 + c * B1 + s * B2, 0.0)
        keep = rng.random(n_events) * self.two_h[at] < lam - self.floor.ravel()[at]
        flat = k.reshape(-1)
        np.add.at(flat, at[keep], np.float32(1.0))
        return k


_NORMAL_BINS = 1 << 16


@functools.lru_cache(maxsize=8)
def _normal_table(scale: float) -> np.ndarray:
    """The midpoint quantiles of the normal's 65,536 equal-probability bins × ``scale``."""
    from scipy.special import ndtri

    return (ndtri((np.arange(_NORMAL_BINS) + 0.5) / _NORMAL_BINS) * scale).astype(np.float32)


def normal_f32(shape: tuple[int, ...], rng: np.random.Generator, *,
               scale: float = 1.0) -> np.ndarray:
    """Normal draws of standard deviation ``scale`` as float32: each a 16-bit uniform integer
    looked up in a table of the normal's 65,536 equal-probability bins (the bin's midpoint
    quantile), 2.6× the speed of a float32 Box–Muller here. The two outermost bins (beyond
    ±4.33 σ, a share of 3e-5) are drawn exactly from the normal's tails, so the tails are not cut;
    inside, a draw is off its exact quantile by at most half a bin (≤ 2e-5 σ at the centre)."""
    n = math.prod(shape)
    idx = rng.integers(0, _NORMAL_BINS, size=n, dtype=np.uint16)
    out = np.take(_normal_table(float(scale)), idx)
    edge = np.flatnonzero(idx + np.uint16(1) <= 1)  # bins 0 and 65535 (the sum wraps)
    if edge.size:
        from scipy.special import ndtri

        u = (1.0 - rng.random(edge.size)) / _NORMAL_BINS  # (0, 1/65536]: the lower tail's
        z = ndtri(u)
        out[edge] = (np.where(idx[edge] == 0, z, -z) * scale).astype(np.float32)
    return out.reshape(shape)


@dataclass
class FieldAngles:
    """The polarizer's TRUE axis angle during one field: the average of cos2θ and sin2θ, and the
    interval swept (degrees)."""

    mean_cos2: float
    mean_sin2: float
    start_deg: float
    end_deg: float
    min_deg: float
    max_deg: float

    @property
    def moving(self) -> bool:
        # Residual ringing of a few 1e-4° after a settled move changes I by < 1e-5: not motion.
        return self.max_deg - self.min_deg > MOVING_THRESHOLD_DEG


AngleAt = Callable[[np.ndarray], "np.ndarray | float"]
"""The polarizer's TRUE axis angle (degrees) at bench times (seconds, an array); a constant is
taken as the same angle at every time."""


def field_angles(angle_at: AngleAt, t0_s: float, *, dt_s: float = FIELD_S) -> FieldAngles:
    """Average the analyzer over ``[t0, t0 + dt]`` from the true angle function (degrees).

    One call of ``angle_at`` with the field's two ends and 32 midpoint samples.
    """
    mid = t0_s + (np.arange(_FIELD_SAMPLES) + 0.5) * dt_s / _FIELD_SAMPLES
    t = np.concatenate([[t0_s], mid, [t0_s + dt_s]])
    all_th = np.broadcast_to(np.asarray(angle_at(t), dtype=float), t.shape)
    th, start, end = all_th[1:-1], float(all_th[0]), float(all_th[-1])
    th2 = np.radians(2 * th)
    return FieldAngles(float(np.cos(th2).mean()), float(np.sin(th2).mean()), start, end,
                       float(all_th.min()), float(all_th.max()))


@dataclass
class CameraSim:
    """The camera looking at a scene: radiance rendered once, frames drawn with fresh noise.

    Parameters
    ----------
    scene : the bench scene.
    params : the camera chain.
    seed : fixes the fixed-pattern noise (the same in every frame) and seeds the frame noise.
    """

    scene: Scene
    params: CameraParams = field(default_factory=CameraParams)
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng([self.seed, 25])
        self._noisy: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        # The shot noise's CDF for the last analyzer state: frames of a still polarizer reuse it.
        self._shot: tuple[tuple[tuple[float, float], ...], PoissonCdf] | None = None
        self._last_key: tuple[tuple[float, float], ...] | None = None
        self._polarized: PolarizedPart | None = None  # a moving analyzer's draws, made once
        self._render()
        # The settled AGC: the frame's mean signal (analyzer at 0°) brought to the target.
        p = self.params
        mean_e = float(self.A[0].mean() + self.A[1].mean())
        g_max = p.gain_dn_per_e
        self.gain_dn_per_e = g_max if p.agc == "fixed" or mean_e <= 0 else min(
            g_max, p.agc_target_dn / mean_e)
        self._fixed_pattern(np.random.default_rng([self.seed, 7]))

    # -- geometry and radiance ----------------------------------------------------------------
    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions (H·W, 3) in the camera and LiDAR frames, distortion included."""
        import cv2

        p = self.params
        v, u = np.mgrid[0 : p.height, 0 : p.width].astype(np.float64)
        pts = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
        und = cv2.undistortPoints(
            pts, p.camera_matrix, np.asarray(p.dist),
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10),
        ).reshape(-1, 2)
        d_cam = np.concatenate([und, np.ones((und.shape[0], 1))], axis=1)
        d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
        return d_cam, d_cam @ self.scene.R_cam_from_lidar

    def _render(self) -> None:
        import cv2

        p, scene = self.params, self.scene
        R, t = scene.R_cam_from_lidar, scene.t_cam_from_lidar_m
        origin = -R.T @ t
        d_cam, d = self.pixel_rays()
        tracer = Tracer(scene, seed=self.seed)
        first = tracer.cast(origin, d)
        S = surface_stokes(tracer, first, d, R)  # (3, N, 3)
        behind = tracer.behind(d, first)
        self._first_obj, self._behind_obj = first.obj, behind.obj
        depth = np.where(first.hit, first.t_m * d_cam[:, 2], np.nan)
        for j, pane in enumerate(scene.panes):
            m = np.flatnonzero(first.obj == len(scene.boxes) + j)
            if m.size == 0:
                continue
            dm = d[m]
            nrm = pane.normal
            cos_i = np.abs(dm @ nrm)[:, None]
            tau0 = internal_tau(np.asarray(pane.t_cam), pane.n_vis)
            A, B, C, Rs, Rp = _slab(cos_i, pane.n_vis, tau0)
            bh = Hits(behind.t_m[m], behind.obj[m], behind.normal[m], behind.point[m],
                      behind.cos_inc[m])
            Sb = surface_stokes(tracer, bh, dm, R)
            mirror = dm - 2 * (dm @ nrm)[:, None] * nrm[None, :]
            fh = tracer.cast(first.point[m] + mirror * 1e-4, mirror)
            Sf0 = surface_stokes(tracer, fh, mirror, R)[0]
            psi = _psi_s(dm, np.broadcast_to(nrm, dm.shape), R)[:, None]
            S1p, S2p = _rot(Sb[1], Sb[2], psi, +1)
            S0t = 0.5 * ((A + B) * Sb[0] + (A - B) * S1p)
            S1t = 0.5 * ((A - B) * Sb[0] + (A + B) * S1p)
            S2t = C * S2p
            S0 = S0t + 0.5 * (Rs + Rp) * Sf0
            S1s = S1t + 0.5 * (Rs - Rp) * Sf0
            S1o, S2o = _rot(S1s, S2t, psi, -1)
            S[0, m], S[1, m], S[2, m] = S0, S1o, S2o
        # Electrons per band for unit S0 at this light level, through the lens, on-axis.
        scale = (p.t_eq_s * p.pixel_area_um2 * np.asarray(p.eta_band) * scene.lux * p.t_lens
                 / (4 * p.f_number**2))
        cos_phi = d_cam[:, 2]
        r = np.hypot(*(np.stack([np.arange(p.width * p.height) % p.width - p.cx_px,
                                 np.arange(p.width * p.height) // p.width - p.cy_px])))
        r_norm = r / math.hypot(p.width / 2, p.height / 2)
        vig = cos_phi**4 * (1 - p.vignetting_r2 * r_norm**2)
        ku, D = p.k_u, np.asarray(p.pol_d)
        hw = (p.height, p.width)
        A0 = (S[0] * (scale * ku)).sum(axis=1) * vig
        A1 = (S[1] * (scale * ku * D)).sum(axis=1) * vig
        A2 = (S[2] * (scale * ku * D)).sum(axis=1) * vig
        open_e = (S[0] * scale).sum(axis=1) * vig
        ksz = 2 * max(1, math.ceil(3 * p.psf_sigma_px)) + 1

        def psf(a: np.ndarray) -> np.ndarray:
            img = a.reshape(hw).astype(np.float64)
            if p.psf_sigma_px <= 0:
                return img
            return cv2.GaussianBlur(img, (ksz, ksz), p.psf_sigma_px,
                                    borderType=cv2.BORDER_REFLECT)

        # Expected electrons at the analyzer: I(θ) = A0 + A1·cos2θ + A2·sin2θ.
        self.A = np.stack([psf(A0), psf(A1), psf(A2)])
        self.open_e = psf(open_e)
        self.depth_m = depth.reshape(hw)
        self.object_id = self._first_obj.reshape(hw)
        self.object_id_behind = self._behind_obj.reshape(hw)
        self.names = tracer.names

    def _fixed_pattern(self, rng: np.random.Generator) -> None:
        p = self.params
        hw = (p.height, p.width)
        dsnu = rng.lognormal(-p.dsnu_sigma_ln**2 / 2, p.dsnu_sigma_ln, hw)
        hot = rng.random(hw) < p.hot_fraction
        dsnu[hot] *= np.exp(rng.uniform(math.log(10), math.log(100), int(hot.sum())))
        self.dark_map_e = p.dark_e * dsnu
        self.prnu_map = 1 + p.prnu * rng.standard_normal(hw)
        self.column_e = p.column_e * rng.standard_normal(p.width)

    # -- frames -------------------------------------------------------------------------------
    def expected_electrons(self, fields: Sequence[FieldAngles]) -> np.ndarray:
        """Mean signal electrons (H, W) of a frame: even rows from field 1, odd from field 2."""
        out = np.empty(self.A.shape[1:])
        for parity, f in enumerate(fields):
            rows = slice(parity, None, 2)
            out[rows] = (self.A[0, rows] + self.A[1, rows] * f.mean_cos2
                         + self.A[2, rows] * f.mean_sin2)
        return out

    def _luma(self, a: np.ndarray) -> np.ndarray:
        """The card's horizontal luma low-pass (physics.md §1.6), the same for frames and truth."""
        import cv2

        kern = self.params.luma_kernel()
        if kern.size == 1:
            return a
        return cv2.filter2D(a, -1, kern[None, :], borderType=cv2.BORDER_REFLECT)

    def frame_dn(self, fields: Sequence[FieldAngles], *, noise: bool = True) -> np.ndarray:
        """One frame as the card delivers it: uint8 (H, W); or, with ``noise=False``, the float
        expected value of V (DN above black, before rounding and clipping)."""
        p, rng = self.params, self._rng
        g = self.gain_dn_per_e
        luma = self._luma
        if not noise:
            return luma(g * self.expected_electrons(fields))
        # Expected photo- and dark electrons with the PRNU applied, float32 (the noise dwarfs
        # its rounding); the constant parts were folded together once in _noisy_terms.
        e = self._shot_noise(fields, rng)
        # The optical-black clamp removes the mean dark level; its shot noise and DSNU remain.
        e += normal_f32(e.shape, rng, scale=p.read_e)
        e += self._column_f32  # the column pattern less the optical-black clamp's dark level
        e *= np.float32(g)
        v = np.minimum(e, np.float32(219.0 * p.white_clip), out=e)
        if p.gamma != 1.0:
            v = 219.0 * np.sign(v) * (np.abs(v) / 219.0) ** p.gamma
        v = luma(v)
        y = v + np.float32(p.black_dn)
        y += normal_f32(y.shape, rng, scale=p.adc_sigma_dn)
        return np.clip(np.rint(y, out=y), 1, 254, out=y).astype(np.uint8)

    def _shot_noise(self, fields: Sequence[FieldAngles], rng: np.random.Generator) -> np.ndarray:
        """Photo- and dark electrons drawn for one frame (H, W) float32. While the analyzer
        stands still, its second frame tables the CDF (``PoissonCdf``) for the frames after it.
        A frame of a new state (most of a move's frames differ) is drawn as
        :class:`PolarizedPart` (at night), or by ``poisson_f32`` (a strongly polarized scene,
        where the thinned events would be many)."""
        key = tuple((f.mean_cos2, f.mean_sin2) for f in fields)
        if self._shot is not None and self._shot[0] == key:
            return self._shot[1].draw(rng)
        B0, B1, B2 = self._noisy_terms()
        if self._last_key != key:
            if self._polarized is None:
                self._polarized = PolarizedPart.build(B0, B1, B2)
            if self._polarized.sparse:
                self._last_key, self._shot = key, None
                return self._polarized.draw(key, rng)
        lam = np.empty(B0.shape, np.float32)
        for parity, f in enumerate(fields):
            rows = slice(parity, None, 2)
            np.multiply(B1[rows], np.float32(f.mean_cos2), out=lam[rows])
            lam[rows] += B0[rows]
            lam[rows] += B2[rows] * np.float32(f.mean_sin2)
        np.maximum(lam, 0.0, out=lam)
        if self._last_key == key:
            self._shot = (key, PoissonCdf(lam))
            return self._shot[1].draw(rng)
        self._last_key, self._shot = key, None
        return poisson_f32(lam, rng)

    def _noisy_terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A0·PRNU + dark, A1·PRNU, A2·PRNU) as float32 (H, W), made on first use."""
        if self._noisy is None:
            p, pr = self.params, self.prnu_map
            self._noisy = ((self.A[0] * pr + self.dark_map_e).astype(np.float32),
                           (self.A[1] * pr).astype(np.float32),
                           (self.A[2] * pr).astype(np.float32))
            self._column_f32 = (self.column_e - p.dark_e).astype(np.float32)[None, :]
        return self._noisy

    def truth_arrays(self) -> dict[str, np.ndarray]:
        """Noise-free Stokes in DN (3, H, W) float32 [S0, S1, S2], DoP, AoP (degrees, camera
        convention), depth (camera z, m, NaN where no hit), object ids of the first surface and
        of the surface behind a pane (-1 = none)."""
        S = np.stack([self._luma(2 * self.gain_dn_per_e * a) for a in self.A]).astype(np.float32)
        with np.errstate(invalid="ignore", divide="ignore"):
            dop = np.where(S[0] > 0, np.hypot(S[1], S[2]) / S[0], 0.0)
        aop = np.degrees(0.5 * np.arctan2(S[2], S[1])) % 180.0
        return {"stokes_dn": S, "dop": dop.astype(np.float32), "aop_deg": aop.astype(np.float32),
                "depth_m": self.depth_m.astype(np.float32),
                "object_id": self.object_id.astype(np.int16),
                "object_id_behind": self.object_id_behind.astype(np.int16)}

    def intrinsics(self) -> dict[str, object]:
        p = self.params
        return {"K": p.camera_matrix.tolist(), "dist": list(p.dist), "size": [p.width, p.height],
                "model": "OpenCV pinhole + Brown-Conrady (k1, k2, p1, p2, k3)"}

    def make_frame(self, *, seq: int, t0_s: float, angle_at: AngleAt,
                   host_t0_ns: int, latency_s: float = 0.012) -> Frame:
        """The frame whose exposure starts at bench time ``t0_s``: image, host arrival time
        (``host_t0_ns`` + bench time of the second field's end + driver latency), sequence, and
        the angles swept per field in ``meta``."""
        plan = plan_frame(seq=seq, t0_s=t0_s, angle_at=angle_at, host_t0_ns=host_t0_ns,
                          latency_s=latency_s)
        return self.render_plan(plan)

    def render_plan(self, plan: FramePlan) -> Frame:
        return Frame(self.frame_dn(plan.fields), plan.t_ns, plan.seq, plan.meta)


@dataclass
class FramePlan:
    """What one frame needs from the bench: the angles of its two fields and its timestamps."""

    seq: int
    fields: list[FieldAngles]
    t_ns: int
    meta: dict[str, object]


def plan_frame(*, seq: int, t0_s: float, angle_at: AngleAt, host_t0_ns: int,
               latency_s: float = 0.012) -> FramePlan:
    """The exposure of frame ``seq`` starting at bench time ``t0_s`` (see ``make_frame``)."""
    fields = [field_angles(angle_at, t0_s), field_angles(angle_at, t0_s + FIELD_S)]
    t_ns = host_t0_ns + round((t0_s + FRAME_S + latency_s) * 1e9)
    meta: dict[str, object] = {
        "exposure_start_s": t0_s, "exposure_end_s": t0_s + FRAME_S,
        "angle_start_deg": fields[0].start_deg, "angle_end_deg": fields[1].end_deg,
        "fields": [[f.min_deg, f.max_deg] for f in fields],
        "moving": any(f.moving for f in fields),
    }
    return FramePlan(seq, fields, t_ns, meta)
