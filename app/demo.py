"""``make demo``: LiDAR↔camera calibration on correspondences with known truth.

A known camera (PAL 720 × 576, f = 6 mm on the WAT-902H2's 1/2-inch CCD) and LiDAR pose generate
2D–3D pairs with realistic errors — 1 px pixel noise, 2 cm range noise along the LiDAR ray plus
the ML-30S time-walk (physics.md §4.4), 10 % outlier pixels, points 3–12 m away — and every
calibration method solves them. The table has the shape of the paper's Table 4 (method,
matching rate, mean and max error) with the rotation and translation error against the truth,
the generating pose's own row (what the noise alone leaves), and the paper's rows as the floor.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusion.camera import Camera
from fusion.pairs import Pairs
from sim.stimulus import calibration_pairs

# The paper's Table 4 (Yin et al. 2025), errors in mm; it gives no pixel errors and no τ.
PAPER_ROWS = (
    ("paper: original least squares", 0.5214, 39.659, 72.313),
    ("paper: point-to-point ICP", 0.6037, 30.880, 68.934),
    ("paper: optimised (M_polar)", 0.7482, 21.893, 63.256),
)


@dataclass(frozen=True)
class Scene:
    """Generated pairs and the truth they were made from.

    pairs : the noisy pairs a solver sees.
    camera : true intrinsics. R, t : true LiDAR → camera pose (x_cam = R·x + t, metres).
    outlier : ndarray (N,) bool — pairs whose pixel was replaced by a wrong one.
    """

    pairs: Pairs
    camera: Camera
    R: np.ndarray
    t: np.ndarray
    outlier: np.ndarray


def make_scene(rng: np.random.Generator, *, n_pairs: int = 200, **options: Any) -> Scene:
    """:func:`sim.stimulus.calibration_pairs` (its keyword options) as fusion's records."""
    st = calibration_pairs(rng, n_pairs=n_pairs, **options)
    pairs = Pairs(st.uv_px, st.xyz_m, sigma_px=st.sigma_px, dop=st.dop, aop_deg=st.aop_deg,
                  intensity=st.intensity, source="demo")
    return Scene(pairs, Camera(K=st.K, dist=st.dist, size=st.size), st.R, st.t, st.outlier)


def _truth_row(scene: Scene, tau_px: float) -> tuple[str, dict[str, float]]:
    """The generating pose scored on the same pairs: the floor the noise alone leaves."""
    from fusion.calibration import Calibration, compose, evaluate, pair_errors

    cam = scene.camera
    truth = Calibration(K=cam.K, dist=cam.dist, R=scene.R, t=scene.t,
                        M=compose(cam.K, scene.R, scene.t), method="truth",
                        residuals_px=np.zeros(len(scene.pairs)), inliers=~scene.outlier)
    fit = evaluate(truth, scene.pairs, tau_px=tau_px)
    residuals, _ = pair_errors(truth, scene.pairs)
    clean = ~scene.outlier
    on_clean = evaluate(truth, scene.pairs.subset(clean), tau_px=tau_px)
    nan = float("nan")
    return ("truth (the generating pose)", {
        "matching_rate": fit.matching_rate, "heldout_rate": nan,
        "e_avg_px": fit.e_avg_px, "e_max_px": fit.e_max_px,
        "e_avg_mm": fit.e_avg_mm, "e_max_mm": fit.e_max_mm,
        "clean_e_avg_px": on_clean.e_avg_px, "clean_e_avg_mm": on_clean.e_avg_mm,
        "clean_within_tau": float(np.mean(residuals[clean] <= tau_px)),
        "outliers_rejected": nan, "rot_err_deg": 0.0, "trans_err_cm": 0.0, "solve_ms": nan,
    })


def _rows(scene: Scene, tau_px: float) -> list[tuple[str, dict[str, float]]]:
    from fusion.calibration import calibrate_and_evaluate, evaluate, rotation_angle_deg

    runs = [
        ("dlt", "dlt", None),
        ("wls (paper's IRLS)", "wls", None),
        ("pnp-lm (default), K estimated", "pnp-lm", None),
        ("pnp-lm (default), K given", "pnp-lm", scene.camera),
        ("paper-polar, K estimated", "paper-polar", None),
    ]
    rows = [_truth_row(scene, tau_px)]
    for label, method, cam in runs:
        t0 = time.perf_counter()
        fit = calibrate_and_evaluate(scene.pairs, method=method, camera=cam, tau_px=tau_px)
        ms = (time.perf_counter() - t0) * 1e3
        cal, m = fit.calibration, fit.metrics
        clean = ~scene.outlier
        on_clean = evaluate(cal, scene.pairs.subset(clean), tau_px=tau_px)
        rows.append((label, {
            "matching_rate": m.matching_rate,
            "e_avg_px": m.e_avg_px, "e_max_px": m.e_max_px,
            "e_avg_mm": m.e_avg_mm, "e_max_mm": m.e_max_mm,
            "heldout_rate": float("nan") if fit.heldout is None else fit.heldout.matching_rate,
            "clean_e_avg_px": on_clean.e_avg_px, "clean_e_avg_mm": on_clean.e_avg_mm,
            "clean_within_tau": float(np.mean(cal.residuals_px[clean] <= tau_px)),
            "outliers_rejected": float(np.mean(~cal.inliers[scene.outlier])),
            "rot_err_deg": rotation_angle_deg(cal.R, scene.R),
            "trans_err_cm": float(np.linalg.norm(cal.t - scene.t)) * 100,
            "solve_ms": ms,
        }))
    return rows


