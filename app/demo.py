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

import numpy as np

from fusion.camera import Camera
from fusion.pairs import Pairs

IMAGE_SIZE = (720, 576)
# f = 6 mm over the PAL sampling pitch of a 1/2-inch CCD: 8.9 µm per sample across, 8.3 µm per line.
K_TRUE = np.array([[674.0, 0.0, 361.5], [0.0, 723.0, 287.5], [0.0, 0.0, 1.0]])
# LiDAR axes (X right, Y boresight, Z up) into camera axes (x right, y down, z forward).
R_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# The LiDAR sits 12 cm above and 5 cm left of the camera, 2 cm behind it (camera frame, m).
T_TRUE_M = np.array([-0.05, -0.12, 0.02])
MIN_OUTLIER_OFFSET_PX = 20.0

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


def _small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    import cv2

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    r, _ = cv2.Rodrigues(axis * np.deg2rad(rng.uniform(0.5, max_deg)))
    return np.asarray(r)


def make_scene(
    rng: np.random.Generator,
    *,
    n_pairs: int = 200,
    pixel_sigma_px: float = 1.0,
    range_sigma_m: float = 0.02,
    outlier_fraction: float = 0.10,
    depth_m: tuple[float, float] = (3.0, 12.0),
    walk_m_per_decade: float = -0.01,
    camera: Camera | None = None,
    t_m: np.ndarray | None = None,
) -> Scene:
    """Pairs from a known camera and LiDAR pose, with the errors of the module docstring.

    Each point is drawn in a direction that lands in the image and at a uniform camera depth in
    ``depth_m``, put into the LiDAR frame with the true pose, then moved along its LiDAR ray by
    the range error (Gaussian ``range_sigma_m`` plus a time-walk of ``walk_m_per_decade`` per
    decade of the reflectivity byte). Labelled pixels are the true projections (OpenCV's
    ``projectPoints``) plus Gaussian ``pixel_sigma_px`` per axis; outliers get a uniform pixel
    at least 20 px away.
    DoP, AoP and intensity are drawn uniformly (DoP ≤ 0.6).
    """
    import cv2

    cam = camera or Camera(K=K_TRUE, size=IMAGE_SIZE)
    w, h = cam.size or IMAGE_SIZE
    r_true = _small_rotation(rng, 3.0) @ R_AXES
    t_true = T_TRUE_M if t_m is None else np.asarray(t_m, dtype=np.float64)
    n = n_pairs
    # Directions over a cone wider than the view, kept where they land in the image: no
    # undistortion needed, so the truth does not lean on the code under test.
    x_cam = np.empty((0, 3))
    while len(x_cam) < n:
        z = rng.uniform(*depth_m, 4 * n)
        xy = rng.uniform(-1.0, 1.0, (4 * n, 2)) * (np.array([w, h]) / np.diag(cam.K)[:2])
        cand = np.column_stack([xy * z[:, None], z])
        uvc, _ = cv2.projectPoints(cand.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K,
                                   cam.dist)
        uvc = uvc.reshape(-1, 2)
        inside = (uvc[:, 0] >= 0) & (uvc[:, 0] <= w - 1) & (uvc[:, 1] >= 0) & (uvc[:, 1] <= h - 1)
        x_cam = np.vstack([x_cam, cand[inside]])
    x_cam = x_cam[:n]
    x_lidar = (x_cam - t_true) @ r_true  # Rᵀ·(x_cam − t), row-wise
    intensity = rng.integers(0, 256, n).astype(np.float64)
    dop = rng.uniform(0.0, 0.6, n)
    aop = rng.uniform(0.0, 180.0, n)
    ray = x_lidar / np.linalg.norm(x_lidar, axis=1, keepdims=True)
    walk = walk_m_per_decade * np.log10(1.0 + intensity)
    x_meas = x_lidar + ray * (rng.normal(0.0, range_sigma_m, n) + walk)[:, None]
    rvec, _ = cv2.Rodrigues(r_true)
    uv_true, _ = cv2.projectPoints(x_lidar.reshape(-1, 1, 3), rvec, t_true, cam.K, cam.dist)
    uv = uv_true.reshape(-1, 2) + rng.normal(0.0, pixel_sigma_px, (n, 2))
    outlier = np.zeros(n, bool)
    outlier[rng.choice(n, round(outlier_fraction * n), replace=False)] = True
    for i in np.flatnonzero(outlier):
        while True:
            cand = np.array([rng.uniform(0, w - 1), rng.uniform(0, h - 1)])
            if np.hypot(*(cand - uv_true[i, 0])) >= MIN_OUTLIER_OFFSET_PX:
                uv[i] = cand
                break
    sigma = np.full(n, pixel_sigma_px) if pixel_sigma_px > 0 else None
    pairs = Pairs(uv, x_meas, sigma_px=sigma, dop=dop, aop_deg=aop,
                  intensity=intensity, source="demo")
    return Scene(pairs, cam, r_true, t_true, outlier)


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
    from fusion.calibration import calibrate, evaluate, kfold, rotation_angle_deg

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
        cal = calibrate(scene.pairs, method=method, camera=cam)
        ms = (time.perf_counter() - t0) * 1e3
        fit = evaluate(cal, scene.pairs, tau_px=tau_px)
        held = kfold(scene.pairs, method=method, camera=cam, tau_px=tau_px)
        clean = ~scene.outlier
        on_clean = evaluate(cal, scene.pairs.subset(clean), tau_px=tau_px)
        rows.append((label, {
            "matching_rate": fit.matching_rate,
            "e_avg_px": fit.e_avg_px, "e_max_px": fit.e_max_px,
            "e_avg_mm": fit.e_avg_mm, "e_max_mm": fit.e_max_mm,
            "heldout_rate": held.matching_rate,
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m app.demo", description=__doc__)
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
