"""2D–3D correspondences (pixel ↔ LiDAR point) and their CSV file.

PAIRS.csv has the header ``u,v,x,y,z`` followed by any of ``sigma_px,dop,aop,intensity``:
pixels in OpenCV's convention ((0, 0) = centre of the top-left pixel), metres in the LiDAR frame,
the pixel's standard deviation in pixels, DoP in [0, 1], AoP in degrees and the LiDAR's
reflectivity byte (0–255).
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

REQUIRED = ("u", "v", "x", "y", "z")
OPTIONAL = ("sigma_px", "dop", "aop", "intensity")


@dataclass(frozen=True)
class Pairs:
    """N correspondences.

    uv_px : ndarray (N, 2), float64, pixels.
    xyz_m : ndarray (N, 3), float64, metres, LiDAR frame.
    sigma_px : ndarray (N,) or None — per-pair pixel standard deviation (None: 1 px each).
    dop : ndarray (N,) or None — degree of linear polarization at the pixel, [0, 1].
    aop_deg : ndarray (N,) or None — angle of polarization at the pixel, degrees.
    intensity : ndarray (N,) or None — LiDAR reflectivity byte, 0–255.
    source : where the pairs came from, for messages.
    """

    uv_px: np.ndarray
    xyz_m: np.ndarray
    sigma_px: np.ndarray | None = None
    dop: np.ndarray | None = None
    aop_deg: np.ndarray | None = None
    intensity: np.ndarray | None = None
    source: str = "pairs"

    def __post_init__(self) -> None:
        uv = np.asarray(self.uv_px, dtype=np.float64)
        xyz = np.asarray(self.xyz_m, dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"{self.source}: uv_px must be (N, 2), got {uv.shape}")
        if xyz.shape != (uv.shape[0], 3):
            raise ValueError(f"{self.source}: xyz_m must be ({uv.shape[0]}, 3), got {xyz.shape}")
        object.__setattr__(self, "uv_px", uv)
        object.__setattr__(self, "xyz_m", xyz)
        for name in ("sigma_px", "dop", "aop_deg", "intensity"):
            value = getattr(self, name)
            if value is not None:
                arr = np.asarray(value, dtype=np.float64).ravel()
                if arr.shape != (uv.shape[0],):
                    raise ValueError(
                        f"{self.source}: {name} has {arr.size} values for {uv.shape[0]} pairs"
                    )
                object.__setattr__(self, name, arr)
        for name, arr in self._columns().items():
            bad = np.flatnonzero(~np.isfinite(arr).all(axis=1) if arr.ndim == 2
                                 else ~np.isfinite(arr))
            if bad.size:
                raise ValueError(f"{self.source}: row {bad[0]}: non-finite {name}")
        if self.sigma_px is not None and np.any(self.sigma_px <= 0):
            bad_row = int(np.flatnonzero(self.sigma_px <= 0)[0])
            raise ValueError(f"{self.source}: row {bad_row}: sigma_px must be > 0")

    def _columns(self) -> dict[str, np.ndarray]:
        cols = {"uv_px": self.uv_px, "xyz_m": self.xyz_m}
        for name in ("sigma_px", "dop", "aop_deg", "intensity"):
            value = getattr(self, name)
            if value is not None:
                cols[name] = value
        return cols

    def __len__(self) -> int:
        return int(self.uv_px.shape[0])

    @property
    def sigma(self) -> np.ndarray:
        """Per-pair pixel σ, 1 px where none was given, shape (N,)."""
        return np.ones(len(self)) if self.sigma_px is None else self.sigma_px

    @property
    def has_polarization(self) -> bool:
        return self.dop is not None and self.aop_deg is not None and self.intensity is not None

    def subset(self, index: np.ndarray) -> Pairs:
        """The pairs at ``index`` (integer or boolean array)."""

        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[index]

        return Pairs(
            self.uv_px[index],
            self.xyz_m[index],
            pick(self.sigma_px),
            pick(self.dop),
            pick(self.aop_deg),
            pick(self.intensity),
            self.source,
        )


def read_pairs_csv(path: str | Path) -> Pairs:
    """Read PAIRS.csv; every problem raises ``ValueError`` naming the file and line."""
    p = Path(path)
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
    np.savetxt(path, table, delimiter=",", header=header, comments="", fmt="%.10g")
