"""Run in a child on an Xvfb display (``tests.gui.xvfb.run_gl``): the GL side of the GUI.

``screens OUT_DIR`` — the whole app on the sim bench with the real 3D view: screenshots of each
page, and the 3D view's framebuffer checked; prints one JSON line.
``orbit N_POINTS SECONDS`` — the cloud view alone with N random points, rotated continuously:
frames per second, points drawn while turning and once still, the longest paint, the GUI
thread's event-loop latency; prints one JSON line (``bench_gui``).
``live SECONDS`` — the whole app on the sim bench with the 3D view turning all the time: the GUI
thread's event-loop latency, camera frames dropped by the capture, LiDAR packets lost.
``capture OUT_SESSION FRAMES_PER_ANGLE`` — the same with a capture from the Capture page: the
GUI thread's event-loop latency from Start until S0/DoP/AoP are shown.
``floor SECONDS`` — an idle one-label app: the event-loop latency of the machine alone.
"""

from __future__ import annotations

import gc
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PySide6 import QtCore, QtWidgets

from tests.gui import shots


def _pump(app: QtWidgets.QApplication, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 20)
        time.sleep(0.005)

def _wait_for(app: QtWidgets.QApplication, ready: Callable[[], bool], what: str,
              timeout_s: float = 60.0) -> None:
    """Pump events until ``ready()``, then 2 s more for the rates to settle; a bench that
    never gets there is an error naming ``what``, not a figure taken on no data."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not ready():
        _pump(app, 0.1)
    if not ready():
        raise RuntimeError(f"no {what} within {timeout_s:.0f} s")
    _pump(app, 2.0)


def _spin(view: object) -> QtCore.QTimer:
    """A started timer turning ``view`` by 1° every 20 ms (a CloudView; others stay still)."""
    from app.gui.views import CloudView

    spin = QtCore.QTimer()
    spin.setInterval(20)
    if isinstance(view, CloudView):
        spin.timeout.connect(lambda: view.orbit(1.0, 0.0))
    spin.start()
    return spin


def screens(out: Path, sessions_dir: Path | None = None) -> dict[str, object]:
    from app.gui.app import build
    from app.gui.simbench import SimBench
    from app.gui.views import CloudView
    from sim.bench import default_cal_path

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    result: dict[str, object] = {"platform": app.platformName()}
    with SimBench() as bench:
        g = build(bench.start(), cal=str(default_cal_path()), sessions_dir=sessions_dir or out)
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
            fb = shots.to_array(view.grab().toImage())
            result["cloud_nonblack"] = float((fb.max(axis=2) > 30).mean())
            result["cloud_points"] = view.drawn_points
        pixels = shots.save(g.window, out / "devices_gl.png")
        result["window_colours"] = shots.distinct_colours(pixels)
        g.window.tabs.setCurrentWidget(g.window.page("Sessions"))
        _pump(app, 0.5)
        shots.save(g.window, out / "sessions_gl.png")
        complete = [r for r in g.window.page("Sessions").rows if r.complete]
        capture = g.window.page("Capture")
        if complete:  # a finished session opened: its means and S0/DoP/AoP
            g.window.set_session(complete[0].path)
            end = time.monotonic() + 30
            while time.monotonic() < end and capture.polar is None:
                _pump(app, 0.1)
        g.window.tabs.setCurrentWidget(capture)
        _pump(app, 0.5)
        shots.save(g.window, out / "capture_gl.png")
        g.close()
    return result


def _thread_times_s() -> tuple[float, float]:
    """The calling thread's (CPU time run, time runnable but waiting for a core) so far, s:
    Linux's schedstat; elsewhere its CPU time and 0."""
    try:
        with open("/proc/thread-self/schedstat") as f:
            run_ns, wait_ns, _ = f.read().split()
        return int(run_ns) / 1e9, int(wait_ns) / 1e9
    except OSError:
        return time.thread_time(), 0.0


