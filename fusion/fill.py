"""What the camera sees behind the glass: the target segmented inside the pane's image footprint.

The pane's visible corners (LiDAR frame) projected into the image bound its footprint; shrunk by
``margin_px`` it keeps clear of the frame, which the two sensors see from slightly different
places. Inside it, S0 (hot pixels removed by a 3 × 3 median, then a Gaussian of ``sigma_px``)
is compared with the background of its own row: behind a pane stand a far wall and a floor, each
level across a row but for the lens's fall-off, and the target stands clear of the pane's sides
(it may cover most of the row), so a straight line along the row, started through the row's two
ends and refitted around the target (:func:`row_background`), is the background. What stands in
front of the pane is first taken out of the footprint (:func:`less_nearer`). A pixel belongs to
the target where it departs from its row by more than ``k_sigma`` times the residual's robust
σ; the largest connected blob (after an opening and a closing) is the target.

Its lowest edge is found per column to a fraction of a pixel: the crossing, on the smoothed
column profile, of the level halfway between the target just above the blob's lowest pixel and
what lies just below it (a symmetric blur moves neither side of that level). A straight line is
fitted to the central 80 % of the columns (the blob's rounded corners left out).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from fusion.footedge import FootEdge

log = logging.getLogger(__name__)

CONTACT_GAP_PX = 12.0


@dataclass(frozen=True)
class TargetBlob:
    """The target as the camera sees it behind the pane.

    mask : (H, W) bool, the target's pixels.
    footprint : (H, W) bool, the pane's image footprint (shrunk by the margin).
    bottom_line : (2,) [a, b]: the lowest edge v = a·u + b, pixels.
    u_range : (u0, u1) columns of the edge's fit.
    bottom_rms_px : RMS of the edge samples about the line, pixels.
    bottom_n : columns that gave an edge sample.
    touches_bottom : the blob reaches the footprint's bottom (its floor contact is hidden).
    top_v : the blob's top row at its central columns (median), pixels.
    contrast : median |S0 − background| inside the blob over the residual's σ outside it.
    edge : the lowest edge measured on all Stokes planes (:mod:`fusion.footedge`), where the
        foot is in view; ``bottom_line`` and ``u_range`` are then its.
    """

    mask: np.ndarray
    footprint: np.ndarray
    bottom_line: np.ndarray
    u_range: tuple[int, int]
    bottom_rms_px: float
    bottom_n: int
    touches_bottom: bool
    top_v: float
    contrast: float
    edge: FootEdge | None = None


def footprint_mask(corners_uv: np.ndarray, size: tuple[int, int], *, margin_px: int = 6
                   ) -> np.ndarray:
    """(H, W) bool: inside the polygon ``corners_uv`` (4, 2), shrunk by ``margin_px``."""
    import cv2

    w, h = size
    m: np.ndarray = np.zeros((h, w), np.uint8)
    if not np.all(np.isfinite(corners_uv)):
        return m.astype(bool)
    cv2.fillPoly(m, [np.round(corners_uv).astype(np.int32)], 1)
    if margin_px > 0:
        m = cv2.erode(m, np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8))
    return m.astype(bool)


def less_nearer(footprint: np.ndarray, zbuffer_m: np.ndarray, pane_depth_m: float, *,
                in_front_m: float = 0.15, grow_px: int = 3) -> np.ndarray:
    """``footprint`` less the pixels where the LiDAR sees a surface nearer than the pane.

    Something standing in front of the glass (a cabinet beside a door) hides part of it from
    the camera; what the camera sees there is that surface, not what stands behind the pane,
    and no background along the row runs through it. ``zbuffer_m`` (H, W) is the projection's
    depth buffer (camera z, metres; the pane's own returns left out), ``pane_depth_m`` the
    pane's nearest camera depth: a pixel whose buffer is ``in_front_m`` nearer than that is
    taken out, grown by ``grow_px`` for the blur at the surface's outline.
    """
    import cv2

    near = footprint & (zbuffer_m < pane_depth_m - in_front_m)
    if not near.any():
        return footprint
    if grow_px > 0:
        k = np.ones((2 * grow_px + 1, 2 * grow_px + 1), np.uint8)
        near = cv2.dilate(near.astype(np.uint8), k).astype(bool)
    return footprint & ~near


def destripe(img: np.ndarray, *, width_px: int = 15) -> np.ndarray:
    """``img`` less its column offsets (the CCD's column pattern, the same in every frame): per
    column, the median over the rows of the image less its horizontal running mean."""
    import cv2

    a = np.nan_to_num(img).astype(np.float32)
    smooth = cv2.blur(a, (width_px, 1), borderType=cv2.BORDER_REFLECT)
    col = np.median(a - smooth, axis=0)
    return a - col[None, :]


def smooth_s0(s0: np.ndarray, *, sigma_px: float) -> np.ndarray:
    """S0 with column offsets and hot pixels removed (:func:`destripe`, 3 × 3 median) and a
    Gaussian of ``sigma_px``; float32."""
    import cv2

    a = cv2.medianBlur(destripe(s0), 3)
    k = 2 * int(np.ceil(3 * sigma_px)) + 1
    return cv2.GaussianBlur(a, (k, k), sigma_px)


def row_background(sm: np.ndarray, footprint: np.ndarray, *, passes: int = 3,
                   band_frac: float = 0.03, min_band_px: int = 6) -> np.ndarray:
    """(H, W) background: per row a straight line in u through the footprint's background.

    It starts at the line through the medians of the row's two ends (``band_frac`` of its
    footprint pixels at either side, at least ``min_band_px``): the target stands inside the
    pane, clear of its sides, but may cover most of the row (a cart as wide as the door), so
    the row's own median may be the target's level. The line is then refitted by least squares
    to the pixels within 2.5 σ of it, ``passes`` times, so the lens's fall-off toward the
    image's edge is followed while the target's pixels are left out. That σ is the image's
    noise (:func:`noise_sigma`), not the residual's spread: a target covering much of the
    footprint (door-cart-wide's cart, over a third of it) spreads the residual, and its
    pixels, 4 noise σ off the line, fell within 2.5 of those σ and drew the row's line onto
    the target.
    """
    w = sm.shape[1]
    n = footprint.sum(axis=1)
    u = np.arange(w, dtype=np.float64)[None, :]
    nb = np.maximum(np.round(band_frac * n), min_band_px).astype(int)
    m_l, u_l = _end_band(sm, footprint, nb, side=1)
    m_r, u_r = _end_band(sm, footprint, nb, side=-1)
    du = u_r - u_l
    two = np.isfinite(m_l) & np.isfinite(m_r) & (du > 0)
    b = np.where(two, (m_r - m_l) / np.where(two, du, 1.0), 0.0)
    a = np.where(two, m_l - b * u_l, np.where(np.isfinite(m_l), m_l, 0.0))
    sig = noise_sigma(sm, footprint)
    for _ in range(passes):
        bg = a[:, None] + b[:, None] * u
        res = sm - bg
        wgt = (footprint & (np.abs(res) <= 2.5 * max(sig, 1e-12))).astype(np.float64)
        s0, s1, s2 = wgt.sum(1), (wgt * u).sum(1), (wgt * u * u).sum(1)
        t0, t1 = (wgt * sm).sum(1), (wgt * u * sm).sum(1)
        det = s0 * s2 - s1 * s1
        ok = (s0 >= 10) & (np.abs(det) > 1e-9)
        a = np.where(ok, (s2 * t0 - s1 * t1) / np.where(ok, det, 1.0), a)
        b = np.where(ok, (s0 * t1 - s1 * t0) / np.where(ok, det, 1.0), b)
    return a[:, None] + b[:, None] * u


def noise_sigma(sm: np.ndarray, footprint: np.ndarray, *, lag_px: int = 30) -> float:
    """The noise σ of ``sm`` in ``footprint``: the robust spread of the differences between
    pixels ``lag_px`` apart along a row, over √2. At that lag the smoothing (σ ≤ 10 px) leaves
    them nearly independent, the background's slope adds little, and a target's pixels differ
    from each other no more than the noise does: only its outline's few pixels are outliers."""
    both = footprint[:, lag_px:] & footprint[:, :-lag_px]
    d = (sm[:, lag_px:] - sm[:, :-lag_px])[both]
    return 1.4826 * float(np.median(np.abs(d))) / np.sqrt(2) if d.size else 0.0


def _end_band(sm: np.ndarray, footprint: np.ndarray, nb: np.ndarray, *, side: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """(H,) per row the median of ``sm`` over the ``nb`` footprint pixels at the row's left
    (``side`` 1) or right (−1) end, and their mean column; NaN where the row has none."""
    h, w = sm.shape
    has = np.asarray(footprint.any(axis=1), bool)
    if side > 0:
        first = np.argmax(footprint, axis=1)
    else:
        first = w - 1 - np.argmax(footprint[:, ::-1], axis=1)
    k = np.arange(int(nb.max()) if nb.size else 0)
    cols = np.clip(first[:, None] + side * k[None, :], 0, w - 1)
    rows = np.arange(h)[:, None]
    ok = has[:, None] & (k[None, :] < nb[:, None]) & footprint[rows, cols]
    cnt = ok.sum(axis=1)
    srt = np.sort(np.where(ok, sm[rows, cols], np.inf), axis=1)
    lo = np.take_along_axis(srt, np.maximum((cnt - 1) // 2, 0)[:, None], axis=1)[:, 0]
    hi = np.take_along_axis(srt, np.minimum(cnt // 2, max(k.size - 1, 0))[:, None], axis=1)[:, 0]
    med = np.where(cnt > 0, 0.5 * (lo + hi), np.nan)
    u_mean = np.where(cnt > 0, (ok * cols).sum(axis=1) / np.maximum(cnt, 1), np.nan)
    return med, u_mean


def segment_target(s0: np.ndarray, footprint: np.ndarray, *, sigma_px: float = 3.0,
                   k_sigma: float = 4.0, min_area_px: int = 400) -> TargetBlob | None:
    """The target blob in ``footprint`` of the S0 image (H, W), or None when none stands out."""
    import cv2

    if s0.shape != footprint.shape:
        raise ValueError(f"s0 {s0.shape} and footprint {footprint.shape} differ in shape")
    rows = np.flatnonzero(footprint.any(axis=1))
    if rows.size < 10:
        return None
    sm = smooth_s0(s0, sigma_px=sigma_px).astype(np.float64)
    bg = row_background(sm, footprint)
    res = np.where(footprint, sm - bg, 0.0)
    sig = 1.4826 * float(np.median(np.abs(res[footprint])))
    if not sig > 0:
        return None
    # Hysteresis: a blob is seeded where S0 departs by k_sigma·σ and grows through pixels
    # departing by half that, so a weak part of the target (its foot against the floor) stays.
    strong = (np.abs(res) > k_sigma * sig) & footprint
    weak = (np.abs(res) > 0.5 * k_sigma * sig) & footprint
    n_w, lab_w = cv2.connectedComponents(weak.astype(np.uint8), connectivity=8)
    seeded = np.zeros(n_w, bool)
    seeded[np.unique(lab_w[strong])] = True
    seeded[0] = False
    cand = seeded[lab_w]
    ker = np.ones((5, 5), np.uint8)
    cand8 = cv2.morphologyEx(cand.astype(np.uint8), cv2.MORPH_OPEN, ker)
    cand8 = cv2.morphologyEx(cand8, cv2.MORPH_CLOSE, ker)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(cand8, connectivity=8)
    if n <= 1:
        return None
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[big, cv2.CC_STAT_AREA] < min_area_px:
        return None
    mask = labels == big
    contrast = float(np.median(np.abs(res[mask])) / _sigma_outside(res, footprint, mask, sig))
    return _edges(sm, mask, footprint, contrast)


def _sigma_outside(res: np.ndarray, footprint: np.ndarray, mask: np.ndarray, sig: float, *,
                   grow_px: int = 6, min_px: int = 1000) -> float:
    """The residual's robust σ in ``footprint`` outside ``mask`` grown by ``grow_px`` (its
    blurred outline), at most ``sig`` (the whole footprint's): a target covering much of the
    footprint spreads the whole's residual, and its contrast measured in that σ is too low
    (door-cart-wide at 10⁻³ lx, 25 frames, seed 1, 6 px: 3.3 σ, against the rest 3.8 σ)."""
    import cv2

    k = np.ones((2 * grow_px + 1, 2 * grow_px + 1), np.uint8)
    out = footprint & ~cv2.dilate(mask.astype(np.uint8), k).astype(bool)
    if out.sum() < min_px:
        return sig
    return min(sig, 1.4826 * float(np.median(np.abs(res[out]))))


def inner_columns(mask: np.ndarray) -> tuple[int, int]:
    """The first and last of the central 80 % of the columns ``mask`` (H, W) covers (its
    rounded corners left out)."""
    cols = np.flatnonzero(mask.any(axis=0))
    c0, c1 = int(cols[0]), int(cols[-1])
    span = c1 - c0
    return c0 + int(0.1 * span), c1 - int(0.1 * span)


def _edges(sm: np.ndarray, mask: np.ndarray, footprint: np.ndarray, contrast: float
           ) -> TargetBlob | None:
    i0, i1 = inner_columns(mask)
    inner = np.arange(i0, i1 + 1)
    h = mask.shape[0]
    us, vs, gaps = [], [], []
    for u in inner:
        rows = np.flatnonzero(mask[:, u])
        if rows.size == 0:
            continue
        vb = int(rows[-1])
        fp_rows = np.flatnonzero(footprint[:, u])
        if fp_rows.size:
            gaps.append(fp_rows[-1] - vb)
        lo, hi = max(vb - 12, 0), min(vb + 13, h)
        prof = sm[lo:hi, u]
        inside = np.median(sm[max(vb - 12, 0):max(vb - 5, 1), u])
        below = sm[min(vb + 6, h - 1):min(vb + 13, h), u]
        if below.size == 0:
            continue
        mid = 0.5 * (inside + float(np.median(below)))
        v = _crossing(prof, mid, vb - lo)
        if v is not None:
            us.append(u)
            vs.append(lo + v)
    if len(us) < 5:
        return None
    U, V = np.asarray(us, float), np.asarray(vs, float)
    line = np.polyfit(U, V, 1)
    for _ in range(2):
        r = V - np.polyval(line, U)
        keep = np.abs(r) <= max(3 * 1.4826 * float(np.median(np.abs(r))), 0.5)
        line = np.polyfit(U[keep], V[keep], 1)
    rms = float(np.sqrt(np.mean((V[keep] - np.polyval(line, U[keep])) ** 2)))
    top = [np.flatnonzero(mask[:, u])[0] for u in inner if mask[:, u].any()]
    # Its foot is hidden when less than CONTACT_GAP_PX of the pane's footprint shows below it:
    # the frame or sill cuts it off (the footprint's corners are good to a few pixels only).
    touches = not gaps or float(np.median(gaps)) < CONTACT_GAP_PX
    return TargetBlob(mask, footprint, line, (int(inner[0]), int(inner[-1])), rms,
                      int(keep.sum()), touches, float(np.median(top)), contrast)


def _crossing(prof: np.ndarray, level: float, near: int) -> float | None:
    """Sub-pixel index where ``prof`` crosses ``level``, the crossing nearest ``near``."""
    s = np.sign(prof - level)
    idx = np.flatnonzero(s[:-1] * s[1:] < 0)
    if idx.size == 0:
        return None
    i = int(idx[np.argmin(np.abs(idx - near))])
    a, b = prof[i], prof[i + 1]
    return i + float((level - a) / (b - a))


def find_target(stokes: np.ndarray, footprint: np.ndarray, *,
                sigmas_px: tuple[float, ...] = (3.0, 6.0, 10.0), min_contrast: float = 6.0,
                max_edge_rms_px: float = 2.0, min_foot_contrast: float = 3.5,
                min_foot_snr: float = 3.0, max_foot_sigma_px: float = 4.0,
                why: list[str] | None = None) -> TargetBlob | None:
    """The target in the Stokes image (3, H, W), at the least smoothing that gives a clean one.

    A blob is segmented in S0 (:func:`segment_target`). Where it reaches the footprint's bottom
    (its foot hidden) it must have a contrast of ``min_contrast`` σ and a lowest edge straight
    to ``max_edge_rms_px``. Where its foot may be in view the blob need only stand out by
    ``min_foot_contrast`` σ: its lowest edge is then measured on all three planes
    (:func:`fusion.footedge.foot_edge`) and must be a step of ``min_foot_snr`` times its
    standard error, its row known to ``max_foot_sigma_px``. (At 10⁻³ lx a few frames per
    angle leave the target under the noise at 3 px; more blur finds it.) Each smoothing
    tried and refused appends its reason to ``why``.

    The gates, as measured on glass-door and on the same room with nothing behind the door
    (``sim/scenes/door-empty.json``; 10⁻³ lx × 25 frames per angle seeds 0–9, 10⁻² × 25 and
    10⁻³ × 100 seeds 0–4). No one gate tells a target from the empty room. Its blobs with
    floor below them stand out by up to 3.6 σ at 10⁻³ lx and 5.7 σ at 10⁻² lx, the cart's at
    10⁻³ lx, 25 frames, by 2.5 σ at the least; some of the empty room's have a real step
    below them (the floor meeting the far wall; one 74 × its error, its row known to 0.3 px),
    others a wide one (a row known to 12.8 px, the step 9.9 × its error). Together the three
    refuse every one of them: none of the 20 empty sessions gives a target at these gates
    (the nearest, at 10⁻² lx, a blob of 3.05 σ with that 74 σ step), nor at the 4 σ and 4 of
    before. With them glass-door at 10⁻³ lx, 25 frames is ranged on all ten seeds, nine within
    2σ; at 4 σ and 4 it was six, five within 2σ. Since the rows' background is refitted within
    noise σ and a blob's contrast is measured against the residual outside it, glass-door at
    10⁻³ lx, 25 frames is ranged within 2σ on all ten seeds, door-cart-wide (a cart over a
    third of the footprint) on seeds 0–2 of 0–3 (seed 3 refused: its foot's row known to
    10 px), and door-empty still gives no target on seeds 0–9 at 10⁻² and 10⁻³ lx, 25 frames
    (its blobs: 4.2 σ at the most, every one refused by the foot's gates).
    """
    from fusion.footedge import foot_edge

    if stokes.ndim != 3 or stokes.shape[0] != 3:
        raise ValueError(f"stokes must be (3, H, W), got {stokes.shape}")
    for sigma in sigmas_px:
        blob = segment_target(stokes[0], footprint, sigma_px=sigma)
        if blob is None:
            _refuse(why, f"smoothing {sigma:g} px: nothing stands out behind the pane")
            continue
        if blob.touches_bottom:
            if blob.contrast >= min_contrast and blob.bottom_rms_px <= max_edge_rms_px:
                return blob
            _refuse(why, f"smoothing {sigma:g} px: a blob of contrast {blob.contrast:.1f} σ, "
                    f"lowest edge straight to {blob.bottom_rms_px:.1f} px")
            continue
        if blob.contrast < min_foot_contrast:
            _refuse(why, f"smoothing {sigma:g} px: a blob of contrast {blob.contrast:.1f} σ only")
            continue
        u_mid = 0.5 * (blob.u_range[0] + blob.u_range[1])
        e = foot_edge(stokes, footprint, blob.mask, float(np.polyval(blob.bottom_line, u_mid)))
        if e is None or e.snr < min_foot_snr:
            _refuse(why, f"smoothing {sigma:g} px: no step at the target's foot"
                    + ("" if e is None else f" (the step is {e.snr:.1f} × its error)"))
            continue
        u_mid = 0.5 * (e.u_range[0] + e.u_range[1])
        if e.sigma_v_px(u_mid) > max_foot_sigma_px:
            _refuse(why, f"smoothing {sigma:g} px: the foot's row known to "
                    f"{e.sigma_v_px(u_mid):.1f} px only (the step is {e.snr:.1f} × its error)")
            continue
        fp_rows = np.flatnonzero(footprint[:, int(u_mid)])
        gap = float(fp_rows[-1] - np.polyval(e.line, u_mid)) if fp_rows.size else 0.0
        return replace(blob, bottom_line=e.line, u_range=e.u_range,
                       bottom_rms_px=e.rms_px, bottom_n=int(e.u_groups.size),
                       touches_bottom=gap < CONTACT_GAP_PX, edge=e)
    return None


def _refuse(why: list[str] | None, reason: str) -> None:
    log.info("%s", reason)
    if why is not None:
        why.append(reason)


def image_points(blob: TargetBlob, *, step_px: int = 4) -> np.ndarray:
    """(M, 2) pixel coordinates (u, v) of the blob, every ``step_px`` pixels."""
    v, u = np.nonzero(blob.mask[::step_px, ::step_px])
    return np.column_stack([u * step_px, v * step_px]).astype(np.float64)
