"""The target's lowest edge measured on all three Stokes planes, with a σ from the data.

At 10⁻³ lx the cart's foot stands against a floor only a little brighter than itself in S0
(0.5 DN against a per-pixel noise of 3 DN, most of it fixed pattern that averaging frames does
not remove), but the floor behind the glass reflects polarized light (S1 ≈ 0.2 DN there, the
cart ≈ 0) and S1, S2 carry no fixed pattern (it is the same in all four exposures and cancels).
The planes' contrasts across the edge are combined as Fisher's linear discriminant: each plane,
weighted by its step between the bands just above and below the edge over its noise variance,
gives the one image in which the step is largest against its noise.
(S1 and S2 are used, not DoP: the measured DoP is biased upward by noise, physics.md §2.8,
while S1 and S2 are unbiased and linear in the light.)

The edge is located on that image column group by column group: the step's position inside a
window [A, B] is A plus the sum of the profile normalised between the levels above and below it
(the area under an ideal blurred step; linear in the data, so unbiased under any symmetric blur
and with no choice among noise crossings). A line through the groups' positions is the edge;
its σ comes from their scatter about it (with the Student-t factor for few groups), so it grows
with the noise at whatever light and frame count the session was taken.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fusion.fill import destripe

log = logging.getLogger(__name__)

# Two-sided 95 % Student-t quantiles over 1.96, by degrees of freedom: the σ from few groups'
# scatter is itself uncertain, and a σ meant for a 2σ interval must cover that.
_T_OVER_Z = {1: 6.48, 2: 2.19, 3: 1.62, 4: 1.42, 5: 1.31, 6: 1.25, 7: 1.21, 8: 1.18, 9: 1.15,
             10: 1.14}


@dataclass(frozen=True)
class FootEdge:
    """The lowest edge v = a·u + b with its covariance.

    line : (2,) [a, b], pixels. cov : (2, 2) covariance of [a, b], px² (t-inflated).
    u_range : (u0, u1) the columns measured: the inner 80 % of the target's body.
    u_groups, v_groups : (G,) the column groups' centres and edge rows, pixels.
    rms_px : the groups' RMS about the line, pixels.
    weights : (3,) Fisher weights of S0, S1, S2 (1/DN). snr : the step over its standard
    error, from the column groups' own steps (a t statistic, G − 1 degrees of freedom).
    """

    line: np.ndarray
    cov: np.ndarray
    u_range: tuple[int, int]
    u_groups: np.ndarray
    v_groups: np.ndarray
    rms_px: float
    weights: np.ndarray
    snr: float

    @property
    def slope_dropped(self) -> bool:
        """The slope was too noisy to keep: the line is level, its slope's variance 0 (how
        :func:`_edge_line` gives it)."""
        return bool(self.cov[0, 0] == 0.0)

    def sigma_v_px(self, u: float) -> float:
        """σ of the edge row at column ``u``, pixels."""
        x = np.array([u, 1.0])
        return float(np.sqrt(max(x @ self.cov @ x, 0.0)))


def _planes(stokes: np.ndarray, *, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(3, H, W) planes smoothed (column offsets and, in S0, hot pixels removed first), and
    each plane's per-pixel noise σ (from the spread of neighbouring pixels' differences)."""
    import cv2

    k = 2 * int(np.ceil(3 * sigma_px)) + 1
    out, sig = [], []
    for c in range(3):
        a = destripe(stokes[c])
        d = (a[::3, 1:] - a[::3, :-1]).ravel()  # every third row: enough for a spread
        sig.append(1.4826 * float(np.median(np.abs(d - np.median(d)))) / np.sqrt(2.0))
        if c == 0:
            a = cv2.medianBlur(a, 3)  # hot pixels: the same in every exposure, S0 only
        out.append(cv2.GaussianBlur(a, (k, k), sigma_px).astype(np.float64))
    return np.stack(out), np.asarray(sig)


def _bands(prof: np.ndarray, v: float, *, gap_px: int, band_px: int
           ) -> tuple[np.ndarray, np.ndarray] | None:
    """Means of ``prof`` (..., H) over the band above and the band below row ``v``."""
    i = round(v)
    if i - gap_px - band_px < 0 or i + gap_px + band_px > prof.shape[-1]:
        return None
    return (prof[..., i - gap_px - band_px:i - gap_px].mean(axis=-1),
            prof[..., i + gap_px:i + gap_px + band_px].mean(axis=-1))


