"""Run in a child on an Xvfb display (``tests.gui.xvfb.run_gl``): the GL side of the GUI.

``screens OUT_DIR`` — the whole app on the sim bench with the real 3D view: screenshots of each
page, and the 3D view's framebuffer checked; prints one JSON line.
``orbit N_POINTS SECONDS`` — the cloud view alone with N random points, rotated continuously:
frames per second, points drawn while turning and once still, the longest paint, the GUI
thread's event-loop latency; prints one JSON line (``bench_gui``).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from PySide6 import QtCore, QtWidgets

from tests.gui import shots


def _pump(app: QtWidgets.QApplication, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 20)
        time.sleep(0.005)


def screens(out: Path) -> dict[str, object]:
    from app.gui.app import build
    from app.gui.simbench import SimBench
    from app.gui.views import CloudView
    from sim.bench import default_cal_path

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    result: dict[str, object] = {"platform": app.platformName()}
    with SimBench() as bench:
        g = build(bench.start(), cal=str(default_cal_path()), sessions_dir=out)
        g.window.show()
        page = g.window.page("Devices")
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (page.lidar.last_panorama is not None
                                                   and page.camera.view.shown > 2):
            _pump(app, 0.1)
        _pump(app, 1.0)
        view = page.lidar.cloud
        result["cloud_view"] = type(view).__name__
        if isinstance(view, CloudView):
            fb = shots.to_array(view.gl.grabFramebuffer())
            result["cloud_nonblack"] = float((fb.max(axis=2) > 30).mean())
            result["cloud_points"] = view.drawn_points
        pixels = shots.save(g.window, out / "devices_gl.png")
        result["window_colours"] = shots.distinct_colours(pixels)
        g.close()
    return result


def orbit(n_points: int, seconds: float) -> dict[str, object]:
    from app.gui.views import CloudView, colours_by

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    view = CloudView()
    view.resize(800, 600)
    view.show()
    rng = np.random.default_rng(0)
    xyz = (rng.normal(size=(n_points, 3)) * [4.0, 3.0, 1.0] + [0.0, 6.0, 0.0]).astype(np.float32)
    view.set_cloud(xyz, colours_by(xyz[:, 2]))
    _pump(app, 0.5)
    lateness: list[float] = []
    tick_s = 0.01
    last = [time.perf_counter()]

    def tick() -> None:  # a 10 ms timer: how late it fires is how long the loop was held
        now = time.perf_counter()
        lateness.append(now - last[0] - tick_s)
        last[0] = now

    timer = QtCore.QTimer()
    timer.setInterval(round(tick_s * 1000))
    timer.timeout.connect(tick)
    timer.start()
    frames = 0
    paints: list[float] = []
    drawn_moving = []
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        view.orbit(2.0, 0.0)
        p0 = time.perf_counter()
        view.gl.repaint()
        paints.append(time.perf_counter() - p0)
        drawn_moving.append(view.drawn_points)
        app.processEvents()
        frames += 1
    fps = frames / (time.perf_counter() - t0)
    timer.stop()
    _pump(app, 0.6)  # still: the whole cloud comes back
    p0 = time.perf_counter()
    view.gl.repaint()
    still_paint_s = time.perf_counter() - p0
    return {"fps": fps, "points": n_points, "drawn_moving": int(np.median(drawn_moving)),
            "drawn_still": view.drawn_points, "max_paint_ms": 1000 * max(paints),
            "still_paint_ms": 1000 * still_paint_s,
            "max_loop_latency_ms": 1000 * max(lateness, default=0.0),
            "platform": app.platformName()}


def main(argv: list[str]) -> int:
    if argv[:1] == ["screens"]:
        result = screens(Path(argv[1]))
    elif argv[:1] == ["orbit"]:
        result = orbit(int(argv[1]), float(argv[2]))
    else:
        raise SystemExit(f"usage: {__doc__}")
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
