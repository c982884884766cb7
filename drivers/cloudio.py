"""The project's one point-cloud layout: PLY and PCD written and read here, KITTI ``.bin`` frames.

Every cloud the project writes (``lidar export``, ``sim render``'s ``cloud.ply``, ``fuse``'s
``fused.ply``) has the fields, in this order:

==============  ===========  ==============================================================
field           type         meaning
==============  ===========  ==============================================================
x, y, z         float32      metres, in the frame the writer names in the comment
intensity       float32      the LiDAR reflectivity byte (0–255) as a number, or the
                             writer's own intensity
dop, aop        float32      degree of linear polarization (0–1) and its angle, degrees
edge            uint8        1 where the point lies on a depth edge
source          uint8        which sensor gave the point (the writer says which code is which)
visible         uint8        1 where the camera sees the point
point_index     int32        the slot in packet order (``LidarFrame.point_index``)
frame           int32        the frame's id
==============  ===========  ==============================================================

x y z and intensity are always there; the others where the writer has them, and a writer may add
fields of its own after them. The types are the ones both Open3D readers keep with their names
(the tensor reader skips ``uint``, ``ushort``, ``short`` and ``char`` PLY properties) and that
CloudCompare shows as named scalar fields: float32, int32 and uint8 only. A field given as
another dtype is stored as the nearest of the three (floats as float32, bools and uint8 as
uint8, other integers as int32, refused if out of range).

PLY is binary little-endian 1.0, PCD is v0.7 binary; both readers here read what the writers
write and the ASCII variants. KITTI ``.bin`` (:func:`write_kitti_bin`) is the flat float32
x, y, z, reflectance record per point that the KITTI odometry set and its tools use.

Every file goes through :func:`drivers.fileio.atomic_write_parts`, the records written from
the array (no copy): a reader never sees half a file, and a full disk raises ``OutputError``
naming the final path.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from drivers.fileio import atomic_write_parts

FORMATS = (".ply", ".pcd")
# The optional fields the project knows, in file order, with their stored types.
KNOWN_FIELDS: dict[str, np.dtype] = {
    "dop": np.dtype("<f4"),
    "aop": np.dtype("<f4"),
    "edge": np.dtype("u1"),
    "source": np.dtype("u1"),
    "visible": np.dtype("u1"),
    "point_index": np.dtype("<i4"),
    "frame": np.dtype("<i4"),
}
_BASE = ("x", "y", "z", "intensity")
_NAME = re.compile(r"[a-z_][a-z0-9_]*\Z")
_PLY_NAME = {"f": "float", "i": "int", "u": "uchar"}
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
    "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4",
    "uint32": "<u4", "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}  # fmt: skip
_PCD_TYPE = {"f": "F", "i": "I", "u": "U"}


@dataclass(frozen=True)
class Cloud:
    """A cloud read back.

    xyz : (N, 3) float32, metres; intensity : (N,) float32; fields : the other fields by name,
    (N,) each, in file order; comment : the file's comment lines, joined.
    """

    xyz: np.ndarray
    intensity: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    comment: str = ""

    def __len__(self) -> int:
        return len(self.xyz)


def _stored(name: str, values: ArrayLike, n: int) -> np.ndarray:
    """``values`` as the type ``name`` is stored in (module docstring)."""
    a = np.asarray(values)
    if a.shape != (n,):
        raise ValueError(f"field {name!r} of shape {a.shape}: expected ({n},)")
    want = KNOWN_FIELDS.get(name)
    if want is None:
        if a.dtype.kind == "f":
            want = np.dtype("<f4")
        elif a.dtype.kind == "b" or a.dtype == np.uint8:
            want = np.dtype("u1")
        elif a.dtype.kind in "iu":
            want = np.dtype("<i4")
        else:
            raise ValueError(f"field {name!r} of dtype {a.dtype}: expected numbers")
    if want.kind != "f" and a.dtype.kind not in "biu":
        raise ValueError(f"field {name!r} of dtype {a.dtype}: expected integers")
    if want.kind != "f" and a.size:
        info = np.iinfo(want)
        lo, hi = int(a.min()), int(a.max())
        if lo < info.min or hi > info.max:
            raise ValueError(
                f"field {name!r} spans {lo}..{hi}: beyond {want} ({info.min}..{info.max})"
            )
    return a.astype(want)


def cloud_records(
    xyz_m: ArrayLike, intensity: ArrayLike, fields: Mapping[str, ArrayLike] | None = None
) -> np.ndarray:
    """The points as one structured array in the project's layout (module docstring).

    Parameters
    ----------
    xyz_m : (N, 3) metres.
    intensity : (N,).
    fields : optional fields by name; known names take their fixed type and place, other
        names (lower-case identifiers) follow in the order given.

    Raises
    ------
    ValueError : a shape, name, dtype or range that does not fit, naming the field.
    """
    xyz = np.asarray(xyz_m)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz_m of shape {xyz.shape}: expected (N, 3)")
    n = len(xyz)
    given = dict(fields or {})
    for name in given:
        if name in _BASE or not _NAME.match(name):
            raise ValueError(f"field name {name!r}: expected a lower-case identifier "
                             "other than x, y, z, intensity")  # fmt: skip
    order = [k for k in KNOWN_FIELDS if k in given] + [k for k in given if k not in KNOWN_FIELDS]
    columns = {"intensity": _stored("intensity", intensity, n).astype("<f4")}
    columns.update((k, _stored(k, given[k], n)) for k in order)
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
                     + [(k, v.dtype) for k, v in columns.items()])  # fmt: skip
    rec = np.empty(n, dtype=dtype)
    for axis, name in enumerate("xyz"):
        rec[name] = xyz[:, axis]
    for k, v in columns.items():
        rec[k] = v
    return rec


def _ply_header(rec: np.ndarray, comment: str) -> bytes:
    props = "".join(
        f"property {_PLY_NAME[rec.dtype[k].kind]} {k}\n" for k in rec.dtype.names or ()
    )
    comments = "".join(f"comment {line}\n" for line in comment.splitlines())
    return (
        f"ply\nformat binary_little_endian 1.0\n{comments}element vertex {len(rec)}\n"
        f"{props}end_header\n"
    ).encode("ascii")


def _pcd_header(rec: np.ndarray, comment: str) -> bytes:
    names = rec.dtype.names or ()
    comments = "".join(f"# {line}\n" for line in comment.splitlines())
    return (
        f"# .PCD v0.7 - Point Cloud Data file format\n{comments}VERSION 0.7\n"
        f"FIELDS {' '.join(names)}\n"
        f"SIZE {' '.join(str(rec.dtype[k].itemsize) for k in names)}\n"
        f"TYPE {' '.join(_PCD_TYPE[rec.dtype[k].kind] for k in names)}\n"
        f"COUNT {' '.join('1' for _ in names)}\nWIDTH {len(rec)}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(rec)}\nDATA binary\n"
    ).encode("ascii")


def write_cloud(
    path: str | os.PathLike[str],
    xyz_m: ArrayLike,
    intensity: ArrayLike,
    *,
    fields: Mapping[str, ArrayLike] | None = None,
    comment: str = "polarfuse point cloud, metres",
) -> int:
    """Write a ``.ply`` or ``.pcd`` cloud in the project's layout; return the points written.

    Parameters
    ----------
    path : ``*.ply`` or ``*.pcd`` (the suffix picks the format).
    xyz_m, intensity, fields : see :func:`cloud_records`.
    comment : a line or lines for the header (say the frame the points are in).

    Raises
    ------
    ValueError : an unknown suffix, or arrays that do not fit (see :func:`cloud_records`).
    drivers.fileio.OutputError : the file cannot be written (names the path).
    """
    p = Path(path)
    atomic_write_parts(p, cloud_buffers(_suffix(p), xyz_m, intensity, fields=fields,
                                        comment=comment))
    return len(np.asarray(xyz_m))


def _suffix(p: Path) -> str:
    suffix = p.suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(f"{p}: unknown format {suffix!r}; expected one of {', '.join(FORMATS)}")
    return suffix


def cloud_buffers(
    suffix: str,
    xyz_m: ArrayLike,
    intensity: ArrayLike,
    *,
    fields: Mapping[str, ArrayLike] | None = None,
    comment: str = "polarfuse point cloud, metres",
) -> tuple[bytes, memoryview]:
    """The header and the body :func:`write_cloud` writes, for a writer with its own file
    handling (a session's manifest). ``suffix`` is ``".ply"`` or ``".pcd"``. The body is a
    view of the records, not a copy: copying a capture's few million points into one bytes
    object held the interpreter lock ~40 ms, and the app's event loop waited on it."""
    if suffix not in FORMATS:
        raise ValueError(f"format {suffix!r}: expected one of {', '.join(FORMATS)}")
    rec = cloud_records(xyz_m, intensity, fields)
    header = _ply_header(rec, comment) if suffix == ".ply" else _pcd_header(rec, comment)
    return header, rec.view(np.uint8).data


# --------------------------------------------------------------------------------------- reading


def _header_lines(data: bytes, end_marker: bytes, name: str) -> tuple[list[str], int]:
    """The header's lines and where the body starts."""
    pos = 0
    lines: list[str] = []
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0 or len(lines) > 10_000:
            raise ValueError(f"{name}: header never ends")
        line = data[pos:nl].decode("ascii", "replace").strip()
        lines.append(line)
        pos = nl + 1
        if line.startswith(end_marker.decode()):
            return lines, pos


def _as_cloud(rec: np.ndarray, comment: str, name: str) -> Cloud:
    names = rec.dtype.names or ()
    missing = [k for k in ("x", "y", "z") if k not in names]
    if missing:
        raise ValueError(f"{name}: no {', '.join(missing)} field")
    xyz = np.stack([rec[k].astype(np.float32) for k in "xyz"], axis=1)
    inten = rec["intensity"].astype(np.float32) if "intensity" in names else (
        np.zeros(len(rec), dtype=np.float32)
    )  # fmt: skip
    others = {k: np.ascontiguousarray(rec[k]) for k in names if k not in _BASE}
    return Cloud(xyz=xyz, intensity=inten, fields=others, comment=comment)


def _read_ply(data: bytes, name: str) -> Cloud:
    lines, body = _header_lines(data, b"end_header", name)
    if not lines or lines[0] != "ply":
        raise ValueError(f"{name}: not a PLY file")
    fmt, n, in_vertex, before = "", 0, False, 0
    props: list[tuple[str, str]] = []
    comments: list[str] = []
    for line in lines[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1] if len(parts) > 1 else ""
        elif parts[0] == "comment":
            comments.append(line[len("comment") :].strip())
        elif parts[0] == "element":
            in_vertex = parts[1] == "vertex" if len(parts) > 2 else False
            if in_vertex:
                n = int(parts[2])
            elif not props:
                before += 1
        elif parts[0] == "property" and in_vertex:
            if len(parts) != 3 or parts[1] not in _PLY_TYPES:
                raise ValueError(f"{name}: unsupported vertex property {line!r}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    if before:
        raise ValueError(f"{name}: elements before the vertices are not supported")
    if fmt not in ("binary_little_endian", "ascii"):
        raise ValueError(f"{name}: PLY format {fmt!r} is not supported")
    rec = _records(data, body, props, n, binary=fmt != "ascii", name=name)
    return _as_cloud(rec, "\n".join(comments), name)


def _records(
    data: bytes, body: int, props: list[tuple[str, str]], n: int, *, binary: bool, name: str
) -> np.ndarray:
    """The ``n`` points after the header, binary (little-endian) or ASCII."""
    if binary:
        dtype = np.dtype(props)
        if len(data) - body < n * dtype.itemsize:
            raise ValueError(f"{name}: {n} points announced, the file is shorter")
        return np.frombuffer(data, dtype=dtype, count=n, offset=body)
    return _ascii_records(data[body:], props, n, name)


def _ascii_records(body: bytes, props: list[tuple[str, str]], n: int, name: str) -> np.ndarray:
    rows = body.decode("ascii", "replace").split()
    if len(rows) < n * len(props):
        raise ValueError(f"{name}: {n} points announced, the file is shorter")
    table = np.array(rows[: n * len(props)], dtype=np.float64).reshape(n, len(props))
    rec = np.empty(n, dtype=np.dtype(props))
    for j, (k, _) in enumerate(props):
        rec[k] = table[:, j]
    return rec


def _read_pcd(data: bytes, name: str) -> Cloud:
    lines, body = _header_lines(data, b"DATA", name)
    head: dict[str, list[str]] = {}
    comments = []
    for line in lines:
        if line.startswith("#"):
            comments.append(line.lstrip("# "))
        elif line:
            key, *vals = line.split()
            head[key.upper()] = vals
    try:
        names, sizes = head["FIELDS"], [int(s) for s in head["SIZE"]]
        types, n = head["TYPE"], int(head["POINTS"][0])
        counts = [int(c) for c in head.get("COUNT", ["1"] * len(names))]
        mode = head["DATA"][0]
    except (KeyError, IndexError, ValueError) as exc:
        raise ValueError(f"{name}: PCD header incomplete ({exc})") from None
    if any(c != 1 for c in counts):
        raise ValueError(f"{name}: PCD fields of COUNT > 1 are not supported")
    props = [(k, f"<{'f' if t == 'F' else 'i' if t == 'I' else 'u'}{s}")
             for k, t, s in zip(names, types, sizes, strict=True)]  # fmt: skip
    if mode not in ("binary", "ascii"):
        raise ValueError(f"{name}: PCD DATA {mode!r} is not supported")
    rec = _records(data, body, props, n, binary=mode == "binary", name=name)
    return _as_cloud(rec, "\n".join(comments[1:]), name)


def read_cloud(path: str | os.PathLike[str]) -> Cloud:
    """Read a ``.ply`` or ``.pcd`` cloud (the project's layout, or any with x y z fields).

    Raises
    ------
    ValueError : an unknown suffix or a file this reader cannot parse (names it and why).
    FileNotFoundError : no such file.
    """
    p = Path(path)
    suffix = _suffix(p)
    return decode_cloud(suffix, p.read_bytes(), name=str(p))


def decode_cloud(suffix: str, data: bytes, *, name: str = "<cloud>") -> Cloud:
    """A cloud from the bytes of a ``.ply`` or ``.pcd`` file (``name`` for messages)."""
    if suffix not in FORMATS:
        raise ValueError(f"{name}: format {suffix!r}: expected one of {', '.join(FORMATS)}")
    return _read_ply(data, name) if suffix == ".ply" else _read_pcd(data, name)


# ------------------------------------------------------------------------------------ KITTI .bin


def write_kitti_bin(path: str | os.PathLike[str], xyz_m: ArrayLike, reflectance: ArrayLike) -> int:
    """One frame as a KITTI-style ``.bin``: float32 x, y, z, reflectance per point, no header.

    Returns the points written. Raises ``ValueError`` on shapes that do not fit.
    """
    rec = cloud_records(xyz_m, reflectance)
    atomic_write_parts(Path(path), (rec.view(np.uint8).data,))
    return len(rec)


def read_kitti_bin(path: str | os.PathLike[str]) -> Cloud:
    """A KITTI-style ``.bin`` frame: xyz (N, 3) float32 and its reflectance as ``intensity``."""
    data = Path(path).read_bytes()
    if len(data) % 16:
        raise ValueError(f"{path}: {len(data)} bytes is not a whole number of 16-byte points")
    a = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
    return Cloud(xyz=a[:, :3].copy(), intensity=a[:, 3].copy())
