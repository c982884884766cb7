"""The bench configuration file: where each device is and what the bench's fixed numbers are.

Read by ``capture``, ``fuse`` and the GUI, so the ports and paths are written down once. TOML;
every key optional; relative paths are relative to the file's folder. Found at ``--bench FILE``,
else ``$POLARFUSE_BENCH``, else ``~/.config/polarfuse/bench.toml`` (absent: all defaults)::

    [polarizer]
    port = "/dev/serial/by-id/usb-polarfuse_polarizer_3F2A09C1-if00"  # or leave out: USB 1209:0001
    zero_offset_deg = -1.66      # the film's axis at the home flag, from calibration

    [camera]
    url = "/dev/video0"          # or tcp://127.0.0.1:PORT (the sim's frame stream)
    exposure_s = 0.040           # the timing model (recorded in every session)
    latency_s = 0.012
    field_order = "top-first"
    black_level_dn = 16.0        # nominal, when no dark capture is made

    [lidar]
    source = "udp://0.0.0.0:2368" # or a port number
    device_ip = "192.168.1.200"
    cal = "ML30S_A1_Default.cal"

    [calibration]
    K = "K.json"                 # camera intrinsics (polarfuse camera intrinsics)
    calib = "CALIB.json"         # LiDAR → camera (polarfuse calibrate)

    [capture]
    frames_per_angle = 8
    settle_s = 0.060

An unknown table or key, or a value of the wrong type, is refused naming the file and the key.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

__all__ = ["BenchConfig", "default_path", "load_bench_config"]


@dataclass(frozen=True)
class PolarizerCfg:
    port: str | None = None
    zero_offset_deg: float = 0.0


@dataclass(frozen=True)
class CameraCfg:
    url: str | None = None
    exposure_s: float = 0.040
    latency_s: float = 0.012
    field_order: str = "top-first"
    black_level_dn: float = 16.0


@dataclass(frozen=True)
class LidarCfg:
    source: str | None = None
    device_ip: str | None = None
    cal: Path | None = None


@dataclass(frozen=True)
class CalibrationCfg:
    K: Path | None = None
    calib: Path | None = None


@dataclass(frozen=True)
class CaptureCfg:
    frames_per_angle: int = 8
    settle_s: float = 0.060


@dataclass(frozen=True)
class BenchConfig:
    """The whole file; ``path`` is where it was read from (None: defaults only)."""

    polarizer: PolarizerCfg = field(default_factory=PolarizerCfg)
    camera: CameraCfg = field(default_factory=CameraCfg)
    lidar: LidarCfg = field(default_factory=LidarCfg)
    calibration: CalibrationCfg = field(default_factory=CalibrationCfg)
    capture: CaptureCfg = field(default_factory=CaptureCfg)
    path: Path | None = None

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"path": None if self.path is None else str(self.path)}
        for f in fields(self):
            if f.name != "path":
                sect = getattr(self, f.name)
                out[f.name] = {k.name: (str(v) if isinstance(v := getattr(sect, k.name), Path)
                                        else v) for k in fields(sect)}
        return out


_SECTIONS = {"polarizer": PolarizerCfg, "camera": CameraCfg, "lidar": LidarCfg,
             "calibration": CalibrationCfg, "capture": CaptureCfg}
_TYPES: dict[str, tuple[type, ...]] = {
    "str | None": (str,), "float": (int, float), "int": (int,), "Path | None": (str,),
    "str": (str,),
}


def default_path() -> Path:
    env = os.environ.get("POLARFUSE_BENCH")
    if env:
        return Path(env)
    return Path.home() / ".config" / "polarfuse" / "bench.toml"


def _section(path: Path, name: str, raw: Any) -> Any:
    cls = _SECTIONS[name]
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: [{name}] must be a table")
    known = {f.name: f for f in fields(cls)}
    values: dict[str, Any] = {}
    for key, value in raw.items():
        f = known.get(key)
        if f is None:
            raise ValueError(f"{path}: [{name}] {key}: unknown key; known: {', '.join(known)}")
        want = _TYPES[str(f.type)]
        if isinstance(value, bool) or not isinstance(value, want):
            raise ValueError(f"{path}: [{name}] {key}: expected {f.type!s}, "
                             f"got {value!r}")
        if str(f.type) == "Path | None":
            values[key] = (path.parent / str(value)).resolve()
        elif str(f.type) == "float":
            values[key] = float(value)  # type: ignore[arg-type]  # int or float, checked above
        else:
            values[key] = value
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: [{name}]: {exc}") from exc


def load_bench_config(path: str | os.PathLike[str] | None = None) -> BenchConfig:
    """Read the bench file at ``path`` (None: the default place, which may be absent).

    Raises
    ------
    FileNotFoundError : an explicitly given file is missing.
    ValueError : not TOML, or an unknown or ill-typed key (the message names the file and key).
    """
    explicit = path is not None
    p = Path(path) if path is not None else default_path()
    if not p.is_file():
        if explicit or os.environ.get("POLARFUSE_BENCH"):
            raise FileNotFoundError(f"{p}: no such bench file")
        return BenchConfig()
    try:
        raw = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: not a TOML bench file ({exc})") from exc
    sections: dict[str, Any] = {}
    for name, value in raw.items():
        if name not in _SECTIONS:
            raise ValueError(f"{p}: [{name}]: unknown table; known: {', '.join(_SECTIONS)}")
        sections[name] = _section(p, name, value)
    return BenchConfig(**sections, path=p)
