"""``polarfuse session info|verify SESSION``: what a session folder holds, and whether it is whole.

verify exits
  0  a complete session whose every file matches the manifest (size and sha256);
  4  an incomplete one (a capture interrupted, killed or failed) whose files are intact as far as
     they go: whole files match their sha256, growing streams (the byte log, the camera index, the
     pcap) parse to their last record; the message names what is missing;
  2  not a session (no manifest, not JSON, another schema), or a corrupt or missing file.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.common import EXIT_OK, EXIT_USAGE, emit, group

log = logging.getLogger(__name__)

EXIT_INCOMPLETE = 4
_STREAMS = ("streams/polarizer.jsonl", "streams/camera/index.csv", "streams/lidar.pcap")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    verbs = group(sub, "session", help="session folders: what they hold, whether they are whole",
                  common=common)
    for name, func, text in (("info", cmd_info, "summarise a session"),
                             ("verify", cmd_verify, "check every file against the manifest")):
        p = verbs.add_parser(name, parents=[common], help=text, description=text)
        p.add_argument("session", help="the session folder")
        p.set_defaults(func=func)


@dataclass
class Verdict:
    """The outcome of :func:`check_session`."""

    code: int
    complete: bool
    problems: list[str] = field(default_factory=list)  # corrupt or missing files
    missing: list[str] = field(default_factory=list)  # what an incomplete capture lacks
    files: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {"code": self.code, "complete": self.complete, "problems": self.problems,
                "missing": self.missing, "files": self.files}


def _stream_intact(path: Path, rel: str) -> str | None:
    """Why a growing stream is not intact (None when it parses to its last whole record)."""
    if rel.endswith(".pcap"):
        from drivers.pcap import read_frames

        try:
            for _ in read_frames(path):
                pass
        except ValueError as exc:
            return str(exc)
        return None
    lines = path.read_bytes().split(b"\n")
    body = lines[:-1]  # a last line cut short by a kill: what was whole before it counts
    if rel.endswith(".jsonl"):
        for i, line in enumerate(body, 1):
            try:
                rec = json.loads(line)
                rec["t_ns"], rec["dir"], rec["data"]
            except (ValueError, KeyError, TypeError):
                return f"line {i}: not a byte-log record"
        return None
    rows = list(csv.reader(line.decode(errors="replace") for line in body))
    if rows and any(len(r) != len(rows[0]) for r in rows):
        bad = next(i for i, r in enumerate(rows, 1) if len(r) != len(rows[0]))
        return f"line {bad}: {len(rows[bad - 1])} fields, the header has {len(rows[0])}"
    return None


def check_session(root: str | Path) -> Verdict:
    """Check a session folder (see the module docstring for the codes)."""
    from drivers.session import open_session, verify

    try:
        s = open_session(root)
    except (FileNotFoundError, ValueError) as exc:
        return Verdict(EXIT_USAGE, False, [str(exc)])
    m = s.manifest
    complete = m.get("complete", True) is True  # sessions from before the flag were whole
    v = Verdict(EXIT_OK, complete, files=len(s.files))
    for problem in verify(s):
        rel = problem.split(": ", 1)[0]
        if not complete and rel in _STREAMS and s.path(rel).is_file():
            why = _stream_intact(s.path(rel), rel)  # still growing when the capture stopped
            if why is not None:
                v.problems.append(f"{rel}: {why}")
            continue
        v.problems.append(problem)
    if not complete:
        interrupted = m.get("interrupted") or {}
        v.missing = list(interrupted.get("missing") or [])
        if not v.missing:
            v.missing = [f"capture/I{a:03d}.tiff" for a in (0, 45, 90, 135)
                         if f"capture/I{a:03d}.tiff" not in s.files]
    if v.problems:
        v.code = EXIT_USAGE
    elif not complete:
        v.code = EXIT_INCOMPLETE
    return v


def cmd_verify(args: argparse.Namespace) -> int:
    v = check_session(args.session)
    if v.code == EXIT_OK:
        text = f"{args.session}: complete, {v.files} files match the manifest"
    elif v.code == EXIT_INCOMPLETE:
        what = ", ".join(v.missing) or "the end of the capture"
        text = f"{args.session}: incomplete but intact ({v.files} files); missing: {what}"
    else:
        text = f"{args.session}: " + "; ".join(v.problems[:5]) + (
            f" (and {len(v.problems) - 5} more)" if len(v.problems) > 5 else "")
    if args.json:
        emit(args, {"session": args.session, **v.as_dict()})
    elif v.code == EXIT_OK:
        emit(args, {}, text=text)
    else:
        print(f"polarfuse: {text}", file=sys.stderr)
    return v.code


def cmd_info(args: argparse.Namespace) -> int:
    from drivers.session import open_session

    s = open_session(args.session)
    m = s.manifest
    size = sum(int(e.get("bytes") or 0) for e in s.files.values())
    settings = m.get("settings", {})
    capture = settings.get("capture", {})
    info = {
        "session": args.session, "created": m.get("created"),
        "complete": m.get("complete", True), "status": m.get("status"),
        "interrupted": m.get("interrupted"),
        "devices": m.get("devices", {}), "scene": settings.get("scene"),
        "frames_per_angle": m.get("frames_per_angle"),
        "angles_reached_deg": m.get("angles_reached_deg", {}),
        "frames_kept": {k: len(v) for k, v in (m.get("frames_kept") or {}).items()},
        "cycle_s": m.get("cycle_s"), "counts": m.get("counts"),
        "timing": capture.get("timing"), "files": len(s.files), "bytes": size,
    }
    angles = ", ".join(f"{k}->{v:.3f}" for k, v in info["angles_reached_deg"].items())
    text = (f"{args.session}: created {info['created']}, "
            f"{'complete' if info['complete'] else 'INCOMPLETE'}, {info['files']} files "
            f"({size / 1e6:.1f} MB); angles {angles or 'none'}; frames kept "
            f"{info['frames_kept'] or 'none'}; cycle "
            f"{'-' if info['cycle_s'] is None else format(info['cycle_s'], '.3f')} s")
    emit(args, info, text=text)
    return EXIT_OK