class LoopLatency:
    """A 10 ms precise timer on the GUI thread: how late each tick fires is how long the loop
    was held (the figure, a timer's lateness and nothing else).

    Beside it, to tell whose a stall was: between two ticks, the GUI thread's own CPU time and
    its time runnable but waiting for a core another process or thread held (schedstat); and
    every pause of the cyclic garbage collector (a collection on any thread holds them all).
    """

    TICK_S = 0.01

    def __init__(self) -> None:
        self.lateness: list[float] = []
        self.run_s: list[float] = []
        self.wait_s: list[float] = []
        self.gc_pauses: list[tuple[int, float]] = []  # (generation, seconds)
        self._gc_t0 = 0.0
        gc.callbacks.append(self._gc)
        self.timer = QtCore.QTimer()
        # PySide makes its Qt enums on first use (tens of ms for Qt's namespace): the clock
        # starts after that, with the timer, or the first tick would time the probe itself.
        self.timer.setTimerType(QtCore.Qt.TimerType.PreciseTimer)
        self.timer.setInterval(round(self.TICK_S * 1000))
        self.timer.timeout.connect(self._tick)
        self._last = time.perf_counter()
        self._times = _thread_times_s()
        self.timer.start()

    def _gc(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._gc_t0 = time.perf_counter()
        else:
            self.gc_pauses.append((info["generation"], time.perf_counter() - self._gc_t0))

    def _tick(self) -> None:
        now = time.perf_counter()
        times = _thread_times_s()
        self.lateness.append(now - self._last - self.TICK_S)
        self.run_s.append(times[0] - self._times[0])
        self.wait_s.append(times[1] - self._times[1])
        self._last, self._times = now, times

    def stop(self) -> None:
        self.timer.stop()
        if self._gc in gc.callbacks:
            gc.callbacks.remove(self._gc)

    def worst_ms(self) -> float:
        return 1000 * max(self.lateness, default=0.0)

    def p99_ms(self) -> float:
        return 1000 * float(np.percentile(self.lateness, 99)) if self.lateness else 0.0

    def summary(self) -> dict[str, float]:
        """The figures: the longest stall and the p99 (ms); of the longest, the GUI thread's
        own CPU, its wait for a core and its sleep; the most GUI-thread CPU between two ticks
        (the app's longest hold of its own loop); the longest collector pause and the full
        collections."""
        worst = int(np.argmax(self.lateness)) if self.lateness else None
        return {"loop_latency_max_ms": self.worst_ms(), "loop_latency_p99_ms": self.p99_ms(),
                "loop_stall_run_ms": 1000 * self.run_s[worst] if worst is not None else 0.0,
                "loop_stall_wait_ms": 1000 * self.wait_s[worst] if worst is not None else 0.0,
                # the rest of that interval the thread slept: on the interpreter lock another
                # thread held, on the display server, or in the tick's own 10 ms wait
                "loop_stall_asleep_ms": (1000 * (self.TICK_S + self.lateness[worst]
                                                 - self.run_s[worst] - self.wait_s[worst])
                                         if worst is not None else 0.0),
                "loop_stall_tick": worst if worst is not None else -1,
                "loop_run_max_ms": 1000 * max(self.run_s, default=0.0),
                "gc_pause_max_ms": 1000 * max((p for _, p in self.gc_pauses), default=0.0),
                "gc_full_collections": sum(1 for g, _ in self.gc_pauses if g == 2)}


def _run_loop(app: QtWidgets.QApplication, seconds: float,
              until: Callable[[], bool] | None = None) -> None:
    """The event loop itself (``exec``, as ``polarfuse gui`` runs it, not a polling loop) for
    ``seconds`` or until ``until()``, looked at every 50 ms."""
    loop = QtCore.QEventLoop()
    t0 = time.monotonic()
    check = QtCore.QTimer()
    check.setInterval(50)
    check.timeout.connect(lambda: loop.quit() if time.monotonic() - t0 >= seconds or
                          (until is not None and until()) else None)
    check.start()
    loop.exec()
    check.stop()


def _sender_stats(bench: object) -> dict[str, int]:
    """The sim bench's own frame accounting (``sim serve``'s status answer)."""
    child = getattr(bench, "child", None)
    assert child is not None
    stats: dict[str, int] = child.ask({"cmd": "status"}, "stats")
    return stats


def live(seconds: float) -> dict[str, object]:
    """Camera frames are counted at both ends: the sender's (frames planned, skipped behind by
    its renderer, dropped for a client that did not read: ``sim serve``'s own counters) and the
    receiver's (sequence gaps, the reader queue's drops)."""
    from app.gui.app import build
    from app.gui.simbench import SimBench
    from sim.bench import default_cal_path

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    with SimBench() as bench:
        g = build(bench.start(), cal=str(default_cal_path()))
        g.window.show()
        page = g.window.page("Devices")
        _wait_for(app, lambda: page.lidar.last_panorama is not None, "a LiDAR panorama")
        cam, lidar = g.devices.camera, g.devices.lidar
        assert cam is not None and lidar is not None
        drop0, frames0, cc0 = cam.dropped, cam.frames, cam.counters()
        lost0 = lidar.counters()["packets"]["missing"]
        rx0 = lidar.counters()["packets"]["received"]
        sent0 = _sender_stats(bench)
        spin = _spin(page.lidar.cloud)
        latency = LoopLatency()
        _run_loop(app, seconds)
        spin.stop()
        latency.stop()
        sent1, cc1 = _sender_stats(bench), cam.counters()
        c = lidar.counters()["packets"]
        result = {"seconds": seconds, **latency.summary(),
                  "camera_frames": cam.frames - frames0, "camera_dropped": cam.dropped - drop0,
                  "camera_seq_gaps": cc1["seq_gaps"] - cc0["seq_gaps"],
                  "camera_reader_dropped": cc1["dropped"] - cc0["dropped"],
                  "camera_planned": sent1["camera_frames"] - sent0["camera_frames"],
                  "camera_sender_skipped": (sent1["frames_skipped_behind"]
                                            - sent0["frames_skipped_behind"]),
                  "camera_sender_dropped_slow_client": (
                      sent1["frames_dropped_for_slow_clients"]
                      - sent0["frames_dropped_for_slow_clients"]),
                  "camera_sender_late": (sent1["camera_late_frames"]
                                         - sent0["camera_late_frames"]),
                  "camera_render_ms_max": sent1.get("render_ms_max", 0.0),
                  "camera_render_cpu_ms_mean": sent1.get("render_cpu_ms_mean", 0.0),
                  "camera_shown": g.bridge.counts["camera_out"],
                  "lidar_packets": c["received"] - rx0, "lidar_lost": c["missing"] - lost0,
                  "platform": app.platformName()}
        g.close()
    return result


def capture(out: Path, frames_per_angle: int) -> dict[str, object]:
    """A capture from the Capture page on the live sim bench, the 3D view turning throughout:
    the GUI thread's event-loop latency from Start to the S0/DoP/AoP shown; with
    ``GL_PROBE_PROFILE`` set, the GUI thread's 15 costliest functions (own time) too."""
    import cProfile
    import io
    import pstats

    from app.gui.app import build
    from app.gui.simbench import SimBench
    from sim.bench import default_cal_path

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    with SimBench() as bench:
        g = build(bench.start(), cal=str(default_cal_path()), sessions_dir=out.parent)
        g.window.show()
        devices, page = g.window.page("Devices"), g.window.page("Capture")
        _wait_for(app, lambda: devices.lidar.last_panorama is not None
                  and page.start_btn.isEnabled(), "a LiDAR panorama and Start enabled")
        spin = _spin(devices.lidar.cloud)
        page.out.setText(str(out))
        page.frames.setValue(frames_per_angle)
        prof = cProfile.Profile() if os.environ.get("GL_PROBE_PROFILE") else None
        latency = LoopLatency()
        t0 = time.monotonic()
        if prof is not None:
            prof.enable()
        page.start_btn.click()
        _run_loop(app, 240, lambda: page.polar is not None or
                  (page.result is not None and not page.result.ok))
        if prof is not None:
            prof.disable()
        spin.stop()
        latency.stop()
        result: dict[str, object] = {
            "capture_s": time.monotonic() - t0, **latency.summary(),
            "shown": page.polar is not None,
            "error": None if page.result is None or page.result.ok else page.result.error,
            "platform": app.platformName()}
        if prof is not None:
            text = io.StringIO()
            pstats.Stats(prof, stream=text).sort_stats("tottime").print_stats(15)
            result["profile"] = text.getvalue()[-4000:]
        g.close()
    return result


def floor(seconds: float) -> dict[str, object]:
    """An app of one label, idle: the event-loop latency the machine alone gives (the floor
    the other figures stand on; on a shared machine it is the load, not the app). The label
    is shown and painted before the timer starts: its first paint (fonts, the window's
    mapping) is start-up, not idling."""
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    label = QtWidgets.QLabel("idle")
    label.show()
    _pump(app, 0.5)
    latency = LoopLatency()
    _run_loop(app, seconds)
    latency.stop()
    return {"seconds": seconds, **latency.summary(), "platform": app.platformName()}


def orbit(n_points: int, seconds: float) -> dict[str, object]:
    from app.gui.views import CloudView

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    view = CloudView()
    view.resize(800, 600)
    view.show()
    rng = np.random.default_rng(0)
    xyz = (rng.normal(size=(n_points, 3)) * [4.0, 3.0, 1.0] + [0.0, 6.0, 0.0]).astype(np.float32)
    latency = LoopLatency()  # from the cloud's arrival on: set_cloud is GUI-thread work too
    t_set = time.perf_counter()
    view.set_cloud(xyz, values=xyz[:, 2])  # coloured and sampled on the view's worker
    set_cloud_s = time.perf_counter() - t_set
    while view.points_in("cloud") < n_points and time.perf_counter() - t_set < 30:
        _pump(app, 0.02)
    ready_s = time.perf_counter() - t_set
    _pump(app, 0.5)
    frames = 0
    paints: list[float] = []
    drawn_moving = []
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        view.orbit(2.0, 0.0)
        view.repaint()  # synchronous: the frame's whole render and blit
        paints.append(view.last_paint_s)
        drawn_moving.append(view.drawn_points)
        app.processEvents()
        frames += 1
    fps = frames / (time.perf_counter() - t0)
    t_still = time.perf_counter()  # still: the worker renders the whole cloud, the GUI shows it
    while time.perf_counter() - t_still < 30 and (view.is_moving() or
                                                  view.drawn_points < min(n_points,
                                                                          view.max_points_still)):
        _pump(app, 0.05)
    still_wait_s = time.perf_counter() - t_still
    view.repaint()
    latency.stop()
    shot = shots.save(view, Path(os.environ.get("GL_PROBE_SHOT", "/dev/null/x.png"))) \
        if os.environ.get("GL_PROBE_SHOT") else shots.to_array(view.grab().toImage())
    return {"fps": fps, "points": n_points, "drawn_moving": int(np.median(drawn_moving)),
            "drawn_still": view.drawn_points, "max_paint_ms": 1000 * max(paints),
            "median_paint_ms": 1000 * float(np.median(paints)),
            "still_paint_ms": 1000 * view.last_paint_s,
            "still_render_ms": 1000 * view.last_still_s,
            "still_after_ms": 1000 * still_wait_s, "set_cloud_ms": 1000 * set_cloud_s,
            "cloud_ready_ms": 1000 * ready_s,
            "max_loop_latency_ms": latency.worst_ms(),
            "nonblack": float((shot.max(axis=2) > 30).mean()),
            "platform": app.platformName()}


def main(argv: list[str]) -> int:
    if argv[:1] == ["screens"]:
        result = screens(Path(argv[1]), Path(argv[2]) if len(argv) > 2 else None)
    elif argv[:1] == ["live"]:
        result = live(float(argv[1]))
    elif argv[:1] == ["capture"]:
        result = capture(Path(argv[1]), int(argv[2]))
    elif argv[:1] == ["floor"]:
        result = floor(float(argv[1]))
    elif argv[:1] == ["orbit"]:
        result = orbit(int(argv[1]), float(argv[2]))
    else:
        raise SystemExit(f"usage: {__doc__}")
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
