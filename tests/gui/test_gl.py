"""The GL views under Xvfb (xcb + Mesa llvmpipe), each in a child on a private X display, and
``polarfuse gui`` run whole; the widget tests in this process stay on ``offscreen``."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

from tests.gui.xvfb import REPO, gl_env, run_gl, xvfb, xvfb_path

pytestmark = pytest.mark.skipif(xvfb_path() is None, reason="Xvfb not installed (make test "
                                "installs it: sh .ci/system-deps xvfb)")


@pytest.fixture(scope="module")
def display():
    with xvfb() as d:
        yield d


@pytest.mark.slow
def test_devices_page_draws_the_live_cloud_in_3d(display, screenshots):
    r = run_gl("tests.gui.gl_probe", "screens", str(screenshots), display=display,
               timeout_s=300)  # the bench, three connections and GL on a loaded machine
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["platform"] == "xcb" and res["cloud_view"] == "CloudView"
    assert res["cloud_points"] > 40_000  # one ML-30S frame of the room: most of 51,200 slots
    assert res["cloud_nonblack"] > 0.05  # the cloud is drawn, not a black framebuffer
    assert res["window_colours"] > 200
    assert (screenshots / "devices_gl.png").stat().st_size > 20_000


@pytest.mark.slow
def test_polarfuse_gui_starts_the_bench_and_stops_it_on_exit(display):
    r = subprocess.run([sys.executable, "-m", "app.cli", "gui", "--quit-after", "4",
                        "--log-level", "info"], env=gl_env(display), cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r"sim bench (\d+): Endpoints", r.stderr)
    assert m, r.stderr[-2000:]
    assert not os.path.exists(f"/proc/{m.group(1)}")  # the child bench is gone with the app
    assert "camera tcp://127.0.0.1" in r.stderr and "connected" in r.stderr


@pytest.mark.slow
def test_gui_without_a_display_says_so():
    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM")}
    r = subprocess.run([sys.executable, "-m", "app.cli", "gui"], env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "no display" in r.stderr and "make demo" in r.stderr
    assert "Traceback" not in r.stderr
