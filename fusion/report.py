"""The fused session as one self-contained HTML page a person reads (figures drawn with OpenCV,
embedded as PNG data URIs): the four exposures; S0, DoP and AoP in pseudo-colour with colour
bars; the paper's Canny edge map; the LiDAR points projected on the image with the pane's
outline and the target's lowest edge; a top view of the cloud, the filled zone and the target;
histograms of the residuals (pane plane, floor plane, accumulated ranges).

:func:`render_html` returns the page as a string; writing it is the caller's business.
"""

from __future__ import annotations

import base64
import html
import math
from typing import Any

import numpy as np

from fusion.paperpolar import PAPER_POLAR
from fusion.pipeline import FuseResult
from fusion.projection import colour_map_rgb, normalise, polar_rgb
from fusion.ranging import BOUNDS

_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX
# Where a scorer may put its truth panel (``polarfuse sim score`` does).
TRUTH_PANEL_MARK = "<!--truth-panel-->"


def _png(rgb: np.ndarray) -> str:
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("could not encode a figure as PNG")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _grey(img: np.ndarray) -> np.ndarray:
    g = (normalise(img) * 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def _text(img: np.ndarray, s: str, xy: tuple[int, int], *, scale: float = 0.45,
          colour: tuple[int, int, int] = (20, 20, 20)) -> None:
    import cv2

    cv2.putText(img, s, xy, _FONT, scale, colour, 1, cv2.LINE_AA)


def _colour_bar(rgb: np.ndarray, lo: float, hi: float, label: str, *, hue: bool = False
                ) -> np.ndarray:
    """``rgb`` with a vertical colour bar and its scale to the right."""
    h = rgb.shape[0]
    ramp = np.linspace(hi, lo, h)[:, None].repeat(18, axis=1)
    bar = polar_rgb(None, None, ramp) if hue else colour_map_rgb(ramp, lo=lo, hi=hi)
    pad = np.full((h, 70, 3), 255, np.uint8)
    for k in range(5):
        y = round(k * (h - 1) / 4)
        _text(pad, f"{hi - k * (hi - lo) / 4:.3g}", (4, min(max(y + 5, 12), h - 3)))
    _text(pad, label, (4, 3 * h // 8 + 5), scale=0.4, colour=(90, 90, 90))  # between ticks
    return np.concatenate([rgb, np.full((h, 4, 3), 255, np.uint8), bar, pad], axis=1)


def _projected(res: FuseResult) -> np.ndarray:
    """S0 with the LiDAR points (coloured by depth; red: in view but hidden), the pane's outline
    and the target's lowest edge."""
    import cv2

    img = _grey(res.stokes[0])
    p = res.projection
    seen = p.visible
    pane = np.isin(res.cloud.slot, res.glass.pane_slots)
    hidden = p.in_image & ~p.visible & ~pane
    depth = p.depth_m[seen]
    cols = colour_map_rgb(depth[None, :], lo=float(np.percentile(depth, 2)) if depth.size else 0,
                          hi=float(np.percentile(depth, 98)) if depth.size else 1)[0]
    for (u, v), c in zip(p.uv_px[seen], cols, strict=True):
        cv2.circle(img, (int(u), int(v)), 1, tuple(int(x) for x in c), -1)
    for u, v in p.uv_px[hidden]:
        cv2.circle(img, (int(u), int(v)), 2, (255, 0, 255), -1)
    if np.all(np.isfinite(res.corners_uv)):
        cv2.polylines(img, [np.round(res.corners_uv).astype(np.int32)], True, (0, 120, 255), 2)
    if res.blob is not None:
        u0, u1 = res.blob.u_range
        a, b = res.blob.bottom_line
        cv2.line(img, (u0, round(a * u0 + b)), (u1, round(a * u1 + b)),
                 (255, 200, 0), 2)
    return img


def _top_view(res: FuseResult, *, size: int = 560) -> np.ndarray:
    """X–Y plane from above: LiDAR points (grey), the pane (blue), its blind zone's edges, the
    image-derived points (orange), the target's range or interval (green)."""
    import cv2

    img = np.full((size, size, 3), 255, np.uint8)
    xyz = res.cloud.xyz_m
    keep = (xyz[:, 2] > -1.1) & (xyz[:, 2] < 1.5)  # leave the floor and ceiling out
    span_y = 8.0
    x0, y0 = -span_y / 2, 0.0
    sc = (size - 40) / span_y

    def px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.column_stack([20 + (x - x0) * sc, size - 20 - (y - y0) * sc]).astype(np.int32)

    for q in px(xyz[keep, 0], xyz[keep, 1]):
        if 0 <= q[0] < size and 0 <= q[1] < size:
            img[q[1], q[0]] = (150, 150, 150)
    for k in range(0, 9):
        y = size - 20 - int(k * sc)
        cv2.line(img, (14, y), (20, y), (0, 0, 0), 1)
        _text(img, f"{k} m", (24, y + 4), scale=0.35)
    o = px(np.array([0.0]), np.array([0.0]))[0]
    c = res.glass.corners_lidar
    for corner in (c[0], c[1]):  # the blind zone's edges: rays past the pane's ends
        far = corner[:2] / np.linalg.norm(corner[:2]) * 9.0
        cv2.line(img, tuple(int(v) for v in o), tuple(int(v) for v in px(far[:1], far[1:])[0]),
                 (180, 200, 255), 1)
    a, b = px(c[[0, 1], 0], c[[0, 1], 1])
    cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), (0, 90, 255), 3)
    ic = res.image_cloud.xyz_m
    for q in px(ic[:, 0], ic[:, 1]):
        if 0 <= q[0] < size and 0 <= q[1] < size:
            cv2.circle(img, (int(q[0]), int(q[1])), 1, (255, 140, 0), -1)
    t = res.target
    if t is not None:
        heading = t.contact_lidar[len(t.contact_lidar) // 2, :2]
        heading = heading / max(float(np.linalg.norm(heading)), 1e-9)
        near, far = t.range_interval_m
        p0 = px(np.array([heading[0] * near]), np.array([heading[1] * near]))[0]
        p1 = px(np.array([heading[0] * far]), np.array([heading[1] * far]))[0]
        cv2.line(img, tuple(int(v) for v in p0), tuple(int(v) for v in p1), (0, 170, 0), 3)
        if t.range_m is not None:
            pr = px(np.array([heading[0] * t.range_m]), np.array([heading[1] * t.range_m]))[0]
            cv2.circle(img, (int(pr[0]), int(pr[1])), 6, (0, 140, 0), 2)
    cv2.circle(img, (int(o[0]), int(o[1])), 5, (0, 0, 0), -1)
    _text(img, "LiDAR", (int(o[0]) + 8, int(o[1]) - 6))
    return img


def _histogram(values: np.ndarray, label: str, unit: str, *, w: int = 360, h: int = 220
               ) -> np.ndarray:
    import cv2

    img = np.full((h, w, 3), 255, np.uint8)
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    _text(img, label, (10, 16))
    if v.size < 2:
        _text(img, "no samples", (10, h // 2))
        return img
    lo, hi = np.percentile(v, [0.5, 99.5])
    if not hi > lo:
        hi = lo + 1e-9
    counts, _edges = np.histogram(v, bins=40, range=(lo, hi))
    top = max(int(counts.max()), 1)
    x0, y0, pw, ph = 40, h - 30, w - 55, h - 60
    for i, n in enumerate(counts):
        xa = x0 + int(i * pw / len(counts))
        xb = x0 + int((i + 1) * pw / len(counts)) - 1
        cv2.rectangle(img, (xa, y0 - int(n / top * ph)), (xb, y0), (70, 120, 200), -1)
    cv2.line(img, (x0, y0), (x0 + pw, y0), (0, 0, 0), 1)
    _text(img, f"{lo:.3g}", (x0 - 10, y0 + 16), scale=0.35)
    _text(img, f"{hi:.3g} {unit}", (x0 + pw - 60, y0 + 16), scale=0.35)
    _text(img, f"n={v.size}  rms={math.sqrt(float(np.mean(v ** 2))):.3g} {unit}",
          (x0 + 10, 34), scale=0.38)
    return img


def residuals(res: FuseResult) -> dict[str, np.ndarray]:
    """Residuals shown in the report and summarised in metrics: pane-plane and floor-plane
    distances of their points (m), and the accumulated ranges' standard errors (m)."""
    g = res.glass
    pane = res.cloud.select(np.isin(res.cloud.slot, g.pane_slots)).xyz_m
    out = {"pane_plane_m": pane @ g.plane[:3] + g.plane[3],
           "range_stderr_m": res.cloud.range_sigma_m}
    if res.floor is not None:
        f = res.floor.plane
        d = res.cloud.xyz_m @ f[:3] + f[3]
        out["floor_plane_m"] = d[np.abs(d) < 0.03]
    return out


def _target_text(res: FuseResult) -> str:
    t = res.target
    if t is None:
        return "No target found behind the pane."
    near, far = t.range_interval_m
    if t.case == BOUNDS:
        w_near, w_far = t.width_interval_m or (float("nan"), float("nan"))
        return (f"<b>bounds</b>: the target's floor contact is hidden; it stands between "
                f"{near:.2f} m (the pane) and {far:.2f} m (where its lowest visible sight line "
                f"meets the floor), {w_near:.2f}–{w_far:.2f} m wide at those ends. No point "
                f"range is claimed.")
    if t.case == PAPER_POLAR:
        return (f"<b>paper-polar</b>: range {t.range_m:.3f} m ± {t.range_sigma_m:.3f} m (1σ), "
                f"the median of the target's pixels put at the depth the paper's M_polar "
                f"reading (depth regressed on DoP, AoP and S0 around the pane) gives them.")
    return (f"<b>contact</b>: range {t.range_m:.3f} m ± {t.range_sigma_m:.3f} m (1σ) to the "
            f"nearest point of its ground footprint; width {t.size_m[0]:.2f} m, height "
            f"{t.size_m[1]:.2f} m.")


def _models_text(res: FuseResult) -> str:
    """Each depth model's answer on this session, side by side (the chosen one marked)."""
    parts = []
    for m, t in res.targets_by_model.items():
        mark = " (used)" if m == res.depth_model else ""
        if t is None:
            parts.append(f"{m}{mark}: no target")
        elif t.range_m is None:
            near, far = t.range_interval_m
            parts.append(f"{m}{mark}: {t.case}, between {near:.2f} and {far:.2f} m")
        else:
            parts.append(f"{m}{mark}: {t.case}, {t.range_m:.3f} m ± {t.range_sigma_m:.3f} m")
    fit = res.polar_depth
    if fit is not None:
        parts.append(f"paper-polar's regression of depth on DoP, AoP, S0: {fit.n_points} LiDAR "
                     f"points around the pane, R² {fit.r2:.2f}, residual σ {fit.sigma_m:.3f} m, "
                     f"depths learnt {fit.depth_span_m[0]:.2f}–{fit.depth_span_m[1]:.2f} m")
    return "Depth models: " + "; ".join(html.escape(p) for p in parts) + "."


def render_html(res: FuseResult, *, exposures: dict[float, np.ndarray], title: str,
                truth_panel: dict[str, Any] | None = None) -> str:
    """The report page for ``res`` (the exposures as captured, keyed by angle in degrees)."""
    s0, dop, aop = res.stokes[0], res.dop, res.aop_deg
    dop_max = float(np.clip(np.nanpercentile(dop, 99), 0.02, 1.0))
    figs: list[tuple[str, str]] = []
    for a in sorted(exposures):  # at half size: four noisy night frames weigh megabytes
        figs.append((f"exposure {a:g}° (half size)", _png(_grey(exposures[a][::2, ::2]))))
    lo, hi = np.nanpercentile(s0, [1, 99])
    figs.append(("S0 (DN)", _png(_colour_bar(colour_map_rgb(s0, lo=lo, hi=hi), lo, hi, "S0"))))
    figs.append(("DoP", _png(_colour_bar(colour_map_rgb(dop, lo=0, hi=dop_max), 0, dop_max,
                                         "DoP"))))
    figs.append(("AoP (degrees, as hue)",
                 _png(_colour_bar(polar_rgb(None, None, aop), 0, 180, "AoP", hue=True))))
    figs.append(("AoP hue · DoP saturation · S0 value", _png(polar_rgb(s0, dop, aop,
                                                                       dop_max=dop_max))))
    figs.append(("Canny edges of S0, by gradient strength",
                 _png(_colour_bar(colour_map_rgb(res.edge, lo=0, hi=1), 0, 1, "edge"))))
    figs.append(("LiDAR points on the image (colour: depth, blue near to red far; magenta: "
                 "hidden from the camera; the pane's own points left out), the pane's outline, "
                 "the target's lowest edge", _png(_projected(res))))
    figs.append(("top view: cloud (grey), pane (blue), blind zone, image-derived points "
                 "(orange), target (green)", _png(_top_view(res))))
    for name, v in residuals(res).items():
        unit = "m"
        figs.append((f"residuals: {name}", _png(_histogram(v, name, unit))))
    cells = "\n".join(
        f'<figure><img src="{src}" alt="{html.escape(cap)}"><figcaption>{html.escape(cap)}'
        f"</figcaption></figure>" for cap, src in figs)
    truth = ""
    if truth_panel:
        rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>"
                       for k, v in truth_panel.items())
        truth = f"<h2>Against the simulator's truth</h2><table>{rows}</table>"
    timings = ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in res.timings_s.items())
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; color: #222; }}
figure {{ display: inline-block; margin: 0.5em; vertical-align: top; }}
figure img {{ max-width: 560px; border: 1px solid #ccc; }}
figcaption {{ font-size: 0.85em; max-width: 560px; }}
td {{ padding: 0.2em 0.8em; border-bottom: 1px solid #eee; }}
</style></head><body>
<h1>{html.escape(title)}</h1>
<p>{_target_text(res)}</p>
<p>{_models_text(res)}</p>
<p>Pane: {res.glass.pane_slots.size} LiDAR points, plane RMS {res.glass.rms_m * 100:.2f} cm;
{int(res.glass.blind_slots.sum())} beams cross it (the blind zone).
LiDAR points in the camera's view: {int(res.projection.in_image.sum())}, coloured (seen):
{int(res.projection.visible.sum())}; image-derived points: {res.image_cloud.n}.</p>
{truth or TRUTH_PANEL_MARK}
{cells}
<p style="font-size:0.8em;color:#777">Steps: {html.escape(timings)}.</p>
</body></html>
"""
