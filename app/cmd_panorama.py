"""``polarfuse lidar panorama SESSION --out PNG``: the LiDAR's reflectivity as an image, with
the map from every slot to its pixel (``PNG`` with ``.slots.csv``: slot, u, v, azimuth_deg,
elevation_deg, reflectivity), so that a point picked on the panorama names a LiDAR slot and
its 3-D point (manual 2D–3D pairs).

Pixels: u grows with azimuth (left = −70°), v with falling elevation (top = highest), at
``--px-per-deg`` (default: the ML-30S's 320 columns over 140°); each slot's reflectivity is the
mean over the frames in which it returned; pixels no slot lands on stay black.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.common import UsageError, emit, group, number_arg


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    verbs = group(sub, "lidar", help="the ML-30S LiDAR", common=common)
    p = verbs.add_parser("panorama", parents=[common],
                         help="reflectivity panorama PNG of a session, with its slot<->pixel map",
                         description=__doc__.splitlines()[0])
    p.add_argument("session", type=Path, metavar="SESSION")
    p.add_argument("--out", required=True, type=Path, metavar="PNG")
    p.add_argument("--px-per-deg", type=number_arg(float, lo=0.1, hi=20.0),
                   default=320 / 140, help="pixels per degree (default 320/140)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.set_defaults(func=run)


def slot_pixels(azimuth_deg: np.ndarray, elevation_deg: np.ndarray, *,
                origin_deg: tuple[float, float], px_per_deg: tuple[float, float]
                ) -> tuple[np.ndarray, np.ndarray]:
    """Where each slot lands on a panorama: the one rule of ``lidar panorama`` and the GUI's.

    Parameters
    ----------
    azimuth_deg, elevation_deg : (S,) float, degrees, LiDAR frame (azimuth from +Y toward +X,
        elevation up); NaN gives a meaningless pixel, to be masked by the caller.
    origin_deg : (azimuth, elevation) at the centre of pixel (u, v) = (0, 0), the top-left.
    px_per_deg : (across, down) pixels per degree, > 0.

    Returns
    -------
    u, v : (S,) int64 column (growing with azimuth) and row (growing as elevation falls),
        rounded to the nearest pixel centre; they may fall outside the image.
    """
    if not (px_per_deg[0] > 0 and px_per_deg[1] > 0):
        raise ValueError(f"px_per_deg: {px_per_deg!r}; must be > 0")
    with np.errstate(invalid="ignore"):
        u = np.round((np.asarray(azimuth_deg) - origin_deg[0]) * px_per_deg[0])
        v = np.round((origin_deg[1] - np.asarray(elevation_deg)) * px_per_deg[1])
    return (np.nan_to_num(u, nan=-1).astype(np.int64),
            np.nan_to_num(v, nan=-1).astype(np.int64))


def panorama(dirs_lidar: np.ndarray, reflectivity: np.ndarray, returned: np.ndarray, *,
             px_per_deg: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The panorama (H, W) uint8 and the slot map {slot, u, v, azimuth_deg, elevation_deg,
    reflectivity} of slots with a direction.

    dirs_lidar : (S, 3) unit beams (X right, Y boresight, Z up). reflectivity, returned :
    (K, S) bytes and bool per frame.
    """
    az = np.degrees(np.arctan2(dirs_lidar[:, 0], dirs_lidar[:, 1]))
    el = np.degrees(np.arcsin(np.clip(dirs_lidar[:, 2], -1, 1)))
    ok = np.isfinite(az) & np.isfinite(el)
    n = returned.sum(axis=0)
    refl = np.where(n > 0, (reflectivity * returned).sum(axis=0) / np.maximum(n, 1), 0.0)
    u, v = slot_pixels(az, el, origin_deg=(float(az[ok].min()), float(el[ok].max())),
                       px_per_deg=(px_per_deg, px_per_deg))
    slots = np.flatnonzero(ok)
    img = np.zeros((int(v[ok].max()) + 1, int(u[ok].max()) + 1), np.uint8)
    img[v[slots], u[slots]] = np.clip(np.round(refl[slots]), 0, 255).astype(np.uint8)
    return img, {"slot": slots, "u": u[slots], "v": v[slots], "azimuth_deg": az[slots],
                 "elevation_deg": el[slots], "reflectivity": refl[slots]}


def run(args: argparse.Namespace) -> int:
    import io

    import cv2

    from app.fuse_inputs import InputError, read_session
    from app.io_out import refuse_existing, writing
    from drivers.fileio import atomic_write_bytes

    csv_path = args.out.with_suffix(".slots.csv")
    refuse_existing("--out", [args.out, csv_path], overwrite=args.overwrite)
    if not args.session.is_dir():
        raise UsageError(f"{args.session}: not a session folder")
    try:
        fi = read_session(args.session)
    except InputError as exc:
        raise UsageError(str(exc)) from None
    img, m = panorama(fi.dirs_lidar, fi.intensity, fi.range_m > 0, px_per_deg=args.px_per_deg)
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise UsageError(f"{args.out}: PNG encoding failed")
    buf = io.BytesIO()
    np.savetxt(buf, np.column_stack([m[k] for k in m]), delimiter=",",
               header=",".join(m), comments="", fmt=["%d", "%d", "%d", "%.4f", "%.4f", "%.2f"])
    with writing("--out", args.out):
        atomic_write_bytes(args.out, png.tobytes())
    with writing("--out", csv_path):
        atomic_write_bytes(csv_path, buf.getvalue())
    emit(args, {"out": str(args.out), "map": str(csv_path), "width": img.shape[1],
                "height": img.shape[0], "slots": len(m["slot"])},
         f"{args.out}: {img.shape[1]} x {img.shape[0]} px, {len(m['slot'])} slots "
         f"(map {csv_path})")
    return 0
