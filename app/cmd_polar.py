"""``polarfuse polar``: Stokes, DoP and AoP images from polarizer exposures."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from app.common import UsageError, emit, number_arg
from drivers.polarizer_protocol import NOMINAL_ANGLES_DEG

if TYPE_CHECKING:
    import numpy as np

    from fusion.polar_recipe import PolarImage

log = logging.getLogger(__name__)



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
    p.add_argument("images", nargs="*", metavar="IMG", help="8/16-bit PNG or TIFF (float32 too)")
    p.add_argument("--mosaic", type=Path, metavar="IMG",
                   help="instead of IMG...: one raw division-of-focal-plane image (Sony "
                   "IMX250MZR: 90/45/135/0 deg in each 2x2 cell), demosaiced first")
    p.add_argument("--demosaic", choices=["bilinear", "edge-aware"], default="edge-aware",
                   help="how --mosaic is filled in: bilinear, or edge-aware (default: an "
                   "intensity-guided ratio interpolation that keeps edges out of DoP/AoP)")
    p.add_argument("--angles", nargs="+", type=number_arg(float, lo=-360.0, hi=360.0),
                   metavar="DEG",
                   help="polarizer angle of each image, degrees (default 0 45 90 135)")
    p.add_argument("--black-level", type=number_arg(float, lo=0.0, hi=1e6), default=0.0,
                   metavar="DN",
                   help="subtracted from every image before solving (default 0)")
    p.add_argument("--saturation", type=number_arg(float, lo=0.0, lo_open=True),
                   metavar="DN",
                   help="raw value at or above which a pixel is unmeasurable "
                   "(default: the integer type's maximum; none for float images)")
    p.add_argument("--extinction-ratio", type=number_arg(float, lo=1.0, lo_open=True, hi=1e12),
                   metavar="ER",
                   help="polarizer T1/T2 (default: ideal)")
    p.add_argument("--s0-floor", type=number_arg(float, lo=0.0), default=0.0,
                   metavar="DN",
                   help="DoP/AoP are NaN where S0 <= this (default 0)")
    p.add_argument("--filter", choices=["none", "gaussian", "guided"], default="none",
                   help="smoothing of the Stokes planes: the paper's Gaussian, or a guided "
                   "(edge-preserving) filter steered by S0 (default none)")
    p.add_argument("--sigma-px", type=number_arg(float, lo=0.0, lo_open=True),
                   default=1.5,
                   help="Gaussian sigma, pixels (default 1.5; 4 sigma at most half the image's "
                   "shorter side)")
    p.add_argument("--radius-px", type=number_arg(int, lo=1), default=4,
                   help="guided-filter radius (default 4; at most half the image's shorter side)")
    p.add_argument("--noise-dn", type=number_arg(float, lo=0.0, lo_open=True),
                   metavar="SIGMA",
                   help="per-image noise sigma in DN; when given, DoP is bias-corrected")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the outputs of an earlier run in --out (refused otherwise)")
    p.set_defaults(func=run)


# Library parameter → the option that sets it, so that a refusal from the library names what
# the user typed.
_OPTION_OF = {
    "angles_deg": "--angles", "extinction_ratio": "--extinction-ratio", "s0_floor": "--s0-floor",
    "noise_dn": "--noise-dn", "sigma_px": "--sigma-px", "radius_px": "--radius-px",
    "black_level": "--black-level", "saturation": "--saturation", "filter": "--filter",
}


def _usage(exc: ValueError) -> UsageError:
    """The library's ``ValueError`` as a usage error naming the option, not the parameter."""
    text = str(exc)
    for name, option in _OPTION_OF.items():
        if text.startswith(name):
            return UsageError(option + text[len(name):])
    return UsageError(f"--angles/--extinction-ratio: {text}")


