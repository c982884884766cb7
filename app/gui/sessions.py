"""What the Sessions page lists about each session folder, read through ``drivers.session``.

No Qt. A session is *complete* when its manifest lists every capture product (the four
per-angle images and the cloud) and the polarizer reached all four angles; a capture cancelled
midway is listed, readable, and marked incomplete with what it lacks.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

from drivers.session import MANIFEST, open_session, verify

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

CAPTURE_PRODUCTS = ("capture/I000.tiff", "capture/I045.tiff", "capture/I090.tiff",
                    "capture/I135.tiff", "capture/cloud.ply")
ANGLES = ("0", "45", "90", "135")


@dataclass(frozen=True)
class SessionInfo:
    """One row of the list: ``error`` is set (and the rest empty) when the folder is unreadable."""

    path: Path
    created: str = ""
    scene: str = ""
    devices: tuple[str, ...] = ()
    simulated: bool = False
    complete: bool = False
    lacks: tuple[str, ...] = field(default_factory=tuple)
    n_files: int = 0
    error: str = ""


def summarize(path: str | os.PathLike[str]) -> SessionInfo:
    """The row for one session folder (never raises for a bad folder: ``error`` says why)."""
    root = Path(path)
    try:
        s = open_session(root)
    except (ValueError, OSError) as exc:
        return SessionInfo(root, error=str(exc))
    m = s.manifest
    files = s.files
    devices = m.get("devices") or {}
    reached = m.get("angles_reached_deg") or {}
    lacks = [rel for rel in CAPTURE_PRODUCTS if rel not in files]
    lacks += [f"angle {a}°" for a in ANGLES if a not in reached]
    if m.get("complete") is False:  # the capture said so itself (cancelled, failed)
        why = (m.get("interrupted") or {}).get("why", "marked incomplete")
        lacks = [str(why), *lacks]
    return SessionInfo(
        root, created=str(m.get("created", "")),
        scene=str((m.get("settings") or {}).get("scene", "")),
        devices=tuple(sorted(devices)),
        simulated=any(bool(d.get("simulated")) for d in devices.values() if isinstance(d, dict)),
        complete=not lacks, lacks=tuple(lacks), n_files=len(files))


def scan(folder: str | os.PathLike[str]) -> list[SessionInfo]:
    """Every session folder directly in ``folder`` (and ``folder`` itself if it is one), newest
    first by their manifests' creation time."""
    root = Path(folder)
    if not root.is_dir():
        raise NotADirectoryError(f"{root}: not a folder")
    candidates = [root] if (root / MANIFEST).is_file() else []
    candidates += sorted(p for p in root.iterdir() if (p / MANIFEST).is_file())
    rows = [summarize(p) for p in candidates]
    return sorted(rows, key=lambda r: r.created, reverse=True)


def check(path: str | os.PathLike[str]) -> list[str]:
    """``drivers.session.verify`` of one folder: ``["rel: why", ...]``, empty when intact."""
    return verify(open_session(path))
