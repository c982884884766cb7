"""A fusion's outputs scored against the simulator's truth (JSON in, JSON out).

``truth_calibration(truth)``: the true calibration ``{K, dist, R, t, size}`` of a rendered
session (what ``polarfuse sim truth-calib`` writes).

``score(truth, glass_doc, target_doc)``: the errors ``polarfuse sim score`` writes to
``score.json``:

* glass — the angle between the found and the true normal (degrees), and each visible corner's
  distance to the truth's (metres); or whether "no glass" was right.
* target — matched to the truth's nearest target: the range error against ``footprint_range_m``
  (metres and % of range) and whether it lies within 2σ (contact); whether the interval holds
  the truth and its width against the geometric interval, and whether the width interval
  holds the true silhouette's width (bounds); the lateral error of the centre (across the
  horizontal line of sight, metres). A target of any case with a range and a σ (contact,
  paper-polar) gets the range error.
"""

from __future__ import annotations

import html
import math
from typing import Any

import numpy as np


def truth_calibration(truth: dict[str, Any]) -> dict[str, Any]:
    """``{K, dist, R, t, size}`` from a session's ``truth.json``; ValueError naming a gap."""
    try:
        intr, ext = truth["intrinsics"], truth["extrinsics"]
        return {"K": intr["K"], "dist": intr["dist"], "R": ext["R"], "t": ext["t"],
                "size": intr["size"], "method": "given",
                "source": "the simulator's truth (not a measured calibration)"}
    except (KeyError, TypeError) as exc:
        raise ValueError(f"truth.json: missing {exc} (not a rendered session's truth?)") from None


def _glass_score(truth_glass: dict[str, Any] | None, found: dict[str, Any] | None
                 ) -> dict[str, Any]:
    if truth_glass is None or found is None:
        return {"truth": truth_glass is not None, "found": found is not None,
                "correct": (truth_glass is None) == (found is None)}
    n_t = np.asarray(truth_glass["normal_lidar"], float)
    n_f = np.asarray(found["normal_lidar"], float)
    ang = math.degrees(math.acos(float(np.clip(abs(n_t @ n_f), -1, 1))))
    c_t = np.asarray(truth_glass.get("visible_corners_lidar", truth_glass["corners_lidar"]))
    c_f = np.asarray(found["corners_lidar"], float)
    err = np.linalg.norm(c_f - c_t, axis=1)
    return {"truth": True, "found": True, "correct": True, "normal_error_deg": round(ang, 4),
            "corner_errors_m": np.round(err, 4).tolist(), "corner_error_max_m": round(float(
                err.max()), 4)}


def silhouette_width_m(target: dict[str, Any]) -> float:
    """A truth target's silhouette width across the horizontal line of sight from the LiDAR:
    the scene's boxes are axis-aligned, so ΔX·cos θ + ΔY·sin θ at bearing θ (its front face
    and the side it shows)."""
    x, y = (float(v) for v in target["center_lidar"][:2])
    dx, _, dy = (float(v) for v in target["size_m"])
    bearing = math.atan2(abs(x), y)
    return dx * math.cos(bearing) + dy * abs(math.sin(bearing))


def _target_score(truth_targets: list[dict[str, Any]], found: dict[str, Any]) -> dict[str, Any]:
    c_f = np.asarray(found["center_lidar"], float)
    best = min(truth_targets, key=lambda t: float(np.hypot(*(np.asarray(t["center_lidar"])[:2]
                                                             - np.nan_to_num(c_f[:2])))))
    true_r = float(best["footprint_range_m"])
    c_t = np.asarray(best["center_lidar"], float)
    sight = c_t[:2] / max(float(np.hypot(*c_t[:2])), 1e-9)
    off = np.nan_to_num(c_f[:2]) - c_t[:2]
    lateral = float(abs(sight[0] * off[1] - sight[1] * off[0]))
    out: dict[str, Any] = {"name": best["name"], "case": found["case"],
                           "true_range_m": round(true_r, 4), "lateral_error_m": round(lateral, 4)}
    near, far = found["range_interval_m"]
    out["interval_contains_truth"] = bool(near <= true_r <= far)
    geo = best.get("range_interval_geometric_m")
    if geo:
        out["interval_width_m"] = round(far - near, 4)
        out["geometric_width_m"] = round(geo[1] - geo[0], 4)
        out["width_ratio"] = round((far - near) / max(geo[1] - geo[0], 1e-9), 4)
    widths = found.get("width_interval_m")
    if widths and best.get("size_m"):
        out["width_interval_contains_truth"] = bool(
            widths[0] <= silhouette_width_m(best) <= widths[1])
    if found.get("range_m") is not None and found.get("range_sigma_m") is not None:
        err = float(found["range_m"]) - true_r
        sig = float(found["range_sigma_m"])
        out.update({"range_m": found["range_m"], "range_error_m": round(err, 4),
                    "range_error_pct": round(100 * err / true_r, 3), "sigma_m": sig,
                    "sigma_pct": round(100 * sig / true_r, 3),
                    "within_2_sigma": bool(abs(err) <= 2 * sig)})
    return out


