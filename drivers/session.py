"""The session folder (DESIGN.md, "The session folder"): one capture on disk, readable at any time.

Layout::

    SESSION/
      session.json          manifest: schema, created, devices, settings, every file with sha256
      streams/              raw, as it came off the wires (polarizer.jsonl, camera/, lidar.pcap)
      capture/              products (I000.tiff ... I135.tiff, cloud.ply)
      truth.json, truth.npz simulated sessions only

Every file goes in through a :class:`SessionWriter`. Whole files are written atomically (a temporary
file in the same folder, then ``os.replace``), so a reader never sees half a PNG. Streams that grow
(``polarizer.jsonl``, ``camera/index.csv``) are appended line by line and flushed, so a crash or an
unplug leaves every line already received on disk. The manifest itself is rewritten atomically
after every file, so it always lists what is there; for a stream still growing at the time of a
crash its size and sha256 lag by the lines after the last manifest write, which :func:`verify`
reports as a mismatch rather than an unreadable session.

A manifest of another schema version is refused with a message naming that version.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import logging
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.cloudio import Cloud, cloud_buffers, decode_cloud
from drivers.fileio import AppendStream, atomic_write, atomic_write_parts
from drivers.jsonsafe import dumps, plain

log = logging.getLogger(__name__)

SCHEMA = "polarfuse.session/1"
MANIFEST = "session.json"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_rel(rel: str) -> str:
    """A path inside the session, POSIX-spelled; absolute paths and ``..`` are refused."""
    p = Path(rel)
    if p.is_absolute() or ".." in p.parts or not p.parts:
        raise ValueError(f"session path {rel!r}: must be relative and stay inside the session")
    return p.as_posix()


class SessionWriter:
    """Writes one session folder; every file it writes is listed in the manifest with its sha256.

    Parameters
    ----------
    path : the session folder; created if absent. An existing manifest there is refused unless
        ``overwrite`` (a new session must not silently merge with an old one).
    created : ISO 8601 creation time; now (UTC) when omitted.
    overwrite : replace the session already in the folder: every file its manifest lists is
        removed first, so no stream of the old session is appended to and no stale file stays.
    """

    def __init__(
        self, path: str | os.PathLike[str], *, created: str | None = None, overwrite: bool = False
    ) -> None:
        self.root = Path(path)
        if (self.root / MANIFEST).exists() and not overwrite:
            raise ValueError(f"{self.root / MANIFEST}: a session already exists here")
        if self.root.exists() and not self.root.is_dir():
            raise ValueError(f"{self.root}: not a folder")
        if overwrite:
            _remove_listed(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.manifest: dict[str, Any] = {
            "schema": SCHEMA,
            "created": created or _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "devices": {},
            "settings": {},
            "files": {},
        }
        self._streams: dict[str, AppendStream] = {}
        self._write_manifest()

    # -- manifest ---------------------------------------------------------------------------
    def update(self, **fields: Any) -> None:
        """Set top-level manifest fields (``devices``, ``settings``, ``angles_reached_deg`` ...)."""
        for key in ("schema", "files"):
            if key in fields:
                raise ValueError(f"manifest field {key!r} is maintained by the writer")
        self.manifest.update(plain(fields, non_finite="refuse"))
        self._write_manifest()

    def _record(self, rel: str) -> None:
        p = self.root / rel
        self.manifest["files"][rel] = {"sha256": _sha256(p), "bytes": p.stat().st_size}

    def _write_manifest(self) -> None:
        text = dumps(self.manifest, non_finite="refuse", sort_keys=True) + "\n"
        atomic_write(self.root / MANIFEST, lambda f: f.write(text.encode()))

    # -- whole files ------------------------------------------------------------------------
    def write_bytes(self, rel: str, data: bytes) -> Path:
        """Write one whole file atomically and list it in the manifest."""
        return self.write_parts(rel, (data,))

    def write_parts(self, rel: str, parts: Iterable[bytes | memoryview]) -> Path:
        """:meth:`write_bytes` of buffers written one after the other, not joined first."""
        rel = _check_rel(rel)
        path = self.root / rel
        atomic_write_parts(path, parts)
        self._record(rel)
        self._write_manifest()
        return path

    def write_json(self, rel: str, payload: Any) -> Path:
        text = dumps(payload, non_finite="refuse") + "\n"
        return self.write_bytes(rel, text.encode())

    def write_npz(self, rel: str, **arrays: np.ndarray) -> Path:
        import io

        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
        return self.write_bytes(rel, buf.getvalue())

    def write_image(self, rel: str, image: np.ndarray) -> Path:
        """PNG (8-bit, lossless) or TIFF (float32 kept as float32), chosen by the extension."""
        import cv2

        ext = Path(rel).suffix.lower()
        if ext not in (".png", ".tiff", ".tif"):
            raise ValueError(f"{rel}: image extension must be .png or .tiff")
        if ext == ".png" and image.dtype != np.uint8:
            raise ValueError(f"{rel}: PNG frames are uint8, got {image.dtype}")
        ok, enc = cv2.imencode(ext, image)
        if not ok:
            raise ValueError(f"{rel}: could not encode the image")
        return self.write_bytes(rel, enc.tobytes())

    def write_ply(self, rel: str, xyz_m: np.ndarray, intensity: np.ndarray, *,
                  fields: Mapping[str, np.ndarray] | None = None) -> Path:
        """A point cloud in the project's one PLY layout (:mod:`drivers.cloudio`).

        xyz_m : (N, 3) metres; intensity : (N,) the reflectivity byte, stored as float32;
        fields : further named (N,) arrays (point_index, frame, …), as cloudio stores them.
        """
        try:
            parts = cloud_buffers(".ply", xyz_m, intensity, fields=fields,
                                  comment="polarfuse session cloud, LiDAR frame, metres")
        except ValueError as exc:
            raise ValueError(f"{rel}: {exc}") from exc
        return self.write_parts(rel, parts)

    def add_file(self, rel: str) -> Path:
        """List a file written in place by someone else (e.g. a pcap writer) in the manifest."""
        rel = _check_rel(rel)
        path = self.root / rel
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file to add to the session")
        self._record(rel)
        self._write_manifest()
        return path

    def path(self, rel: str) -> Path:
        """Where ``rel`` lives, its folder created (for writers that stream into a file)."""
        p = self.root / _check_rel(rel)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    # -- growing streams --------------------------------------------------------------------
    def append_line(self, rel: str, line: str) -> None:
        """Append one line to a growing stream and flush it to the kernel at once."""
        rel = _check_rel(rel)
        f = self._streams.get(rel)
        if f is None:
            f = AppendStream(self.path(rel))
            self._streams[rel] = f
            self.manifest["files"].setdefault(rel, {"sha256": None, "bytes": 0})
            self._write_manifest()
        f.write(line.rstrip("\n").encode() + b"\n")

    def append_jsonl(self, rel: str, record: dict[str, Any]) -> None:
        self.append_line(rel, dumps(record, non_finite="refuse", indent=None))

    def flush(self) -> None:
        """Sync every open stream and bring its size and sha256 in the manifest up to date."""
        for rel, f in self._streams.items():
            f.sync()
            self._record(rel)
        self._write_manifest()

    def close(self) -> None:
        self.flush()
        for f in self._streams.values():
            f.close()
        self._streams.clear()

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _remove_listed(root: Path) -> None:
    """Remove the files an existing manifest in ``root`` lists (those inside it), then the manifest.

    Streams are appended to, so a replaced session must not leave its old lines for the new one.
    """
    mpath = root / MANIFEST
    if not mpath.is_file():
        return
    try:
        listed = json.loads(mpath.read_text()).get("files", {})
    except (json.JSONDecodeError, AttributeError) as exc:
        raise ValueError(
            f"{mpath}: not a session manifest; remove the folder to replace it") from exc
    for rel in listed:
        try:
            (root / _check_rel(rel)).unlink(missing_ok=True)
        except ValueError:
            log.warning("%s: file %r lies outside the session; left alone", mpath, rel)
    mpath.unlink()


@dataclass
class Session:
    """A session folder opened for reading: the manifest and paths into the folder."""

    root: Path
    manifest: dict[str, Any] = field(default_factory=dict)

    @property
    def files(self) -> dict[str, dict[str, Any]]:
        return dict(self.manifest.get("files", {}))

    def path(self, rel: str) -> Path:
        return self.root / _check_rel(rel)

    def read_json(self, rel: str) -> Any:
        return json.loads(self.path(rel).read_text())

    def read_npz(self, rel: str) -> dict[str, np.ndarray]:
        with np.load(self.path(rel)) as z:
            return {k: z[k] for k in z.files}

    def read_image(self, rel: str) -> np.ndarray:
        import cv2

        img = cv2.imread(str(self.path(rel)), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"{self.path(rel)}: not a readable image")
        return img

    def read_ply(self, rel: str) -> Cloud:
        """The cloud of a PLY in the session (:func:`drivers.cloudio.decode_cloud`)."""
        return decode_cloud(".ply", self.path(rel).read_bytes(), name=str(self.path(rel)))

    def camera_index(self) -> list[dict[str, str]]:
        """Rows of ``streams/camera/index.csv`` as dicts of strings (the CSV's header names)."""
        import csv

        with self.path("streams/camera/index.csv").open(newline="") as f:
            return list(csv.DictReader(f))


def open_session(path: str | os.PathLike[str]) -> Session:
    """Open a session folder for reading.

    Raises
    ------
    FileNotFoundError : no ``session.json`` in ``path``.
    ValueError : the manifest is not JSON, or is of another schema (the message names it).
    """
    root = Path(path)
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise FileNotFoundError(f"{mpath}: no session manifest")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{mpath}: line {exc.lineno}: not JSON ({exc.msg})") from exc
    schema = manifest.get("schema") if isinstance(manifest, dict) else None
    if schema != SCHEMA:
        raise ValueError(
            f"{mpath}: session schema {schema!r} is not supported (this reader reads {SCHEMA!r})"
        )
    return Session(root=root, manifest=manifest)


def verify(session: Session, *, only: Iterable[str] | None = None) -> list[str]:
    """Files whose content differs from the manifest, as ``["rel: why", ...]``; empty if none."""
    problems = []
    for rel, entry in session.files.items():
        if only is not None and rel not in set(only):
            continue
        p = session.path(rel)
        if not p.is_file():
            problems.append(f"{rel}: missing")
        elif entry.get("sha256") is None:
            problems.append(f"{rel}: stream never closed, no sha256 recorded")
        elif entry.get("sha256") != _sha256(p):
            problems.append(f"{rel}: sha256 differs from the manifest")
    return problems
