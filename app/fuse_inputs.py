"""What ``polarfuse fuse`` reads from a session, decoded at the edge into plain arrays.

A session (DESIGN.md layout) gives the four per-angle exposures ``capture/I000.tiff`` …
``I135.tiff`` and the LiDAR stream ``streams/lidar.pcap`` with its angle table
``streams/lidar.cal``; a calibration file gives ``{K, dist, R, t, size}`` (x_cam = R·x_lidar + t).
Every problem is a :class:`InputError` naming the file and what is missing; ``truth.json`` is
never read here.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)



class InputError(ValueError):
    """A session or calibration that cannot be fused; the message names the file and the gap."""


@dataclass(frozen=True)
class CameraCalib:
    """The camera's intrinsics and pose in the LiDAR frame.

    K : (3, 3) float64, pixels. dist : (5,) float64, OpenCV (k1, k2, p1, p2, k3).
    R, t : x_cam = R · x_lidar + t, t in metres. size : (width, height) pixels.
    """

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]


@dataclass(frozen=True)
class FuseInputs:
    """A session as arrays.

    images : {angle_deg: (H, W) float64 DN} for the nominal 0, 45, 90, 135.
    dirs_lidar : (S, 3) float64 unit beam directions of the LiDAR's slots.
    range_m : (K, S) float64 per-frame ranges, 0 where no return.
    intensity : (K, S) float64 reflectivity bytes.
    black_level_dn : the capture's black level, subtracted from the images by the reader.
    """

    images: dict[int, np.ndarray]
    dirs_lidar: np.ndarray
    range_m: np.ndarray
    intensity: np.ndarray
    black_level_dn: float


def read_calib(path: str | Path) -> CameraCalib:
    """Read CALIB.json ``{K, dist, R, t, size}`` through the project's one reader
    (:func:`app.io_calib.load_calibration`); its size must be known."""
    from app.io_calib import load_calibration

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no calibration file (give --calib CALIB.json)")
    try:
        cal = load_calibration(p)
    except (OSError, ValueError) as exc:
        raise InputError(str(exc)) from exc
    if cal.size is None:
        raise InputError(f"{p}: missing 'size' (the image size it was made for)")
    w, h = (int(v) for v in cal.size)
    return CameraCalib(np.asarray(cal.K, float), np.asarray(cal.dist, float).ravel(),
                       np.asarray(cal.R, float), np.asarray(cal.t, float).ravel(), (w, h))


def read_session(path: str | Path, *, max_frames: int | None = None) -> FuseInputs:
    """Decode a session's exposures and LiDAR frames (see the module docstring)."""
    import cv2

    from drivers.session import open_session

    root = Path(path)
    try:
        s = open_session(root)
    except (FileNotFoundError, ValueError) as exc:
        raise InputError(str(exc)) from exc
    from drivers.polarizer_protocol import NOMINAL_ANGLES_DEG

    images = {}
    for angle in NOMINAL_ANGLES_DEG:
        a = round(angle)
        rel = f"capture/I{a:03d}.tiff"
        f = s.path(rel)
        if not f.is_file():
            raise InputError(f"{f}: missing exposure (the {a}° image)")
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2:
            raise InputError(f"{f}: not a readable single-channel image")
        images[a] = img.astype(np.float64)
    shapes = {im.shape for im in images.values()}
    if len(shapes) != 1:
        raise InputError(f"{root / 'capture'}: the four exposures differ in size {sorted(shapes)}")
    black = float(s.manifest.get("black_level_dn", 0.0))
    for a in images:
        images[a] = images[a] - black
    dirs, rng_m, inten = _lidar(s.path("streams/lidar.pcap"), s.path("streams/lidar.cal"),
                                max_frames)
    return FuseInputs(images, dirs, rng_m, inten, black)


def _lidar(pcap: Path, cal: Path, max_frames: int | None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from drivers.ml30s import open_source
    from drivers.ml30s.calibration import load_calibration

    if not pcap.is_file():
        raise InputError(f"{pcap}: missing LiDAR stream")
    if not cal.is_file():
        raise InputError(f"{cal}: missing LiDAR angle table")
    try:
        table = load_calibration(cal)
        src = open_source(pcap, cal=table)
        ranges, refl, layout = [], [], None
        for fr in src:
            if not fr.complete:
                continue
            layout = fr.meta["layout"]
            ranges.append(np.where(fr.valid, fr.distance, 0.0))
            refl.append(fr.reflectivity.astype(np.float64))
            if max_frames is not None and len(ranges) >= max_frames:
                break
    except (OSError, ValueError) as exc:
        msg = str(exc)
        raise InputError(msg if str(pcap) in msg else f"{pcap}: {msg}") from exc
    if not ranges or layout is None:
        raise InputError(f"{pcap}: no complete LiDAR frame in the stream")
    dirs = np.asarray(table.directions(layout), np.float64)
    return dirs, np.stack(ranges).astype(np.float64), np.stack(refl)