def score(truth: dict[str, Any], glass_doc: dict[str, Any], target_doc: dict[str, Any]
          ) -> dict[str, Any]:
    """Errors of a fusion's ``glass.json`` and ``target.json`` against ``truth.json``."""
    if not isinstance(glass_doc, dict) or "glass" not in glass_doc:
        raise ValueError("glass.json: expected {\"glass\": {...} | null}")
    if not isinstance(target_doc, dict) or not isinstance(target_doc.get("targets"), list):
        raise ValueError("target.json: expected {\"targets\": [...]}")
    truth_targets = [t for t in truth.get("targets", []) if "footprint_range_m" in t]
    return {
        "scene": truth.get("scene"), "lux": truth.get("lux"), "seed": truth.get("seed"),
        "glass": _glass_score(truth.get("glass"), glass_doc["glass"]),
        "targets": [_target_score(truth_targets, t) for t in target_doc["targets"]]
        if truth_targets else [],
    }


def score_models(truth: dict[str, Any], depth_models: dict[str, Any]) -> dict[str, Any]:
    """Each depth model's target (``metrics.json``'s ``depth_models``: model → target record
    or null) scored as :func:`score` scores ``target.json``'s: model → its score or None."""
    truth_targets = [t for t in truth.get("targets", []) if "footprint_range_m" in t]
    if not isinstance(depth_models, dict):
        raise ValueError("metrics.json: depth_models must be {model: target | null}")
    return {m: _target_score(truth_targets, t) if t and truth_targets else None
            for m, t in depth_models.items()}


TRUTH_MARK = "<!--truth-panel-->"


def truth_panel_html(result: dict[str, Any]) -> str:
    """The report's truth panel: the score as a small table."""
    rows = []
    g = result["glass"]
    rows.append(("glass", "correct" if g.get("correct") else "WRONG"))
    if "normal_error_deg" in g:
        rows.append(("pane normal error", f"{g['normal_error_deg']:.3f}°"))
        rows.append(("worst visible corner", f"{100 * g['corner_error_max_m']:.1f} cm"))
    for t in result["targets"]:
        rows.append((f"{t['name']}: true footprint range", f"{t['true_range_m']:.3f} m"))
        if "range_error_m" in t:
            rows.append(("range error", f"{100 * t['range_error_m']:+.1f} cm "
                                        f"({t['range_error_pct']:+.2f} %), σ {t['sigma_pct']:.2f} %"
                                        f", within 2σ: {t['within_2_sigma']}"))
        rows.append(("interval holds the truth", str(t["interval_contains_truth"])))
        if "width_ratio" in t and t["case"] == "bounds":
            rows.append(("interval width / geometric", f"{t['width_ratio']:.2f}"))
        rows.append(("lateral error of the centre", f"{100 * t['lateral_error_m']:.1f} cm"))
    for m, t in (result.get("depth_models") or {}).items():
        if t is None:
            rows.append((f"depth model {m}", "no target"))
        elif "range_error_m" in t:
            rows.append((f"depth model {m}", f"range error {100 * t['range_error_m']:+.1f} cm "
                         f"({t['range_error_pct']:+.2f} %), σ {t['sigma_pct']:.2f} %, within "
                         f"2σ: {t['within_2_sigma']}"))
        else:
            rows.append((f"depth model {m}", f"{t['case']}: interval holds the truth: "
                         f"{t['interval_contains_truth']}"))
    body = "".join(f"<tr><td>{html.escape(a)}</td><td>{html.escape(b)}</td></tr>"
                   for a, b in rows)
    return f"<h2>Against the simulator's truth</h2><table>{body}</table>"