def format_table(rows: list[tuple[str, dict[str, float]]], tau_px: float, n: int) -> str:
    """The Table-4-shaped text: one row per method, then the paper's rows."""
    head = (f"{'method':<30} {'R(τ)':>6} {'held-out':>8} {'E_avg px/mm':>14} "
            f"{'E_max px/mm':>15} {'clean E_avg':>13} {'rot°':>6} {'trans cm':>8} "
            f"{'clean≤τ':>7} {'outl.rej':>8}")
    lines = [f"R = share of all {n} pairs with reprojection error ≤ τ = {tau_px:g} px "
             "(held-out: 5-fold); E over all pairs (the paper's definition),",
             "clean E over the pairs that are not outliers; rot/trans: error against the true "
             "pose; outl.rej: outliers the method marked as not inliers", head, "-" * len(head)]
    def pct(x: float, width: int, digits: int) -> str:
        return f"{'—':>{width}}" if np.isnan(x) else f"{x:>{width}.{digits}%}"

    for label, r in rows:
        lines.append(
            f"{label:<30} {r['matching_rate']:>6.1%} {pct(r['heldout_rate'], 8, 1)} "
            f"{r['e_avg_px']:>6.2f}/{r['e_avg_mm']:>7.1f} "
            f"{r['e_max_px']:>6.1f}/{r['e_max_mm']:>8.1f} "
            f"{r['clean_e_avg_px']:>5.2f}/{r['clean_e_avg_mm']:>7.1f} "
            f"{r['rot_err_deg']:>6.3f} {r['trans_err_cm']:>8.2f} {r['clean_within_tau']:>7.1%}"
            f" {pct(r['outliers_rejected'], 8, 0)}"
        )
    lines.append("-" * len(head))
    for label, rate, e_avg, e_max in PAPER_ROWS:
        lines.append(f"{label:<30} {rate:>6.1%} {'—':>8} {'—':>6}/{e_avg:>7.1f} "
                     f"{'—':>6}/{e_max:>8.1f}")
    lines.append("(paper rows: their own scene and unstated τ, errors in mm only, evaluated on "
                 "their fitting points)")
    lines.append("K given is the bench workflow: K from chessboard views (`polarfuse camera "
                 "intrinsics ... --out K.json`), then `polarfuse calibrate --K K.json`.")
    lines.append("K estimated: the principal point trades against the rotation; the Cramér–Rao "
                 "bound on the rotation error is ≈ 0.15° median at 60 pairs (0.04° with K "
                 "given), ≈ 0.08° at 200.")
    return "\n".join(lines)


# Options of the calibration table; without any of them ``make demo`` runs the main job end to
# end (``app.demo_fuse``: render glass-door, calibrate, fuse, score).
TABLE_OPTIONS = ("--pairs", "--tau-px", "--table")


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if any(a.split("=")[0] in TABLE_OPTIONS for a in args):
        return calibration_table([a for a in args if a != "--table"])
    from app.demo_fuse import main as fuse_main

    return fuse_main(args)


def calibration_table(argv: list[str] | None = None) -> int:
    """The calibration methods on generated pairs (``python -m app.demo --table``)."""
    parser = argparse.ArgumentParser(prog="python -m app.demo --table", description=__doc__)
    parser.add_argument("--pairs", type=int, default=200, help="correspondences (default 200)")
    parser.add_argument("--seed", type=int, default=2025, help="noise seed (default 2025)")
    parser.add_argument("--tau-px", type=float, default=3.0, help="matching threshold τ, px")
    args = parser.parse_args(argv)
    scene = make_scene(np.random.default_rng(args.seed), n_pairs=args.pairs)
    rows = _rows(scene, args.tau_px)
    sys.stdout.write(
        f"polarfuse demo: {args.pairs} pairs, 1 px pixel noise, 2 cm range noise + walk, "
        f"{scene.outlier.mean():.0%} outliers, 3-12 m, seed {args.seed}\n"
    )
    sys.stdout.write(format_table(rows, args.tau_px, args.pairs) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
