"""``polarfuse calibrate --table4 SESSION…``: the paper's Table 4 on board sessions, one row per
method, scored on the fitting pairs (as the paper does) and on held-out poses (leave one pose
out, as we report), with the paper's figures beside them.

Rows:

``original``
    Plain least squares (the normalised DLT, every pair, K estimated from M): the paper's
    "original".
``icp``
    Standard point-to-point ICP (Open3D). Our reading of the paper: ICP registers the LiDAR's
    feature cloud with a cloud made from the image's features, starting from the original
    least-squares mapping ("same clouds, same features"). Here the image cloud is the board's
    corners in the camera frame, each pose's from its image corners and the board's geometry
    (``cv2.solvePnP`` with K — given, or the original's), and the LiDAR cloud the same corners
    from the LiDAR's board; ICP (nearest neighbours within 5 cm, no correspondences given)
    gives R, t, with the original's (or the given) K.
``paper-polar``
    The paper's polarization-augmented mapping (:mod:`fusion.calibration`), with each pair's
    DoP and AoP read in the images and the LiDAR reflectivity near its point.
``ours``
    ``pnp-lm``: RANSAC then robust LM on σ-weighted pixel residuals.

Errors against the truth (rotation, degrees; translation, mm) come from the simulator's
``truth.json`` through :func:`sim.score.truth_calibration` (the calibrations never read it);
a session without one prints "n/a".
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.calib_board import BENCH_BOARD, BoardRun, PosePairs, calibrate_boards, fig25_png
from fusion.calibration import Calibration, calibrate, compose, rotation_angle_deg
from fusion.camera import Camera
from fusion.metrics import MatchMetrics

log = logging.getLogger(__name__)

# The paper's Table 4 (fitting points; errors in mm; τ unstated).
PAPER = {"original": (0.5214, 39.659, 72.313), "icp": (0.6037, 30.880, 68.934),
         "paper-polar": (0.7482, 21.893, 63.256), "ours": None}


@dataclass(frozen=True)
class Row:
    method: str
    fit: MatchMetrics
    heldout: MatchMetrics
    rot_err_deg: float | None
    trans_err_mm: float | None


def _icp(poses: list[PosePairs], start: Calibration, camera: Camera | None) -> Calibration:
    """Point-to-point ICP of the LiDAR corners onto the image corners in the camera frame."""
    import cv2
    import open3d as o3d

    k = start.K if camera is None else camera.K
    dist = np.zeros(5) if camera is None else camera.dist
    geo = BENCH_BOARD
    m = geo.margin_m
    xy = np.vstack([geo.inner_xy_m(), geo.outer_xy_m(),
                    [[(geo.cols - 1) * geo.square_m / 2, (geo.rows - 1) * geo.square_m / 2]]])
    obj = np.column_stack([xy, np.zeros(len(xy))])
    cam_pts, lid_pts = [], []
    for p in poses:
        ok, rvec, tvec = cv2.solvePnP(obj, p.pairs.uv_px, k, dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            continue
        r, _ = cv2.Rodrigues(rvec)
        cam_pts.append(obj @ r.T + tvec.ravel())
        lid_pts.append(p.board_lidar.board_to_lidar(xy + m))
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack(lid_pts)))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack(cam_pts)))
    init = np.eye(4)
    init[:3, :3], init[:3, 3] = start.R, start.t
    reg = o3d.pipelines.registration.registration_icp(
        src, dst, 0.05, init, o3d.pipelines.registration.TransformationEstimationPointToPoint())
    t4 = np.asarray(reg.transformation)
    return Calibration(K=k, dist=dist, R=t4[:3, :3], t=t4[:3, 3], M=compose(k, t4[:3, :3],
                       t4[:3, 3]), method="icp", residuals_px=np.zeros(0),
                       inliers=np.zeros(0, bool), K_given=camera is not None)


def _truth_errors(session: Path, cal: Calibration) -> tuple[float | None, float | None]:
    from sim.score import truth_calibration

    path = session / "truth.json"
    if not path.is_file():
        return None, None
    truth = truth_calibration(json.loads(path.read_text(encoding="utf-8")))
    return (rotation_angle_deg(cal.R, np.asarray(truth["R"])),
            float(np.linalg.norm(cal.t - np.asarray(truth["t"])) * 1e3))


def table4(sessions: list[Path], *, camera: Camera | None, seed: int = 0,
           tau_px: float = 3.0) -> tuple[list[Row], BoardRun]:
    """The rows, and our method's run (for the per-pair figure)."""
    from app.calib_board import join, leave_one_pose_out
    from fusion.calibration import evaluate

    ours = calibrate_boards(list(sessions), camera=camera, seed=seed, tau_px=tau_px,
                            option="--table4")
    poses = ours.poses
    pairs, group = join(poses, "--table4")
    rows = []
    for method in ("original", "icp", "paper-polar", "ours"):
        if method == "ours":
            cal, fit, held = ours.run.calibration, ours.run.metrics, ours.run.heldout
            assert held is not None
        elif method == "icp":
            def fit_icp(sub: Any, idx: np.ndarray) -> Calibration:
                start = calibrate(sub, method="dlt")
                return _icp([poses[i] for i in idx], start, camera)

            cal = fit_icp(pairs, np.arange(len(poses)))
            fit = evaluate(cal, pairs, tau_px=tau_px)
            held = _lopo(pairs, group, lambda sub, idx: fit_icp(sub, idx), tau_px)
        else:
            name, cam = ("dlt", None) if method == "original" else ("paper-polar", camera)
            cal = calibrate(pairs, method=name, camera=cam, seed=seed)
            fit = evaluate(cal, pairs, tau_px=tau_px)
            held, _, _ = leave_one_pose_out(pairs, group, method=name, camera=cam, seed=seed,
                                            ransac_sigmas=4.0, tau_px=tau_px)
        rot, trans = _truth_errors(Path(sessions[0]), cal)
        rows.append(Row(method, fit, held, rot, trans))
    return rows, ours


