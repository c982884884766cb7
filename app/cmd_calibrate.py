"""``polarfuse calibrate``: LiDAR → camera calibration from a PAIRS.csv file."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from app.common import UsageError, emit, to_json

log = logging.getLogger(__name__)

METHOD_CHOICES = ("dlt", "wls", "pnp-lm", "paper-polar")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "calibrate",
        parents=[common],
        help="solve the LiDAR-to-camera calibration from 2D-3D pairs",
        description="Solve x_cam = R*x_lidar + t and M = K[R|t] from PAIRS.csv (header "
        "u,v,x,y,z[,sigma_px,dop,aop,intensity]; pixels with (0,0) the centre of the top-left "
        "pixel, metres in the LiDAR frame). Writes CALIB.json with per-pair residuals, "
        "inliers, the paper's matching rate and errors over all pairs and 5-fold held out.",
    )
    p.add_argument("pairs", type=Path, metavar="PAIRS.csv")
    p.add_argument("--K", dest="k_json", type=Path, metavar="K.json",
                   help='known intrinsics {"K": 3x3, "dist": [k1,k2,p1,p2,k3], "size": [w, h]}, '
                   "from chessboard views; give it: without K the principal point trades "
                   "against the rotation (about 0.15 deg at 60 pairs of 1 px, against 0.04 "
                   "deg with K)")
    p.add_argument("--method", choices=METHOD_CHOICES, default="pnp-lm",
                   help="dlt: normalised DLT; wls: the paper's weighted, twice re-weighted LS; "
                   "pnp-lm (default, most accurate, robust): RANSAC then robust LM (PnP when K "
                   "is given, else DLT start and refinement of K, R, t); paper-polar: pnp-lm plus "
                   "a DoP/AoP/intensity-dependent range correction")
    p.add_argument("--tau-px", type=float, default=3.0,
                   help="a pair is matched when its error is <= this, pixels (default 3)")
    p.add_argument("--ransac-sigmas", type=float, default=4.0,
                   help="inlier threshold in units of each pair's sigma_px (default 4)")
    p.add_argument("--seed", type=int, default=0, help="RANSAC and fold seed (default 0)")
    p.add_argument("--out", required=True, type=Path, metavar="CALIB.json")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drivers.session import atomic_write
    from fusion import calibration
    from fusion.camera import read_camera_json
    from fusion.pairs import read_pairs_csv

    if not args.tau_px > 0:
        raise UsageError(f"--tau-px must be > 0, got {args.tau_px}")
    if not args.ransac_sigmas > 0:
        raise UsageError(f"--ransac-sigmas must be > 0, got {args.ransac_sigmas}")
    camera = read_camera_json(args.k_json) if args.k_json else None
    pairs = read_pairs_csv(args.pairs)
    options = {"ransac_sigmas": args.ransac_sigmas}
    cal = calibration.calibrate(pairs, method=args.method, camera=camera, seed=args.seed,
                                **options)
    if camera is None:
        log.warning("no --K: the intrinsics are estimated from the pairs, and the rotation is "
                    "then limited by the principal point (about 0.15 deg at 60 pairs of 1 px); "
                    "give K.json from chessboard views")
    metrics = calibration.evaluate(cal, pairs, tau_px=args.tau_px)
    try:
        heldout = calibration.kfold(pairs, method=args.method, camera=camera, seed=args.seed,
                                    tau_px=args.tau_px, **options)
    except ValueError as exc:
        log.warning("no held-out evaluation: %s", exc)
        heldout = None
    doc = calibration.to_record(cal, metrics, heldout,
                                size=None if camera is None else camera.size)
    body = (to_json(doc) + "\n").encode()
    try:
        atomic_write(args.out, lambda f: f.write(body))
    except OSError as exc:
        raise UsageError(f"--out {args.out}: cannot write ({exc.strerror or exc})") from None

    held = "n/a" if heldout is None else f"{heldout.matching_rate:.1%}"
    text = (
        f"{args.out}: method {cal.method}, {int(cal.inliers.sum())}/{len(pairs)} inliers\n"
        f"matching rate {metrics.matching_rate:.1%} at tau = {metrics.tau_px:g} px "
        f"(5-fold held out: {held})\n"
        f"E_avg {metrics.e_avg_px:.3f} px / {metrics.e_avg_mm:.1f} mm, "
        f"E_max {metrics.e_max_px:.3f} px / {metrics.e_max_mm:.1f} mm"
    )
    emit(args, {"out": str(args.out), **doc["metrics"], "method": cal.method,
                "inliers": int(cal.inliers.sum()), "pairs": len(pairs)}, text)
    return 0