def step_fit(prof: np.ndarray, v: float, *, reach_px: int, blur_px: float,
             margin_px: int = 6, step_px: float = 0.25, sign: int = 0
             ) -> tuple[float, float, float] | None:
    """(row, its σ, the step's size over its σ) of the step in ``prof`` (H,) within
    ``reach_px`` of ``v``; with ``sign`` +1 (−1) only a step down (up) from the rows above
    to the rows below counts, 0 either.

    Least squares of a + b·(r − v) + c·L(e − r) over the window, L the step blurred by
    ``blur_px`` (a logistic close to the normal CDF: a hard step's residual has kinks at the
    pixels' borders, where the best position sticks), at edge positions e ``step_px`` apart,
    the best (searched over whole pixels, then within one) refined by a parabola through its
    neighbours' residuals. A symmetric blur moves
    the best position by nothing, and the window reaches far enough that the guess does not
    pull the answer toward itself. σ is the least-squares one, the residual's variance
    scaled by its own correlation along the rows (the planes are smoothed).
    """
    c0 = round(v)
    lo, hi = c0 - reach_px, c0 + reach_px
    if lo < 0 or hi > prof.size:
        return None
    r = np.arange(lo, hi, dtype=np.float64)
    y = prof[lo:hi]
    k_l = 1.702 / blur_px
    x = r - v
    yy, sy, sxy = float(y @ y), float(y.sum()), float(x @ y)

    def sse_at(cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        L = 1.0 / (1.0 + np.exp(-k_l * (cand[:, None] - r[None, :])))  # (C, n)
        # The normal equations of [1, x, L] for every candidate at once (the first two
        # columns are the same for all), and SSE = y·y − coef·Xᵀy.
        XtX = np.empty((cand.size, 3, 3))
        XtX[:, 0, 0], XtX[:, 0, 1], XtX[:, 1, 1] = r.size, x.sum(), x @ x
        XtX[:, 0, 2], XtX[:, 1, 2] = L.sum(axis=1), L @ x
        XtX[:, 2, 2] = np.einsum("cn,cn->c", L, L)
        XtX[:, 1, 0], XtX[:, 2, 0], XtX[:, 2, 1] = XtX[:, 0, 1], XtX[:, 0, 2], XtX[:, 1, 2]
        Xty = np.column_stack([np.full(cand.size, sy), np.full(cand.size, sxy), L @ y])
        coef = np.linalg.solve(XtX, Xty[:, :, None])[:, :, 0]
        sse = yy - np.einsum("ci,ci->c", coef, Xty)
        if sign:  # a step of the wrong sense is no candidate (its fit is a noise dip)
            sse = np.where(sign * coef[:, 2] > 0, sse, np.inf)
        return sse, coef

    # Whole pixels first, then ``step_px`` within a pixel of the best.
    coarse = np.arange(lo + margin_px, hi - margin_px, 1.0)
    if coarse.size == 0:
        return None
    sse_c = sse_at(coarse)[0]
    if not np.isfinite(sse_c).any():
        return None
    best = float(coarse[int(np.argmin(sse_c))])
    cand = np.arange(max(best - 1.0, lo + margin_px), min(best + 1.0, hi - margin_px) + 1e-9,
                     step_px)
    sse, coef = sse_at(cand)
    k = int(np.argmin(sse))
    e = float(cand[k])
    if 0 < k < cand.size - 1 and np.isfinite(sse[k - 1]) and np.isfinite(sse[k + 1]):
        den = sse[k - 1] - 2 * sse[k] + sse[k + 1]
        if den > 0:
            e += 0.5 * step_px * float(sse[k - 1] - sse[k + 1]) / den
    lg = 1.0 / (1.0 + np.exp(-k_l * (e - r)))
    J = np.column_stack([np.ones_like(r), r - v, lg, coef[k, 2] * k_l * lg * (1 - lg)])
    fit, *_ = np.linalg.lstsq(J[:, :3], y, rcond=None)
    res = y - J[:, :3] @ fit
    var = float(res @ res) / max(r.size - 4, 1)
    lags = range(1, int(np.ceil(3 * blur_px)) + 1)
    rho = [float(res[:-m] @ res[m:]) / max(float(res @ res), 1e-30) for m in lags]
    kappa = max(1.0 + 2.0 * sum(max(q, 0.0) for q in rho), 1.0)
    try:
        cov = np.linalg.inv(J.T @ J) * var * kappa
    except np.linalg.LinAlgError:
        return None
    c_sigma = abs(float(fit[2])) / max(float(np.sqrt(max(cov[2, 2], 0.0))), 1e-30)
    return e, float(np.sqrt(max(cov[3, 3], 0.0))), c_sigma


def _jackknife(groups: np.ndarray,
               fit: Callable[[np.ndarray], tuple[float, float, float] | None]
               ) -> tuple[float, float, int] | None:
    """(estimate from all groups, its σ, the replicates' count) of ``fit`` on the mean of the
    rows of ``groups`` (G, H): the larger of the delete-one jackknife's σ (Student-t
    inflated) and the fit's own least-squares σ. The jackknife sees whatever noise there is
    but, for a statistic found by a search, can see too little; the least-squares σ assumes
    the noise's form but not its size."""
    full = fit(groups.mean(axis=0))
    if full is None:
        return None
    n = groups.shape[0]
    reps = [fit((groups.sum(axis=0) - groups[i]) / (n - 1)) for i in range(n)]
    ok = np.array([x[0] for x in reps if x is not None])
    if ok.size < n - 1:
        return None
    sd = float(np.sqrt((ok.size - 1) / ok.size * np.sum((ok - ok.mean()) ** 2)))
    return full[0], max(sd * _T_OVER_Z.get(ok.size - 1, 1.1), full[1]), int(ok.size)


def foot_edge(stokes: np.ndarray, footprint: np.ndarray, mask: np.ndarray,
              v_guess: float, *, n_groups: int = 8,
              sigma_px: float = 2.0, band_px: int = 20, gap_px: int = 4, reach_px: int = 24,
              search_px: int = 30) -> FootEdge | None:
    """Measure the lowest edge of the target ``mask`` on the Stokes image (module docstring).

    Parameters
    ----------
    stokes : (3, H, W) S0, S1, S2, DN.
    footprint : (H, W) bool, the pane's image footprint; mask : (H, W) bool, the target blob.
    v_guess : the edge's row from the blob's outline, pixels; the step is searched from
        ``search_px``/2 above it down to the footprint's bottom.

    Returns None when the edge cannot be measured (too few columns, no step).
    """
    if stokes.ndim != 3 or stokes.shape[0] != 3 or stokes.shape[1:] != footprint.shape:
        raise ValueError(f"stokes {stokes.shape}: expected (3, {footprint.shape[0]}, "
                         f"{footprint.shape[1]})")
    body = _body_columns(mask)
    if body is None or body[1] - body[0] < 2 * n_groups:
        return None
    u0, u1 = body
    # Only the measured columns are smoothed (and a margin for the smoothing's reach).
    c0 = max(u0 - 3 * int(np.ceil(sigma_px)) - 8, 0)
    planes, sig = _planes(stokes[:, :, c0:u1 + 3 * int(np.ceil(sigma_px)) + 9],
                          sigma_px=sigma_px)
    if not np.all(sig > 0):
        return None
    inner = planes[:, :, u0 - c0:u1 - c0 + 1]
    prof = inner.mean(axis=2)  # (3, H): the planes' mean profiles over the inner columns
    fp_rows = np.flatnonzero(footprint[:, u0:u1 + 1].all(axis=1))
    if fp_rows.size == 0:
        return None
    lo = max(int(v_guess) - search_px // 2, int(fp_rows[0]) + gap_px + band_px)
    hi = int(fp_rows[-1]) - gap_px - band_px
    # The step: first where the planes together change most (each over its noise, sign
    # free), then Fisher's weights from that step and the step again on the weighted profile.
    v = _best_step(prof / sig[:, None], lo=lo, hi=hi, gap_px=gap_px, band_px=band_px)
    w = np.zeros(3)
    for _ in range(2):
        lv = _bands(prof, v, gap_px=gap_px, band_px=band_px)
        if lv is None:
            return None
        delta = lv[0] - lv[1]
        w = delta / sig ** 2
        v = _best_step((w @ prof)[None], lo=int(v) - 6, hi=int(v) + 7, gap_px=gap_px,
                       band_px=band_px)
    g_img = np.tensordot(w, inner, axes=1)  # (H, n), target above > below
    groups = np.array_split(np.arange(g_img.shape[1]), n_groups)
    # The step's significance from the column groups' own steps (their spread holds whatever
    # noise there is, correlated along the rows or not).
    g_prof = np.stack([g_img[:, idx].mean(axis=1) for idx in groups])  # (G, H)
    lv_g = _bands(g_prof, v, gap_px=gap_px, band_px=band_px)
    if lv_g is None:
        return None
    d_g = lv_g[0] - lv_g[1]
    t_step = float(np.mean(d_g) / max(np.std(d_g, ddof=1) / np.sqrt(d_g.size), 1e-12))
    # The planes' blur: the smoothing here on the optics' and the filter's ≈ 1.5 px.
    U, line, cov = _edge_line(g_prof, groups, u0, v, reach_px=reach_px,
                              blur_px=float(np.hypot(sigma_px, 1.5)))
    if line is None:
        return None
    log.debug("foot edge: v %.2f, σ(b) %.2f px, slope %.4f, weights %s, step %.1f σ",
              v, float(np.sqrt(cov[1, 1])), line[0], np.round(w, 3), t_step)
    V = np.polyval(line, U)
    rms = float(np.sqrt(cov[1, 1]))
    return FootEdge(line, cov, (u0, u1), U, V, rms, w, t_step)


def _edge_line(g_prof: np.ndarray, groups: list[np.ndarray], u0: int, v: float, *,
               reach_px: int, blur_px: float) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(the groups' centre columns, the edge line [a, b] or None, its covariance).

    The step is fitted on the mean profile of all the column groups, not on each (one
    group's step is lost in its noise at 10⁻³ lx; the whole width's is not), and its σ is the
    delete-one-group jackknife's, Student-t inflated. The slope from the two halves' steps
    is kept where it is at least twice its σ; under that the line is level (a slope's noise
    tilts the line, and the nearest point of a tilted line is nearer than the truth).
    """
    uc = np.array([u0 + float(np.mean(idx)) for idx in groups])
    nothing = (uc, None, np.zeros((2, 2)))

    def fit(p: np.ndarray) -> tuple[float, float, float] | None:
        # The weights make the target above brighter than the floor below: a step down.
        return step_fit(p, v, reach_px=reach_px, blur_px=blur_px, sign=1)

    whole = _jackknife(g_prof, fit)
    if whole is None:
        return nothing
    b, sd_b, _ = whole
    h = len(groups) // 2
    left, right = _jackknife(g_prof[:h], fit), _jackknife(g_prof[h:], fit)
    if left is not None and right is not None:
        du = float(np.mean(uc[h:]) - np.mean(uc[:h]))
        a = (right[0] - left[0]) / du
        sd_a = float(np.hypot(left[1], right[1])) / du
        if abs(a) >= 2 * sd_a:
            um = float(np.mean(uc))
            # b is the level at the mean column: there a and b are independent.
            cov = np.array([[sd_a ** 2, -um * sd_a ** 2],
                            [-um * sd_a ** 2, sd_b ** 2 + um ** 2 * sd_a ** 2]])
            return uc, np.array([a, b - a * um]), cov
    cov = np.zeros((2, 2))
    cov[1, 1] = sd_b ** 2
    return uc, np.array([0.0, b]), cov


def _body_columns(mask: np.ndarray) -> tuple[int, int] | None:
    """The inner 80 % of the columns the blob fills in most of the upper half of its rows.
    At low light the outline's lower part, against the floor, is ragged and leaks; its upper
    part, against the far wall, is where the target stands out most."""
    rows = np.flatnonzero(mask.any(axis=1))
    top, bot = int(rows[0]), int(rows[-1])
    upper = mask[top:top + max((bot - top) // 2, 1)]
    full = np.flatnonzero(upper.mean(axis=0) >= 0.5)
    if full.size < 10:
        return None
    c0, c1 = int(full[0]), int(full[-1])
    span = c1 - c0
    return c0 + int(0.1 * span), c1 - int(0.1 * span)


def _best_step(g: np.ndarray, *, lo: int, hi: int, gap_px: int, band_px: int) -> float:
    """The row in [lo, hi) where the profiles ``g`` (P, H) differ most, summed in square,
    between the band above it and the band below (each ``gap_px`` away)."""
    c = np.concatenate([np.zeros((g.shape[0], 1)), np.cumsum(g, axis=1)], axis=1)
    lo = max(lo, gap_px + band_px)
    hi = min(hi, g.shape[1] - gap_px - band_px)
    if hi <= lo:
        return float(lo)
    rows = np.arange(lo, hi)
    above = (c[:, rows - gap_px] - c[:, rows - gap_px - band_px]) / band_px
    below = (c[:, rows + gap_px + band_px] - c[:, rows + gap_px]) / band_px
    return float(rows[int(np.argmax(np.sum((above - below) ** 2, axis=0)))])
