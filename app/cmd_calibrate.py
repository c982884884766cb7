"""``polarfuse calibrate`` (LiDAR → camera from PAIRS.csv) and ``polarfuse camera intrinsics``
(the K.json it takes, from chessboard views)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from app.common import UsageError, emit, group, number_arg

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
    p.add_argument("pairs", type=Path, metavar="PAIRS.csv", nargs="?",
                   help="the pairs (or give --board / --table4 instead)")
    p.add_argument("--board", nargs="+", type=Path, metavar="SESSION",
                   help="board capture sessions, one per pose: pairs found in both sensors, "
                   "scored leave-one-pose-out (app/calib_board.py)")
    p.add_argument("--table4", nargs="+", type=Path, metavar="SESSION",
                   help="print the paper's Table 4 on these board sessions (app/table4.py)")
    p.add_argument("--K", dest="k_json", type=Path, metavar="K.json",
                   help='known intrinsics {"K": 3x3, "dist": [k1,k2,p1,p2,k3], "size": [w, h]}, '
                   "from chessboard views (polarfuse camera intrinsics); give it: without K "
                   "the principal point trades against the rotation (about 0.15 deg at 60 "
                   "pairs of 1 px, against 0.04 deg with K)")
    p.add_argument("--method", choices=METHOD_CHOICES, default="pnp-lm",
                   help="dlt: normalised DLT; wls: the paper's weighted, twice re-weighted LS; "
                   "pnp-lm (default, most accurate, robust): RANSAC then robust LM (PnP when K "
                   "is given, else DLT start and refinement of K, R, t); paper-polar: pnp-lm plus "
                   "a DoP/AoP/intensity-dependent range correction")
    p.add_argument("--tau-px", type=number_arg(float, lo=0.0, lo_open=True, hi=1e6), default=3.0,
                   help="a pair is matched when its error is <= this, pixels (default 3)")
    p.add_argument("--ransac-sigmas", type=number_arg(float, lo=0.0, lo_open=True, hi=1e6),
                   default=4.0,
                   help="inlier threshold in units of each pair's sigma_px (default 4)")
    p.add_argument("--seed", type=number_arg(int, lo=0, hi=2**32 - 1), default=0,
                   help="RANSAC and fold seed (default 0)")
    p.add_argument("--size", type=_size_arg, metavar="WxH",
                   help="the image's width x height, pixels, recorded in CALIB.json (export and "
                   "fuse need it): for PAIRS.csv when K.json has none; --board takes it from "
                   "the sessions' images")
    p.add_argument("--out", type=Path, metavar="CALIB.json",
                   help="the calibration to write (required but with --table4)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing CALIB.json")
    p.set_defaults(func=run)

    verbs = group(sub, "camera", help="the low-light camera", common=common)
    q = verbs.add_parser(
        "intrinsics",
        parents=[common],
        help="K.json (K, distortion, size) from chessboard views, for calibrate --K",
        description="Intrinsics through OpenCV's chessboard calibration: K = [[fx, s, cx], "
        "[0, fy, cy], [0, 0, 1]] and dist = (k1, k2, p1, p2, k3). Writes the K.json that "
        "'polarfuse calibrate --K' reads, with the RMS reprojection error per view; from "
        "images, or from the board sessions of calibrate --board (--board SESSION...).",
    )
    q.add_argument("images", nargs="*", type=Path, metavar="IMG",
                   help="8-bit grey views of the board (PNG, JPEG, TIFF), all the same size")
    q.add_argument("--board", nargs="+", type=Path, metavar="SESSION",
                   help="board capture sessions instead of images (the ones calibrate --board "
                   "takes): the checker in each one's S0; k3 held at 0")
    q.add_argument("--pattern", default=None, metavar="COLSxROWS",
                   help="inner corners of the board, columns x rows (default 9x6)")
    q.add_argument("--square-m", type=number_arg(float, lo=0.0, lo_open=True, hi=100.0),
                   default=None,
                   help="side of one square, metres (default 0.025; 0.08 with --board)")
    q.add_argument("--fix-aspect-ratio", action="store_true",
                   help="hold fx = fy (square pixels)")
    q.add_argument("--out", required=True, type=Path, metavar="K.json")
    q.add_argument("--overwrite", action="store_true", help="replace an existing K.json")
    q.set_defaults(func=run_intrinsics)


def run(args: argparse.Namespace) -> int:
    from app.io_calib import read_camera_json, read_pairs_csv, write_json
    from app.io_out import refuse_existing, writing
    from fusion.calibration import calibrate_and_evaluate

    _one_input(args)
    if args.table4:
        from app.table4 import run_table4

        return run_table4(args)
    if args.out is None:
        raise UsageError("--out: required (the CALIB.json to write)")
    if args.board:
        from app.calib_board import run_board

        return run_board(args)
    if args.pairs is None:
        raise UsageError("PAIRS.csv: give the pairs file, or --board SESSION...")
    refuse_existing("--out", [args.out], overwrite=args.overwrite)
    camera = read_camera_json(args.k_json) if args.k_json else None
    pairs = read_pairs_csv(args.pairs)
    if camera is None:
        log.warning("no --K: the intrinsics are estimated from the pairs, and the rotation is "
                    "then limited by the principal point (about 0.15 deg at 60 pairs of 1 px); "
                    "give K.json from chessboard views ('polarfuse camera intrinsics')")
    fit = calibrate_and_evaluate(pairs, method=args.method, camera=camera, seed=args.seed,
                                 ransac_sigmas=args.ransac_sigmas, tau_px=args.tau_px)
    doc = fit.record()
    size = _record_size(args.size, camera)
    if size is None:
        log.warning("%s: no image size (export and fuse need it): give --size WxH, or --K "
                    "with a K.json that has \"size\"", args.out)
    else:
        doc["size"] = list(size)
    quality = fit.quality
    if quality.reasons:
        log.warning("poor calibration (%s): check the pairs (axes, units, which rig)",
                    "; ".join(quality.reasons))
    with writing("--out", args.out):
        write_json(args.out, doc)

    cal, metrics, heldout = fit.calibration, fit.metrics, fit.heldout
    held = "n/a" if heldout is None else f"{heldout.matching_rate:.1%}"
    text = (
        f"{args.out}: method {cal.method}, {int(cal.inliers.sum())}/{len(pairs)} inliers\n"
        f"matching rate {metrics.matching_rate:.1%} at tau = {metrics.tau_px:g} px "
        f"({fit.folds}-fold held out: {held})\n"
        f"E_avg {metrics.e_avg_px:.3f} px / {metrics.e_avg_mm:.1f} mm, "
        f"E_max {metrics.e_max_px:.3f} px / {metrics.e_max_mm:.1f} mm\n"
        f"quality {quality.grade}"
    )
    emit(args, {"out": str(args.out), **doc["metrics"], "method": cal.method,
                "inliers": int(cal.inliers.sum()), "pairs": len(pairs),
                "quality": doc["quality"]}, text)
    return 0


def _size_arg(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if sep and w.isdigit() and h.isdigit() and int(w) > 0 and int(h) > 0:
        return int(w), int(h)
    raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT pixels (e.g. 720x576), got {text!r}")


def _record_size(given: tuple[int, int] | None, camera: Any) -> tuple[int, int] | None:
    """The image size for CALIB.json: ``--size``, else K.json's; both given must agree."""
    k_size = None if camera is None or camera.size is None else tuple(camera.size)
    if given is not None and k_size is not None and tuple(given) != k_size:
        raise UsageError(f"--size: {given[0]}x{given[1]}, but K.json's size is "
                         f"{k_size[0]}x{k_size[1]}")
    return given if given is not None else k_size


