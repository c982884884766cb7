"""Point clouds of LiDAR frames to files: ``.npz`` (every slot), ``.ply`` and ``.pcd`` (returns).

* ``.npz``: ``xyz`` (N, 3) float32 m, ``distance`` (N,) float32 m (0 = no return or missing),
  ``reflectivity`` (N,) uint8, ``point_index`` (N,) int32, ``frame`` (N,) int32 frame id,
  ``t_ns`` (N,) int64 device time, ``missing`` (N,) bool — every slot of every frame, so each
  frame's block lines up like a range image.
* ``.ply`` and ``.pcd``: valid returns only, in the project's one cloud layout
  (:mod:`drivers.cloudio`): x y z (float32, m), intensity (float32, the reflectivity byte),
  point_index and frame (int32), every field named in Open3D (both readers), PCL and
  CloudCompare.

* ``.bin``, one file per frame (:func:`write_frame`): KITTI's velodyne layout, float32 x, y, z
  (m) and reflectance per valid return, no header; reflectance is the reflectivity byte / 255
  (KITTI's 0–1 scale), so ``round(reflectance * 255)`` gives the byte back.

Files are written to a temporary name and renamed, so a reader never sees half a file.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from drivers.cloudio import write_cloud, write_kitti_bin
from drivers.fileio import atomic_write
from drivers.types import LidarFrame

FORMATS = (".npz", ".ply", ".pcd")
FRAME_FORMATS = (".bin", *FORMATS)  # one file per frame; .bin is KITTI's


def stack_frames(frames: Iterable[LidarFrame]) -> dict[str, np.ndarray]:
    """The ``.npz`` arrays of ``frames``, concatenated in order (see module docstring)."""
    parts: dict[str, list[np.ndarray]] = {
        k: []
        for k in ("xyz", "distance", "reflectivity", "point_index", "frame", "t_ns", "missing")
    }
    for f in frames:
        parts["xyz"].append(f.xyz)
        parts["distance"].append(f.distance)
        parts["reflectivity"].append(f.reflectivity)
        parts["point_index"].append(f.point_index)
        parts["frame"].append(np.full(f.n_slots, f.frame_id, dtype=np.int32))
        parts["t_ns"].append(f.t_ns)
        parts["missing"].append(f.missing)
    if not parts["xyz"]:
        raise ValueError("no frames to export")
    return {k: np.concatenate(v) for k, v in parts.items()}


def export_frames(frames: Iterable[LidarFrame], path: str | os.PathLike[str]) -> int:
    """Write ``frames`` to ``path`` (format from the suffix); return the points written.

    Raises
    ------
    ValueError : an unknown suffix, or no frames.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(f"{p}: unknown format {suffix!r}; expected one of {', '.join(FORMATS)}")
    arrays = stack_frames(frames)
    if suffix == ".npz":
        atomic_write(p, lambda f: np.savez(f, **arrays))  # type: ignore[arg-type]  # numpy stubs misread **kwargs
        return len(arrays["distance"])
    keep = (arrays["distance"] > 0) & ~arrays["missing"]
    return write_cloud(
        p, arrays["xyz"][keep], arrays["reflectivity"][keep],
        fields={"point_index": arrays["point_index"][keep], "frame": arrays["frame"][keep]},
        comment="polarfuse ML-30S export, metres, LiDAR frame (+Y boresight, +Z up)",
    )  # fmt: skip


def frame_file_name(frame: LidarFrame, suffix: str) -> str:
    """``000042.bin``: the frame's id, six digits, as KITTI numbers its scans."""
    return f"{frame.frame_id:06d}{suffix}"


def write_frame(frame: LidarFrame, path: str | os.PathLike[str]) -> int:
    """Write one frame to ``path`` (``.bin``, ``.ply``, ``.pcd`` or ``.npz``); return its points.

    Raises
    ------
    ValueError : an unknown suffix.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in FRAME_FORMATS:
        raise ValueError(f"{p}: unknown format {suffix!r}; expected one of "
                         f"{', '.join(FRAME_FORMATS)}")  # fmt: skip
    if suffix != ".bin":
        return export_frames([frame], p)
    keep = frame.valid
    reflectance = frame.reflectivity[keep].astype(np.float32) / np.float32(255)
    return write_kitti_bin(p, frame.xyz[keep], reflectance)
