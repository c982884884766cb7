"""``polarfuse polar``: Stokes, DoP and AoP images from polarizer exposures."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from app.common import UsageError, emit

log = logging.getLogger(__name__)

NOMINAL_ANGLES_DEG = (0.0, 45.0, 90.0, 135.0)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "polar",
        parents=[common],
        help="Stokes S0/S1/S2, DoP and AoP from images at known polarizer angles",
        description="Least-squares Stokes vector per pixel from N >= 3 exposures at known "
        "polarizer angles (default 0 45 90 135). AoP is in degrees in [0, 180), measured from "
        "+u (right) toward -v (up), counter-clockwise as displayed; NaN where a pixel is "
        "saturated in any image or S0 <= --s0-floor. Writes S0.npy S1.npy S2.npy dop.npy aop.npy "
        "(float32) and pseudo-colour PNGs. No filtering and no bias correction unless asked.",
    )
    p.add_argument("images", nargs="+", metavar="IMG", help="8/16-bit PNG or TIFF (float32 too)")
    p.add_argument("--angles", nargs="+", type=float, metavar="DEG",
                   help="polarizer angle of each image, degrees (default 0 45 90 135)")
    p.add_argument("--black-level", type=float, default=0.0, metavar="DN",
                   help="subtracted from every image before solving (default 0)")
    p.add_argument("--saturation", type=float, metavar="DN",
                   help="raw value at or above which a pixel is unmeasurable "
                   "(default: the integer type's maximum; none for float images)")
    p.add_argument("--extinction-ratio", type=float, metavar="ER",
                   help="polarizer T1/T2 (default: ideal)")
    p.add_argument("--s0-floor", type=float, default=0.0, metavar="DN",
                   help="DoP/AoP are NaN where S0 <= this (default 0)")
    p.add_argument("--filter", choices=["none", "gaussian", "guided"], default="none",
                   help="smoothing of the Stokes planes: the paper's Gaussian, or a guided "
                   "(edge-preserving) filter steered by S0 (default none)")
    p.add_argument("--sigma-px", type=float, default=1.5,
                   help="Gaussian sigma, pixels (default 1.5)")
    p.add_argument("--radius-px", type=int, default=4, help="guided-filter radius (default 4)")
    p.add_argument("--noise-dn", type=float, metavar="SIGMA",
                   help="per-image noise sigma in DN; when given, DoP is bias-corrected")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from app import io_images as imageio
    from fusion import polarization

    angles = list(args.angles) if args.angles else None
    if angles is None:
        if len(args.images) != len(NOMINAL_ANGLES_DEG):
            raise UsageError(
                f"--angles: {len(args.images)} images given; say each one's angle "
                "(the default 0 45 90 135 needs exactly 4)"
            )
        angles = list(NOMINAL_ANGLES_DEG)
    if len(angles) != len(args.images):
        raise UsageError(f"--angles: {len(angles)} angles for {len(args.images)} images")
    if not args.s0_floor >= 0:
        raise UsageError(f"--s0-floor must be >= 0, got {args.s0_floor}")
    if args.noise_dn is not None and not args.noise_dn > 0:
        raise UsageError(f"--noise-dn must be > 0, got {args.noise_dn}")
    if args.noise_dn is not None and args.filter == "guided":
        raise UsageError("--noise-dn: bias correction needs --filter none or gaussian (the "
                         "guided filter's noise gain follows the image, so no variance is known)")
    if args.filter == "gaussian" and not args.sigma_px > 0:
        raise UsageError(f"--sigma-px must be > 0, got {args.sigma_px}")
    if args.filter == "guided" and args.radius_px < 1:
        raise UsageError(f"--radius-px must be >= 1, got {args.radius_px}")

    raw = [imageio.read_gray(path) for path in args.images]
    for path, im in zip(args.images, raw, strict=True):
        if im.shape != raw[0].shape:
            raise UsageError(f"{path}: shape {im.shape} differs from {args.images[0]}'s "
                             f"{raw[0].shape}")
        if im.dtype != raw[0].dtype:
            raise UsageError(f"{path}: pixel type {im.dtype} differs from {args.images[0]}'s "
                             f"{raw[0].dtype}")
    stack = np.stack(raw)
    saturation = args.saturation
    if saturation is None and np.issubdtype(stack.dtype, np.integer):
        saturation = float(np.iinfo(stack.dtype).max)
    images = stack.astype(np.float32) - np.float32(args.black_level)
    try:
        s = polarization.stokes(
            images,
            angles,
            extinction_ratio=args.extinction_ratio,
            saturation=None if saturation is None else saturation - args.black_level,
        )
    except ValueError as exc:
        raise UsageError(f"--angles/--extinction-ratio: {exc}") from exc
    raw_s = s
    s = polarization.filter_stokes(s, method=args.filter, sigma_px=args.sigma_px,
                                   radius_px=args.radius_px)
    dop, aop = polarization.dop_aop(s, s0_floor=args.s0_floor)
    if args.noise_dn is not None:
        var = np.full(images.shape, args.noise_dn**2, dtype=np.float32)
        svar = polarization.stokes_variance(var, angles, extinction_ratio=args.extinction_ratio)
        # The smoothed planes carry less noise than the raw ones; correcting them with the raw
        # variance would push DoP below the truth.
        svar = polarization.filter_variance(svar, raw_s, method=args.filter,
                                            sigma_px=args.sigma_px)
        dop = polarization.debias_dop(s, svar, s0_floor=args.s0_floor)

    out: Path = args.out
    arrays = {"S0": s[0], "S1": s[1], "S2": s[2], "dop": dop, "aop": aop}
    # An existing file, a read-only folder or a full disk is the user's to fix: one line naming
    # --out, not a traceback.
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        for name, arr in arrays.items():
            imageio.write_npy(out / f"{name}.npy", np.ascontiguousarray(arr, dtype=np.float32))
        imageio.write_scalar_png(out / "S0.png", s[0], colormap="gray")
        imageio.write_scalar_png(out / "dop.png", dop, lo=0.0, hi=1.0, colormap="viridis")
        imageio.write_scalar_png(out / "aop.png", aop, lo=0.0, hi=180.0, colormap="twilight")
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot write ({exc.strerror or exc})") from None

    measured = np.isfinite(dop)
    payload = {
        "out": str(out),
        "shape": list(dop.shape),
        "angles_deg": angles,
        "filter": args.filter,
        "bias_corrected": args.noise_dn is not None,
        "measured_fraction": float(measured.mean()),
        "dop_median": float(np.median(dop[measured])) if measured.any() else None,
        "files": [f"{n}.npy" for n in arrays] + ["S0.png", "dop.png", "aop.png"],
    }
    median = payload["dop_median"]
    text = (
        f"{out}: {dop.shape[1]}x{dop.shape[0]} px, {payload['measured_fraction']:.1%} measured, "
        f"median DoP {'n/a' if median is None else f'{median:.4f}'}"
    )
    emit(args, payload, text)
    return 0