def _lopo(pairs: Any, group: np.ndarray, fit: Any, tau_px: float) -> MatchMetrics:
    from fusion.calibration import pair_errors
    from fusion.metrics import match_metrics

    r = np.full(len(pairs), np.nan)
    e = np.full(len(pairs), np.nan)
    for g in np.unique(group):
        test = group == g
        keep = np.unique(group[~test])
        cal = fit(pairs.subset(~test), keep)
        r[test], e[test] = pair_errors(cal, pairs.subset(test))
    return match_metrics(r, e, tau_px=tau_px)


def format_table(rows: list[Row]) -> str:
    head = (f"{'method':<12} {'fit: rate':>9} {'Eavg mm':>8} {'Emax mm':>8} {'Eavg px':>8} "
            f"{'Emax px':>8} | {'held: rate':>10} {'Eavg mm':>8} {'Emax mm':>8} {'Eavg px':>8} "
            f"{'Emax px':>8} | {'rot deg':>7} {'t mm':>6} | paper (fit): rate, Eavg, Emax mm")
    lines = [head, "-" * len(head)]
    for r in rows:
        paper = PAPER[r.method]
        ptxt = "—" if paper is None else f"{paper[0]:.2%}, {paper[1]:.1f}, {paper[2]:.1f}"
        rot = "n/a" if r.rot_err_deg is None else f"{r.rot_err_deg:.3f}"
        tr = "n/a" if r.trans_err_mm is None else f"{r.trans_err_mm:.1f}"
        f, h = r.fit, r.heldout
        lines.append(
            f"{r.method:<12} {f.matching_rate:>9.1%} {f.e_avg_mm:>8.2f} {f.e_max_mm:>8.2f} "
            f"{f.e_avg_px:>8.3f} {f.e_max_px:>8.3f} | {h.matching_rate:>10.1%} "
            f"{h.e_avg_mm:>8.2f} {h.e_max_mm:>8.2f} {h.e_avg_px:>8.3f} {h.e_max_px:>8.3f} | "
            f"{rot:>7} {tr:>6} | {ptxt}")
    lines.append(f"matching rate at tau = {rows[0].fit.tau_px:g} px; held out = leave one pose "
                 "out; the paper scores its fitting points only and never states its tau")
    return "\n".join(lines)


def run_table4(args: argparse.Namespace) -> int:
    """Print the table; with ``--out`` also write it as JSON and the per-pair PNG beside it."""
    from app.common import UsageError, emit
    from app.io_calib import read_camera_json, write_json
    from app.io_out import refuse_existing, writing
    from drivers.fileio import atomic_write_bytes

    outs = [] if args.out is None else [args.out, Path(args.out).with_suffix(".png")]
    refuse_existing("--out", outs, overwrite=args.overwrite)
    for s in args.table4:
        if not Path(s).is_dir():
            raise UsageError(f"{s}: not a session folder")
    camera = read_camera_json(args.k_json) if args.k_json else None
    try:
        rows, ours = table4(list(args.table4), camera=camera, seed=args.seed,
                            tau_px=args.tau_px)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    doc = {"rows": [{"method": r.method, "fit": asdict(r.fit), "heldout": asdict(r.heldout),
                     "rot_err_deg": r.rot_err_deg, "trans_err_mm": r.trans_err_mm,
                     "paper": PAPER[r.method]} for r in rows]}
    if args.out is not None:
        with writing("--out", args.out):
            write_json(args.out, doc)
        with writing("--out", outs[1]):
            atomic_write_bytes(outs[1], fig25_png(ours, tau_px=args.tau_px))
    emit(args, doc, format_table(rows))
    return 0