def _one_input(args: argparse.Namespace) -> None:
    """Refuse PAIRS.csv, --board and --table4 together (one would be silently ignored), and a
    board session given twice (its pose would count twice, and leave-one-pose-out would score
    it on itself)."""
    given = [name for name, v in (("PAIRS.csv", args.pairs), ("--board", args.board),
                                  ("--table4", args.table4)) if v]
    if len(given) > 1:
        raise UsageError(f"{' and '.join(given)}: give one of them")
    _no_repeats(args.board or args.table4 or [])


def _no_repeats(sessions: list[Path]) -> None:
    seen: dict[Path, Path] = {}
    for s in sessions:
        key = Path(s).resolve()
        if key in seen:
            raise UsageError(f"{s}: given twice (as {seen[key]}); one session per pose")
        seen[key] = Path(s)


def _pattern(text: str) -> tuple[int, int]:
    cols, sep, rows = text.lower().partition("x")
    if sep and cols.isdigit() and rows.isdigit() and int(cols) >= 2 and int(rows) >= 2:
        return int(cols), int(rows)
    raise UsageError(f"--pattern must be COLSxROWS inner corners (e.g. 9x6), got {text!r}")


def _image_views(args: argparse.Namespace, pattern: tuple[int, int]) -> Any:
    """Intrinsics from IMG… (OpenCV's chessboard finder); the names of the views."""
    import numpy as np

    from app.io_images import read_gray
    from fusion.camera import calibrate_chessboard

    images = [read_gray(path) for path in args.images]
    for path, im in zip(args.images, images, strict=True):
        if im.dtype != np.uint8:
            raise UsageError(f"{path}: pixel type {im.dtype}; the corner finder needs 8-bit grey")
        if im.shape != images[0].shape:
            raise UsageError(f"{path}: shape {im.shape} differs from {args.images[0]}'s "
                             f"{images[0].shape}")
    try:
        result = calibrate_chessboard(images, pattern=pattern,
                                      square_m=args.square_m or 0.025,
                                      fix_aspect_ratio=args.fix_aspect_ratio)
    except ValueError as exc:
        text = str(exc)
        raise UsageError(f"--{text}" if text.startswith("pattern ") else text) from None
    for i, path in enumerate(args.images):
        if i not in result.used:
            log.warning("%s: no %dx%d chessboard found; view left out", path, *pattern)
    return result, [str(p) for p in args.images]