def _angles(args: argparse.Namespace) -> list[float]:
    angles = list(args.angles) if args.angles else None
    if angles is None:
        if len(args.images) != len(NOMINAL_ANGLES_DEG):
            raise UsageError(
                f"--angles: {_count(len(args.images), 'image')} given; say each one's angle "
                "(the default 0 45 90 135 needs exactly 4)"
            )
        angles = list(NOMINAL_ANGLES_DEG)
    if len(angles) != len(args.images):
        raise UsageError(f"--angles: {_count(len(angles), 'angle')} for "
                         f"{_count(len(args.images), 'image')}")
    return angles


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _read_stack(paths: list[Path]) -> np.ndarray:
    import numpy as np

    from app.io_images import read_gray

    raw = [read_gray(path) for path in paths]
    for path, im in zip(paths, raw, strict=True):
        if im.shape != raw[0].shape:
            raise UsageError(f"{path}: shape {im.shape} differs from {paths[0]}'s "
                             f"{raw[0].shape}")
        if im.dtype != raw[0].dtype:
            raise UsageError(f"{path}: pixel type {im.dtype} differs from {paths[0]}'s "
                             f"{raw[0].dtype}")
    return np.stack(raw)


OUTPUT_FILES = ("S0.npy", "S1.npy", "S2.npy", "dop.npy", "aop.npy", "S0.png", "dop.png",
                "aop.png")


def run(args: argparse.Namespace) -> int:
    from app.io_images import read_gray
    from app.io_out import refuse_existing
    from fusion import mosaic
    from fusion.polar_recipe import PolarOptions, analyse, analyse_mosaic

    if args.mosaic is not None and (args.images or args.angles):
        raise UsageError("--mosaic: give one mosaic image or IMG... with --angles, not both")
    if args.mosaic is None and not args.images:
        raise UsageError("IMG: give the exposures (or one --mosaic image)")
    angles = list(mosaic.ANGLES_DEG) if args.mosaic is not None else _angles(args)
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    refuse_existing("--out", [out / name for name in OUTPUT_FILES], overwrite=args.overwrite)
    options = PolarOptions(black_level=args.black_level, saturation=args.saturation,
                           extinction_ratio=args.extinction_ratio, s0_floor=args.s0_floor,
                           filter=args.filter, sigma_px=args.sigma_px,
                           radius_px=args.radius_px, noise_dn=args.noise_dn)
    try:
        if args.mosaic is not None:
            raw = read_gray(args.mosaic)
            try:
                result = analyse_mosaic(raw, demosaic=args.demosaic, options=options)
            except ValueError as exc:
                if str(exc).startswith("raw"):
                    raise UsageError(f"--mosaic {args.mosaic}: {exc}") from None
                raise
        else:
            result = analyse(_read_stack([Path(p) for p in args.images]), angles, options)
    except UsageError:
        raise
    except ValueError as exc:
        raise _usage(exc) from None
    files = _write_outputs(args.out, result)
    median = result.dop_median
    dop = result.dop
    payload = {
        "out": str(args.out),
        "shape": list(dop.shape),
        "angles_deg": angles,
        "filter": args.filter,
        "demosaic": None if args.mosaic is None else args.demosaic,
        "bias_corrected": result.bias_corrected,
        "measured_fraction": result.measured_fraction,
        "dop_median": median,
        "files": files,
    }
    text = (
        f"{args.out}: {dop.shape[1]}x{dop.shape[0]} px, {result.measured_fraction:.1%} measured, "
        f"median DoP {'n/a' if median is None else f'{median:.4f}'}"
    )
    emit(args, payload, text)
    return 0


def _write_outputs(out: Path, result: PolarImage) -> list[str]:
    """S0/S1/S2/dop/aop as float32 ``.npy`` and three pseudo-colour PNGs in ``out``."""
    import numpy as np

    from app import io_images
    from app.io_out import writing

    s = result.stokes
    arrays = {"S0": s[0], "S1": s[1], "S2": s[2], "dop": result.dop, "aop": result.aop_deg}
    # A read-only folder or a full disk is the user's to fix: one line naming --out and the
    # file, not a traceback, and no file left half-written.
    with writing("--out", out):
        out.mkdir(parents=True, exist_ok=True)
        for name, arr in arrays.items():
            io_images.write_npy(out / f"{name}.npy", np.ascontiguousarray(arr, dtype=np.float32))
        io_images.write_scalar_png(out / "S0.png", s[0], colormap="gray")
        io_images.write_scalar_png(out / "dop.png", result.dop, lo=0.0, hi=1.0,
                                   colormap="viridis")
        io_images.write_scalar_png(out / "aop.png", result.aop_deg, lo=0.0, hi=180.0,
                                   colormap="twilight")
    return list(OUTPUT_FILES)
