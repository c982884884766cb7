"""Point clouds of LiDAR frames to files: ``.npz`` (every slot), ``.ply`` and ``.pcd`` (returns).

* ``.npz``: ``xyz`` (N, 3) float32 m, ``distance`` (N,) float32 m (0 = no return or missing),
  ``reflectivity`` (N,) uint8, ``point_index`` (N,) int32, ``frame`` (N,) int32 frame id,
  ``t_ns`` (N,) int64 device time, ``missing`` (N,) bool — every slot of every frame, so each
  frame's block lines up like a range image.
* ``.ply`` (binary little-endian) and ``.pcd`` (binary): valid returns only, with fields
  x y z (float32, m), intensity (float32, the reflectivity byte), point_index and frame (uint32),
  which Open3D, PCL, CloudCompare and Wireshark-era tools read.

Files are written to a temporary name and renamed, so a reader never sees half a file.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from drivers.fileio import atomic_write, atomic_write_bytes
from drivers.types import LidarFrame

FORMATS = (".npz", ".ply", ".pcd")

_CLOUD_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
     ("point_index", "<u4"), ("frame", "<u4")]
)  # fmt: skip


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


def _cloud(arrays: dict[str, np.ndarray]) -> np.ndarray:
    keep = (arrays["distance"] > 0) & ~arrays["missing"]
    cloud = np.empty(int(keep.sum()), dtype=_CLOUD_DTYPE)
    xyz = arrays["xyz"][keep]
    cloud["x"], cloud["y"], cloud["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    cloud["intensity"] = arrays["reflectivity"][keep]
    cloud["point_index"] = arrays["point_index"][keep]
    cloud["frame"] = arrays["frame"][keep]
    return cloud


def _ply_header(n: int) -> bytes:
    props = "".join(
        f"property {'float' if _CLOUD_DTYPE[name].kind == 'f' else 'uint'} {name}\n"
        for name in _CLOUD_DTYPE.names or ()
    )
    return (
        f"ply\nformat binary_little_endian 1.0\ncomment polarfuse ML-30S export, metres\n"
        f"element vertex {n}\n{props}end_header\n"
    ).encode("ascii")


def _pcd_header(n: int) -> bytes:
    names = _CLOUD_DTYPE.names or ()
    types = " ".join("F" if _CLOUD_DTYPE[k].kind == "f" else "U" for k in names)
    return (
        "# .PCD v0.7 - polarfuse ML-30S export, metres\nVERSION 0.7\n"
        f"FIELDS {' '.join(names)}\nSIZE {' '.join('4' for _ in names)}\nTYPE {types}\n"
        f"COUNT {' '.join('1' for _ in names)}\nWIDTH {n}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    ).encode("ascii")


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
    cloud = _cloud(arrays)
    header = _ply_header(len(cloud)) if suffix == ".ply" else _pcd_header(len(cloud))
    atomic_write_bytes(p, header + cloud.tobytes())
    return len(cloud)
