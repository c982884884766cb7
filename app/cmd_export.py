"""``polarfuse export CALIB.json --format kitti|ros|koide3 --out FILE``: a calibration in
another tool's format (:mod:`fusion.exports`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.common import UsageError, emit


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    from fusion.exports import FORMATS

    p = sub.add_parser(
        "export", parents=[common],
        help="write a CALIB.json in KITTI, ROS camera_info or koide3 format",
        description="kitti: calib.txt (P0-P3 = [K|0], R0_rect = I, Tr_velo_to_cam = [R|t]; "
        "KITTI has no distortion: it holds for undistorted pixels); ros: camera_info YAML "
        "with T_lidar_camera (camera pose in the LiDAR frame); koide3: "
        "direct_visual_lidar_calibration's calib.json.")
    p.add_argument("calib", type=Path, metavar="CALIB.json")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--out", required=True, type=Path, metavar="FILE")
    p.add_argument("--overwrite", action="store_true", help="replace an existing FILE")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import logging

    import numpy as np

    from app.io_calib import load_calibration
    from app.io_out import refuse_existing, writing
    from drivers.fileio import atomic_write_text
    from fusion.exports import export_text

    refuse_existing("--out", [args.out], overwrite=args.overwrite)
    try:
        cal = load_calibration(args.calib)  # a folder, a missing file: named there
    except ValueError as exc:
        if "'size': missing" not in str(exc):
            raise
        raise UsageError(f"{exc}; the image size is [width, height] pixels: add \"size\" to "
                         "it, or calibrate again with --size WxH (or --K K.json with its "
                         "size)") from None
    if args.format == "kitti" and np.any(cal.dist):
        logging.getLogger(__name__).warning(
            "%s: the lens distortion is not in KITTI's format; its projection holds for "
            "undistorted pixels", args.calib)
    try:
        text = export_text(cal, args.format)
    except ValueError as exc:
        raise UsageError(f"{args.calib}: {exc}") from None
    with writing("--out", args.out):
        atomic_write_text(args.out, text)
    emit(args, {"out": str(args.out), "format": args.format},
         f"{args.out}: {args.calib} in {args.format} format")
    return 0