def _board_views(args: argparse.Namespace, pattern: tuple[int, int]) -> Any:
    """Intrinsics from --board SESSION… (the checker in each S0); the names of the views."""
    from app.calib_board import board_views
    from fusion.board_image import BoardGeometry
    from fusion.camera import calibrate_from_corners

    for s in args.board:
        if not Path(s).is_dir():
            raise UsageError(f"{s}: not a session folder")
    _no_repeats(args.board)
    square = args.square_m or 0.08
    geometry = BoardGeometry(cols=pattern[0], rows=pattern[1], square_m=square, margin_m=square)
    views = board_views(list(args.board), geometry=geometry)
    for miss in views.missed:
        log.warning("%s: board not found in the camera (%s); view left out", miss.session,
                    miss.why)
    if len(views.used) < 3:
        named = "; ".join(m.session for m in views.missed) or "none missed"
        raise UsageError(f"--board: the {pattern[0]}x{pattern[1]} checker found in "
                         f"{len(views.used)} of {len(args.board)} sessions, need 3 (not in: "
                         f"{named})")
    try:
        # k3 held: board views at bench range do not reach the image's corners, where k3
        # shows, and left free it trades against k1 and k2 (k2 ≈ 1, k3 ≈ −7 on the sim's).
        result = calibrate_from_corners(views.corners_px, geometry.inner_xy_m(), views.size,
                                        used=views.used, fix_k3=True,
                                        fix_aspect_ratio=args.fix_aspect_ratio,
                                        what=f"the {pattern[0]}x{pattern[1]} checker")
    except ValueError as exc:
        raise UsageError(f"--board: {exc}") from None
    return result, [str(p) for p in args.board]


def run_intrinsics(args: argparse.Namespace) -> int:
    from app.io_calib import write_json
    from app.io_out import refuse_existing, writing

    if args.board and args.images:
        raise UsageError("give IMG... or --board SESSION..., not both")
    if not args.board and not args.images:
        raise UsageError("IMG: give chessboard images, or --board SESSION...")
    pattern = _pattern(args.pattern or "9x6")
    refuse_existing("--out", [args.out], overwrite=args.overwrite)
    result, names = (_board_views if args.board else _image_views)(args, pattern)
    unused = [name for i, name in enumerate(names) if i not in result.used]
    doc = {
        **result.camera.to_dict(),
        "rms_px": result.rms_px,
        "views": [names[i] for i in result.used],
        "per_view_rms_px": result.per_view_rms_px,
        "quality": {"grade": result.quality, "reasons": list(result.quality_reasons),
                    "focal_std_px": list(result.focal_std_px)},
    }
    if result.quality_reasons:
        log.warning("poor intrinsics (%s): add views that tilt the board and fill the image "
                    "corners", "; ".join(result.quality_reasons))
    with writing("--out", args.out):
        write_json(args.out, doc)
    k = result.camera.K
    text = (f"{args.out}: fx {k[0, 0]:.2f} fy {k[1, 1]:.2f} cx {k[0, 2]:.2f} cy {k[1, 2]:.2f} px, "
            f"RMS {result.rms_px:.3f} px over {len(result.used)}/{len(names)} views, "
            f"quality {result.quality}")
    emit(args, {"out": str(args.out), **doc, "unused": unused}, text)
    return 0
