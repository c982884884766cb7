"""The capture's cycle on the live simulated bench against its physical floor.

``polarfuse capture --sim glass-cart --frames-per-angle 8`` runs as a user runs it (the capture and
its ``sim serve`` child allowed both cores); ``cycle_s`` is from the move to 0° (homing excluded)
to the last frame kept. The floor is Σ over the four angles of the move's time by the controller's
motion profile (its own vmax and amax, read back from the session's byte log) + settle + N frame
periods. Goal: cycle / floor ≤ 1.10.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from tests.bench.run import Case, Measurement

REPO = Path(__file__).resolve().parents[2]
FRAMES = 8


def _profile(session: Path) -> dict[str, float]:
    """The controller's vmax and amax, from its GET reply in the session's byte log."""
    from drivers.polarizer_link import read_byte_log
    from drivers.polarizer_protocol import LineSplitter, Reply, parse_line

    split = LineSplitter()
    for _, direction, data in read_byte_log(session / "streams" / "polarizer.jsonl"):
        if direction != "rx":
            continue
        for line in split.feed(data):
            msg = parse_line(line)
            if isinstance(msg, Reply) and "vmax" in msg.fields and "amax" in msg.fields:
                return {"vmax": float(msg.fields["vmax"]), "amax": float(msg.fields["amax"])}
    raise ValueError(f"{session}: no GET reply in the byte log")


def _figures() -> dict[str, float]:
    from app.acquire import CameraTiming, CaptureSettings, physical_floor_s
    from drivers.session import open_session

    all_cores = set(range(os.cpu_count() or 1))

    def unpin() -> None:
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, all_cores)

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "S"
        proc = subprocess.run(
            [sys.executable, "-m", "app.cli", "capture", "--sim", "glass-cart",
             "--frames-per-angle", str(FRAMES), "--out", str(out), "--json",
             "--log-level", "error"],
            cwd=REPO, capture_output=True, text=True, timeout=900, preexec_fn=unpin)
        if proc.returncode != 0:
            raise RuntimeError(f"capture --sim failed ({proc.returncode}): {proc.stderr[-500:]}")
        summary = json.loads(proc.stdout)
        cap = open_session(out).manifest["settings"]["capture"]
        timing = {**cap["timing"], "size_px": tuple(cap["timing"]["size_px"])}
        settings = CaptureSettings(frames_per_angle=FRAMES, settle_s=cap["settle_s"],
                                   timing=CameraTiming(**timing))
        floor = physical_floor_s(settings, **_profile(out))
    return {"cycle_s": float(summary["cycle_s"]), "floor_s": floor,
            "ratio": float(summary["cycle_s"]) / floor,
            "gaps": float(summary["camera_gaps"])}


_cache: dict[str, float] = {}


def _figure(key: str) -> float:
    if not _cache:
        _cache.update(_figures())
    return _cache[key]


def cases() -> list[Case]:
    on = "capture --sim glass-cart, 8 frames/angle, with sim serve on 2 cores"
    return [
        Case("capture: cycle", lambda: Measurement(_figure("cycle_s"), "s", on)),
        Case("capture: physical floor", lambda: Measurement(_figure("floor_s"), "s", on)),
        Case("capture: cycle / floor (goal <= 1.10)",
             lambda: Measurement(_figure("ratio"), "x", on)),
        Case("capture: camera frames lost", lambda: Measurement(_figure("gaps"), "frames", on)),
    ]
