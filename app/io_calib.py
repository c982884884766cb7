"""The files of the calibration commands, read and written at the edge: PAIRS.csv, K.json and
CALIB.json. The numbers they hold are checked by the fusion records they become
(:class:`fusion.pairs.Pairs`, :func:`fusion.camera.camera_from_dict`,
:func:`fusion.calibration.read_calibration`); this module adds the file and line to each message.

PAIRS.csv has the header ``u,v,x,y,z`` followed by any of ``sigma_px,dop,aop,intensity``:
pixels in OpenCV's convention ((0, 0) = centre of the top-left pixel), metres in the LiDAR frame,
the pixel's standard deviation in pixels, DoP in [0, 1], AoP in degrees and the LiDAR's
reflectivity byte (0–255).
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from app.common import to_json
from drivers.fileio import atomic_write_bytes, atomic_write_text
from fusion.calibration import Calibration, read_calibration
from fusion.camera import Camera, camera_from_dict
from fusion.pairs import Pairs

REQUIRED = ("u", "v", "x", "y", "z")
OPTIONAL = ("sigma_px", "dop", "aop", "intensity")

T = TypeVar("T")


def _read_json(path: str | Path) -> Any:
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{p}: is a folder, not a JSON file")
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: no such file") from None
    except UnicodeDecodeError:
        raise ValueError(f"{p}: not UTF-8 text (a JSON file is expected)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: line {exc.lineno}: not JSON ({exc.msg})") from None


def _parsed(path: str | Path, parse: Callable[[Any], T]) -> T:
    """``parse`` of the JSON document in ``path``, its errors prefixed with the file's name."""
    try:
        return parse(_read_json(path))
    except ValueError as exc:
        if str(exc).startswith(f"{path}:"):
            raise
        raise ValueError(f"{path}: {exc}") from None


def read_camera_json(path: str | Path) -> Camera:
    """A :class:`Camera` from a K.json file; ``ValueError`` naming the file and key when bad."""
    return _parsed(path, camera_from_dict)


def load_calibration(path: str | Path) -> Calibration:
    """A :class:`Calibration` from a CALIB.json file (:func:`fusion.calibration.read_calibration`:
    K, dist, R, t and size needed, the rest optional); ``ValueError`` naming the file and key."""
    return _parsed(path, read_calibration)


def write_json(path: str | Path, doc: Any) -> None:
    """Write ``doc`` as strict JSON (:func:`app.common.to_json`) through the atomic writer."""
    atomic_write_text(path, to_json(doc) + "\n")


def read_pairs_csv(path: str | Path) -> Pairs:
    """Read PAIRS.csv; every problem raises ``ValueError`` naming the file and line."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{p}: is a folder, not a CSV file")
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    # utf-8-sig: spreadsheets save CSV with a byte-order mark, which would spoil the header.
    try:
        with p.open(newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except UnicodeDecodeError as exc:
        raw = p.read_bytes()
        lineno = raw[: exc.start].count(b"\n") + 1
        raise ValueError(f"{p}: line {lineno}: not UTF-8 text (a CSV file is expected)") from None
    if not rows:
        raise ValueError(f"{p}: line 1: empty file, expected header {','.join(REQUIRED)}")
    header = [h.strip() for h in rows[0]]
    if tuple(header[:5]) != REQUIRED:
        raise ValueError(f"{p}: line 1: header must start with {','.join(REQUIRED)}, got "
                         f"{','.join(header)}")
    extra = header[5:]
    for name in extra:
        if name not in OPTIONAL:
            raise ValueError(f"{p}: line 1: unknown column {name!r} (optional: "
                             f"{','.join(OPTIONAL)})")
    if len(set(extra)) != len(extra):
        raise ValueError(f"{p}: line 1: a column appears twice")
    values = []
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise ValueError(f"{p}: line {lineno}: {len(row)} fields, header has {len(header)}")
        try:
            numbers = [float(c) for c in row]
        except ValueError:
            raise ValueError(f"{p}: line {lineno}: not a number in {','.join(row)!r}") from None
        for name, x in zip(header, numbers, strict=True):
            if not np.isfinite(x):
                raise ValueError(f"{p}: line {lineno}: {name} is {x}")
        rec = dict(zip(header, numbers, strict=True))
        if "sigma_px" in rec and rec["sigma_px"] <= 0:
            raise ValueError(f"{p}: line {lineno}: sigma_px must be > 0, got {rec['sigma_px']}")
        if "dop" in rec and not 0.0 <= rec["dop"] <= 1.0:
            raise ValueError(f"{p}: line {lineno}: dop must be in [0, 1], got {rec['dop']}")
        if "intensity" in rec and not 0.0 <= rec["intensity"] <= 255.0:
            raise ValueError(f"{p}: line {lineno}: intensity must be 0..255, got "
                             f"{rec['intensity']}")
        values.append(numbers)
    if not values:
        raise ValueError(f"{p}: no data lines after the header")
    table = np.asarray(values, dtype=np.float64)
    col = {name: table[:, i] for i, name in enumerate(header)}
    return Pairs(
        uv_px=table[:, 0:2],
        xyz_m=table[:, 2:5],
        sigma_px=col.get("sigma_px"),
        dop=col.get("dop"),
        aop_deg=col.get("aop"),
        intensity=col.get("intensity"),
        source=str(p),
    )


def write_pairs_csv(path: str | Path, pairs: Pairs) -> None:
    """Write ``pairs`` in the PAIRS.csv layout (only the optional columns it has)."""
    cols: list[tuple[str, np.ndarray]] = [
        ("u", pairs.uv_px[:, 0]), ("v", pairs.uv_px[:, 1]),
        ("x", pairs.xyz_m[:, 0]), ("y", pairs.xyz_m[:, 1]), ("z", pairs.xyz_m[:, 2]),
    ]
    for name, value in (("sigma_px", pairs.sigma_px), ("dop", pairs.dop),
                        ("aop", pairs.aop_deg), ("intensity", pairs.intensity)):
        if value is not None:
            cols.append((name, value))
    table = np.column_stack([c for _, c in cols])
    header = ",".join(n for n, _ in cols)
    buf = io.BytesIO()
    np.savetxt(buf, table, delimiter=",", header=header, comments="", fmt="%.10g")
    atomic_write_bytes(path, buf.getvalue())
