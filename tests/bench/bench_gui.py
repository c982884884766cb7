"""Figures of the desktop app: the 3D view on this machine (no GPU), and the GUI thread's
event-loop latency with the live sim bench and the 3D view turning.

Each runs in a child interpreter on a private Xvfb (xcb; ``tests.gui.gl_probe``), allowed every
core as the app would be. The cloud is 1.3 M points, about a 25-frame session's raw accumulated
cloud; while the view turns it draws a uniform sample of 60 k of them on the GUI thread, and
once still its worker renders all of them and the GUI thread only shows the image. The machine
is shared: each figure is an upper bound under the load of the moment.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

from tests.bench.run import Case, Measurement
from tests.gui.xvfb import REPO, gl_env, xvfb, xvfb_path

CLOUD_POINTS = 1_300_000
ORBIT_S = 8.0
LIVE_S = 60.0
CAPTURE_FRAMES = 4  # per angle: the glass-door capture
CAPTURE_RUNS = 3  # one capture's longest stall is one draw: the rows are the worst capture's
FLOOR_S = 20.0


def _on() -> str:
    """What a figure ran on, with the 1-minute load average when it was taken."""
    return f"Xvfb, 800×600, all cores, load {os.getloadavg()[0]:.1f}"


def _unpin() -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))


@functools.cache
def _probe(*args: str) -> dict[str, float]:
    with xvfb() as display:
        r = subprocess.run([sys.executable, "-m", "tests.gui.gl_probe", *args],
                           env=gl_env(display), cwd=REPO, capture_output=True, text=True,
                           timeout=LIVE_S + 120, preexec_fn=_unpin)
    if r.returncode != 0:
        raise RuntimeError(f"gl_probe {' '.join(args)} failed: {r.stderr[-1500:]}")
    out: dict[str, float] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def _orbit() -> dict[str, float]:
    return _probe("orbit", str(CLOUD_POINTS), str(ORBIT_S))


def _live() -> dict[str, float]:
    return _probe("live", str(LIVE_S))


@functools.cache
def _capture() -> dict[str, float]:
    runs = []
    for _ in range(CAPTURE_RUNS):
        with tempfile.TemporaryDirectory(prefix="bench-gui-") as tmp:
            runs.append(_probe("capture", str(Path(tmp) / "session"), str(CAPTURE_FRAMES)))
    return max(runs, key=lambda r: r["loop_latency_max_ms"])


def _floor() -> dict[str, float]:
    return _probe("floor", str(FLOOR_S))


def _loop_cases(what: str, probe: Callable[[], dict[str, float]]) -> list[Case]:
    """The event-loop figures of one probe: the longest stall (a 10 ms timer's lateness) and
    its p99; of the longest, the GUI thread's own CPU, its wait for a core and the rest, asleep
    (on the interpreter lock another thread held, on Xvfb, or the tick's own wait); the most CPU
    the GUI thread spent between two ticks; the longest garbage-collector pause."""
    rows = [("longest event-loop stall", "loop_latency_max_ms"),
            ("event-loop stall p99", "loop_latency_p99_ms"),
            ("longest stall: GUI thread's own CPU", "loop_stall_run_ms"),
            ("longest stall: GUI thread waiting for a core", "loop_stall_wait_ms"),
            ("longest stall + 10 ms tick: GUI thread asleep (GIL, X)", "loop_stall_asleep_ms"),
            ("most GUI-thread CPU between two ticks", "loop_run_max_ms"),
            ("longest garbage-collector pause", "gc_pause_max_ms")]
    return [Case(f"{what}, {name}",
                 lambda key=key: Measurement(probe()[key], "ms", _on())) for name, key in rows]


def cases() -> list[Case]:
    if xvfb_path() is None:
        return []
    return [
        Case("gui 3D view turning, 1.3 M-point cloud, fps",
             lambda: Measurement(_orbit()["fps"], "fps", _on())),
        Case("gui 3D view turning, points drawn",
             lambda: Measurement(_orbit()["drawn_moving"], "points", _on())),
        Case("gui 3D view still, points drawn",
             lambda: Measurement(_orbit()["drawn_still"], "points", _on())),
        Case("gui 3D view still, one paint of the still cloud",
             lambda: Measurement(_orbit()["still_paint_ms"], "ms", _on())),
        Case("gui 3D view still, whole-cloud render on the worker",
             lambda: Measurement(_orbit()["still_render_ms"], "ms", _on())),
        Case("gui 3D view turning, longest paint",
             lambda: Measurement(_orbit()["max_paint_ms"], "ms", _on())),
        Case("gui 3D view set_cloud of 1.3 M points, GUI thread",
             lambda: Measurement(_orbit()["set_cloud_ms"], "ms", _on())),
        Case("gui 3D view set_cloud to turn, turning, still: longest event-loop stall",
             lambda: Measurement(_orbit()["max_loop_latency_ms"], "ms", _on())),
        *_loop_cases(f"gui live bench {LIVE_S:g} s + 3D turning", _live),
        Case(f"gui live bench {LIVE_S:g} s, camera frames dropped by the capture",
             lambda: Measurement(_live()["camera_reader_dropped"]
                                 + _live()["camera_sender_dropped_slow_client"], "frames", _on())),
        Case(f"gui live bench {LIVE_S:g} s, camera frames the sim skipped (never sent)",
             lambda: Measurement(_live()["camera_sender_skipped"], "frames", _on())),
        Case(f"gui live bench {LIVE_S:g} s, camera sequence gaps seen by the app",
             lambda: Measurement(_live()["camera_seq_gaps"], "frames", _on())),
        Case(f"gui live bench {LIVE_S:g} s, camera frames captured",
             lambda: Measurement(_live()["camera_frames"], "frames", _on())),
        Case(f"gui live bench {LIVE_S:g} s + 3D turning, LiDAR packets lost",
             lambda: Measurement(_live()["lidar_lost"], "packets", _on())),
        *_loop_cases(f"gui capture {CAPTURE_FRAMES}/angle + 3D turning, worst of {CAPTURE_RUNS}",
                     _capture),
        *_loop_cases(f"gui idle one-label app {FLOOR_S:g} s (the machine's)", _floor),
    ]
