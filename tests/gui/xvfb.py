"""A private Xvfb for the GL checks (pyqtgraph.opengl needs GLX; ``offscreen`` has no GL).

Used by the GL tests and by ``bench_gui``: each runs its GL work in a child interpreter with
``DISPLAY`` pointing here and ``QT_QPA_PLATFORM=xcb``, so the main test process keeps the
offscreen platform for the widget tests.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def xvfb_path() -> str | None:
    return shutil.which("Xvfb")


@contextlib.contextmanager
def xvfb(*, screen: str = "1400x1000x24") -> Iterator[str]:
    """Run Xvfb on a free display number; yields ``":N"`` (``-displayfd`` tells which)."""
    exe = xvfb_path()
    if exe is None:
        raise FileNotFoundError("Xvfb not installed (sh .ci/system-deps xvfb)")
    r, w = os.pipe()
    proc = subprocess.Popen([exe, "-displayfd", str(w), "-screen", "0", screen, "-nolisten",
                             "tcp", "-noreset"], pass_fds=(w,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    os.close(w)
    if hasattr(os, "sched_setaffinity"):
        # Every core, as a display server has: ``make bench`` pins its own process to one core,
        # and a pinned Xvfb made the app's paints wait for that core.
        os.sched_setaffinity(proc.pid, set(range(os.cpu_count() or 1)))
    try:
        with os.fdopen(r) as f:
            num = f.readline().strip()
        if not num:
            raise RuntimeError("Xvfb did not start")
        yield f":{num}"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def gl_env(display: str) -> dict[str, str]:
    """The environment of a child that draws GL on ``display``."""
    env = dict(os.environ)
    env.pop("QT_QPA_PLATFORM", None)
    env.pop("WAYLAND_DISPLAY", None)
    env.update(DISPLAY=display, QT_QPA_PLATFORM="xcb", PYTHONPATH=str(REPO),
               XDG_RUNTIME_DIR=tempfile.mkdtemp(prefix="xdg-"))
    return env


def run_gl(module: str, *args: str, display: str, timeout_s: float = 120.0
           ) -> subprocess.CompletedProcess[str]:
    """``python -m module args`` on ``display``; output captured."""
    return subprocess.run([sys.executable, "-m", module, *args], env=gl_env(display),
                          cwd=REPO, capture_output=True, text=True, timeout=timeout_s)
