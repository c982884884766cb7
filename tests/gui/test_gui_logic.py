"""The GUI's plain-Python parts, without Qt: lights, imaging, sessions, the child bench line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app.cmd_gui import has_display
from app.gui import health, sessions
from app.gui.controllers import RecentCount
from app.gui.imaging import FrameAverager, colour_levels, fps_of, panorama, stretch_u8
from app.gui.simbench import Endpoints
from drivers.session import SessionWriter


def test_polarizer_light_follows_homed_and_fault():
    kw = dict(port="/dev/ttyACM0", deg=45.0, moving=False, target_deg=45.0)
    assert health.polarizer_state(homed=True, error=None, **kw).health is health.Health.GREEN
    amber = health.polarizer_state(homed=False, error=None, **{**kw, "deg": None})
    assert amber.health is health.Health.AMBER and "not homed" in amber.reason
    red = health.polarizer_state(homed=True, error=(7, "stall"), **kw)
    assert red.health is health.Health.RED and "fault 7: stall" in red.reason


@pytest.mark.parametrize(("fps", "recent", "since", "want"), [
    (25.0, 0, 0.1, health.Health.GREEN),
    (25.0, 3, 0.1, health.Health.AMBER),
    (20.0, 0, 0.1, health.Health.AMBER),
    (25.0, 0, 2.0, health.Health.RED),
])
def test_camera_light(fps, recent, since, want):
    st = health.camera_state(url="tcp://x:1", fps=fps, dropped_recent=recent, dropped_total=recent,
                             frames=100, since_last_s=since)
    assert st.health is want


def test_lidar_light_names_the_loss():
    c = {"packets": {"received": 100, "missing": 4, "malformed": 1, "duplicated": 0,
                     "out_of_order": 0}, "frames": 3, "rcvbuf_bytes": 8 << 20}
    st = health.lidar_state(url="udp://:2368", packets_per_s=1600, lost_recent=5, counters=c,
                            since_last_s=0.1)
    assert st.health is health.Health.AMBER and "missing 4, malformed 1" in st.reason
    ok = health.lidar_state(url="udp://:2368", packets_per_s=1600, lost_recent=0, counters=c,
                            since_last_s=0.1)
    assert ok.health is health.Health.GREEN
    small = health.lidar_state(url="u", packets_per_s=1600, lost_recent=0,
                               counters={**c, "rcvbuf_bytes": 212992}, since_last_s=0.1)
    assert small.health is health.Health.AMBER and "rmem_max" in small.reason
    gone = health.lidar_state(url="u", packets_per_s=0, lost_recent=0, counters=c,
                              since_last_s=3.0)
    assert gone.health is health.Health.RED and "no packet for 3.0 s" in gone.reason


def test_recent_count_forgets_after_the_window():
    rc = RecentCount(window_s=10.0)
    assert rc.update(0.0, 0) == 0
    assert rc.update(1.0, 5) == 5
    assert rc.update(9.0, 5) == 5
    assert rc.update(12.0, 5) == 0  # the loss at t=1 is older than 10 s


def test_averager_is_the_mean_of_the_last_n(rng):
    frames = rng.integers(0, 256, size=(10, 4, 5), dtype=np.uint8)
    av = FrameAverager(3)
    for f in frames:
        mean = av.push(f)
    np.testing.assert_allclose(mean, frames[-3:].astype(np.float64).mean(0), atol=1e-4)
    av.set_n(2)
    np.testing.assert_allclose(av.push(frames[0]), (frames[-1] + frames[0].astype(float)) / 2,
                               atol=1e-4)
    with pytest.raises(ValueError, match="n: 0"):
        av.set_n(0)


def test_averaging_brings_a_low_light_scene_out_of_the_noise(rng):
    # A 3 DN step under 10 DN of noise, as at 1e-3 lx: after the stretch of 16 averaged frames
    # the two halves are told apart, in one frame they are not.
    truth = np.full((96, 128), 16.0)
    truth[:, 64:] += 3.0
    frames = np.clip(truth + rng.normal(0, 10, (16, *truth.shape)), 0, 255).astype(np.uint8)
    one = stretch_u8(frames[0].astype(np.float32)).astype(float)
    av = FrameAverager(16)
    for f in frames:
        mean = av.push(f)
    many = stretch_u8(mean).astype(float)

    def separation(img):
        left, right = img[:, :64], img[:, 64:]
        return (right.mean() - left.mean()) / math.sqrt((left.var() + right.var()) / 2)

    assert separation(many) > 1.0 > separation(one) * 3


def test_stretch_maps_percentiles_to_full_scale():
    img = np.arange(1000, dtype=np.float32).reshape(25, 40)
    out = stretch_u8(img, lo_pct=0, hi_pct=100, gamma=1.0, step=1)
    assert out.min() == 0 and out.max() == 255
    assert abs(int(out.flat[500]) - round(500 / 999 * 255)) <= 1
    assert not stretch_u8(np.full((4, 4), 7.0)).any()
    with pytest.raises(ValueError, match="gamma"):
        stretch_u8(img, gamma=0)


def test_colour_levels_from_a_sample_match_the_whole_image(rng):
    # a DoP-like image with NaN holes (dark pixels): the sampled 1st/99th percentiles within
    # 3 % of the range of those of every finite pixel: 4 standard deviations of the 99th
    # percentile of ~70 k samples of this distribution (0.66 %), 8 steps of a 256-entry map
    img = rng.gamma(2.0, 0.05, size=(576, 720)).astype(np.float32)
    img[rng.random(img.shape) < 0.3] = np.nan
    want = np.percentile(img[np.isfinite(img)], [1, 99])
    got = colour_levels(img)
    span = want[1] - want[0]
    assert abs(got[0] - want[0]) < 0.03 * span and abs(got[1] - want[1]) < 0.03 * span
    # 1-D values (a cloud's reflectivity) are sampled too; a sparse image is not missed
    vals = img[np.isfinite(img)]
    assert abs(colour_levels(vals)[1] - want[1]) < 0.03 * span
    sparse = np.full((1024, 1024), np.nan, np.float32)  # sampled every 4th pixel each way
    sparse[1, 1], sparse[2, 3] = 0.2, 0.6  # neither on that grid
    lo, hi = colour_levels(sparse)
    assert 0.2 <= lo < 0.21 and 0.59 < hi <= 0.6
    assert colour_levels(np.full((8, 8), np.nan)) == (0.0, 1.0)


def test_panorama_puts_a_slot_where_its_direction_points():
    az = np.radians([-60.0, 0.0, 60.0])
    el = np.radians([10.0, 0.0, -10.0])
    img = panorama(az, el, np.array([1.0, 2.0, 3.0]), np.array([True, True, False]),
                   shape=(21, 121), extent_deg=(-60.5, 60.5, -10.5, 10.5))
    assert img[0, 0] == 1.0  # highest elevation in row 0, leftmost azimuth in column 0
    assert img[10, 60] == 2.0
    assert np.isnan(img[20, 120])  # not valid: not drawn
    assert np.isfinite(img).sum() == 2


def test_fps_of_frame_times():
    t = [int(i * 40e6) for i in range(26)]
    assert fps_of(t) == pytest.approx(25.0)
    assert fps_of(t[:1]) == 0.0


def test_serve_line_round_trip():
    line = json.loads(json.dumps({"polarizer": "/dev/pts/3", "camera": "tcp://127.0.0.1:6000",
                                  "lidar": {"host": "127.0.0.1", "port": 5000}}))
    assert Endpoints.from_serve_line(line) == Endpoints("/dev/pts/3", "tcp://127.0.0.1:6000",
                                                        "udp://127.0.0.1:5000")
    with pytest.raises(ValueError, match="unexpected first line"):
        Endpoints.from_serve_line({"polarizer": 1})


def test_has_display():
    assert not has_display({})
    assert has_display({"DISPLAY": ":0"})
    assert has_display({"WAYLAND_DISPLAY": "wayland-0"})


def _session(root, *, products, angles):
    with SessionWriter(root) as w:
        w.update(devices={"camera": {"simulated": True}, "lidar": {}},
                 settings={"scene": "glass-cart"})
        w.write_bytes("streams/lidar.pcap", b"x" * 10)
        for rel in products:
            w.write_bytes(rel, b"img")
        w.update(angles_reached_deg={a: float(a) for a in angles})
    return root


def test_sessions_complete_and_incomplete(tmp_path):
    _session(tmp_path / "a", products=sessions.CAPTURE_PRODUCTS, angles=sessions.ANGLES)
    _session(tmp_path / "b", products=sessions.CAPTURE_PRODUCTS[:2], angles=("0", "45"))
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "session.json").write_text("{not json")
    rows = {r.path.name: r for r in sessions.scan(tmp_path)}
    assert rows["a"].complete and rows["a"].scene == "glass-cart" and rows["a"].simulated
    assert rows["a"].devices == ("camera", "lidar")
    b = rows["b"]
    assert not b.complete
    assert b.lacks == ("capture/I090.tiff", "capture/I135.tiff", "capture/cloud.ply",
                       "angle 90°", "angle 135°")
    assert "not JSON" in rows["c"].error
    assert sessions.check(tmp_path / "a") == []
    (tmp_path / "a" / "streams" / "lidar.pcap").write_bytes(b"y" * 10)
    assert sessions.check(tmp_path / "a") == ["streams/lidar.pcap: sha256 differs from the "
                                              "manifest"]
    with pytest.raises(NotADirectoryError):
        sessions.scan(tmp_path / "nope")


# ---------------------------------------------------------------- the bench file fills devices
def _gui_args(*argv: str):
    from app.cli import build_parser

    return build_parser().parse_args(["gui", *argv])


def _bench_file(tmp_path, text: str):
    path = tmp_path / "bench.toml"
    path.write_text(text)
    (tmp_path / "A1.cal").write_bytes(b"")
    return path


def test_bench_file_fills_the_devices_not_given(tmp_path, monkeypatch):
    from app.benchcfg import load_bench_config
    from app.cmd_gui import _endpoints, angle_table

    monkeypatch.delenv("POLARFUSE_BENCH", raising=False)
    bench = _bench_file(tmp_path, '[polarizer]\nport = "/dev/ttyACM7"\n[camera]\n'
                        'url = "tcp://10.0.0.5:9000"\n[lidar]\nsource = "udp://0.0.0.0:2368"\n'
                        'cal = "A1.cal"\n[calibration]\ncalib = "CALIB.json"\n')
    cfg = load_bench_config(bench)
    # the camera given on the command line wins; the file gives the other two
    args = _gui_args("--bench", str(bench), "--camera", "tcp://127.0.0.1:5000")
    endpoints, child = _endpoints(args, cfg)
    assert child is None
    assert endpoints == Endpoints(polarizer="/dev/ttyACM7", camera="tcp://127.0.0.1:5000",
                                  lidar="udp://0.0.0.0:2368")
    # nothing given: every device from the file, no sim bench started
    endpoints, child = _endpoints(_gui_args("--bench", str(bench)), cfg)
    assert child is None and endpoints.polarizer == "/dev/ttyACM7"
    assert angle_table(_gui_args("--bench", str(bench)), cfg) == str(tmp_path / "A1.cal")
    assert cfg.calibration.calib == tmp_path / "CALIB.json"  # the Fusion page's default


def test_bench_file_not_used_for_the_sim_and_refused_when_bad(tmp_path, monkeypatch):
    from app.benchcfg import load_bench_config
    from app.cli import main
    from app.cmd_gui import angle_table
    from sim.bench import default_cal_path

    monkeypatch.delenv("POLARFUSE_BENCH", raising=False)
    bench = _bench_file(tmp_path, '[lidar]\ncal = "A1.cal"\n')
    cfg = load_bench_config(bench)
    assert angle_table(_gui_args("--sim", "glass-door"), cfg) == str(default_cal_path())
    bad = _bench_file(tmp_path, '[camera]\nurl = 5\n')
    monkeypatch.setenv("QT_QPA_PLATFORM", "offscreen")
    assert main(["gui", "--bench", str(bad)]) == 2
    assert main(["gui", "--bench", str(tmp_path / "missing.toml")]) == 2


def test_a_stream_connected_with_nothing_yet_is_amber_not_green():
    cam = health.camera_state(url="tcp://x:1", fps=0.0, dropped_recent=0, dropped_total=0,
                              frames=0, since_last_s=0.2, none_yet=True)
    assert cam.health is health.Health.AMBER and "waiting for the first frame" in cam.reason
    c = {"packets": {"received": 0}, "frames": 0, "rcvbuf_bytes": 8 << 20}
    lid = health.lidar_state(url="u", packets_per_s=0, lost_recent=0, counters=c,
                             since_last_s=0.2)
    assert lid.health is health.Health.AMBER and "waiting for the first packet" in lid.reason
    late = health.lidar_state(url="u", packets_per_s=0, lost_recent=0, counters=c,
                              since_last_s=2.0)
    assert late.health is health.Health.RED  # and red once it has waited too long


def test_start_up_objects_are_frozen_out_of_the_collector(qtbot):
    """After start-up (the window built, the kernels warmed) a full collection walks only what
    was made since, not the app's start-up objects: one walk of those held every thread
    90-100 ms (``app.gui.heap``)."""
    import gc

    from app.gui.app import WARM, build
    from app.gui.jobs import JobDone

    g = build(Endpoints(), connect=False)
    qtbot.addWidget(g.window)
    start = g.window.page("Capture").start_btn
    # the loop has not run, so the start-up job's end cannot have been seen yet
    assert not start.isEnabled(), "Start before the kernels are loaded"
    done: list[JobDone] = []
    g.bridge.other.connect(lambda ev: done.append(ev) if isinstance(ev, JobDone) else None)
    try:
        qtbot.waitUntil(lambda: any(ev.name == WARM for ev in done), timeout=120_000)
        assert all(ev.ok for ev in done), done
        assert start.isEnabled()
        frozen = gc.get_freeze_count()
        assert frozen > 50_000  # the app's start-up objects, numba's dispatchers among them
        assert len(gc.get_objects()) < 0.05 * frozen
    finally:
        g.close()
    assert gc.get_freeze_count() == 0  # closed, all collectable again


def test_calibration_view_frames_the_board():
    """Shown a pose, the 3D view turns to its board: the corners' centre mid-view and a board
    facing it ``share`` of the view's width wide (a flat board at the centre's depth: exact)."""
    from app.gui.calib_page import framing
    from app.gui.imaging import Camera

    gx, gz = np.meshgrid(np.linspace(-0.3, 0.3, 8), np.linspace(-0.2, 0.2, 6))
    board = np.column_stack([gx.ravel() + 1.5, np.full(gx.size, 4.0), gz.ravel() - 0.4])
    cam = framing(Camera(elevation_deg=0.0), board, share=0.4)
    assert cam.azimuth_deg == Camera().azimuth_deg  # its direction kept
    u, v, depth = cam.project(np.vstack([board.mean(axis=0), board]), width_px=800,
                              height_px=600)
    assert np.allclose([u[0], v[0], depth[0]], [400, 300, cam.distance_m], atol=1e-6)
    assert np.ptp(u[1:]) == pytest.approx(0.4 * 800, rel=1e-6)


def test_a_controller_stopped_while_another_thread_starts_it_never_fails():
    """A capture's end connects the devices again on its job thread while the window may be
    closing them on the GUI thread: ``stop`` must never see a thread made but not started
    ("cannot join thread before it is started")."""
    import threading

    from app.gui.controllers import DeviceController

    class Idle(DeviceController):
        def startup(self) -> None:
            pass

        def execute(self) -> None:
            self._stop.wait()

        def shutdown(self) -> None:
            pass

    ctl = Idle("nowhere", emit=lambda ev: None, retry_s=0.0)
    errors: list[BaseException] = []

    def starter() -> None:
        try:
            for _ in range(300):
                ctl.start()
        except BaseException as exc:  # what the race raised is the finding
            errors.append(exc)

    t = threading.Thread(target=starter)
    t.start()
    try:
        while t.is_alive():
            ctl.stop(timeout_s=1.0)
    except RuntimeError as exc:
        errors.append(exc)
    t.join()
    ctl.stop(timeout_s=1.0)
    assert not errors, errors


def test_an_ended_device_set_refuses_every_later_connect():
    """After ``end`` (the window closed) neither a connect, a retarget nor a restart queued
    before it (connect right after disconnect) starts a controller again."""
    import threading
    import time

    from app.gui.controllers import DeviceController, DeviceSet, WorkerStatus
    from app.gui.simbench import Endpoints

    opened: list[str] = []

    class Slow(DeviceController):
        def startup(self) -> None:
            opened.append(self.endpoint)

        def execute(self) -> None:
            self._stop.wait()

        def shutdown(self) -> None:
            time.sleep(0.3)  # closing takes a while: a start meanwhile is queued as a restart

    ctl = Slow("dev", emit=lambda ev: None, retry_s=0.0)
    ctl.start()
    deadline = time.monotonic() + 5.0
    while ctl.status is not WorkerStatus.RUNNING and time.monotonic() < deadline:
        time.sleep(0.01)
    assert opened == ["dev"]
    ctl.stop(timeout_s=None)
    ctl.start()  # queued: runs once the old thread has closed the device
    ctl.end(timeout_s=5.0)
    time.sleep(0.5)
    ctl.start()
    assert opened == ["dev"] and not ctl.running
    assert not [t for t in threading.enumerate() if t.name == "gui device"]

    devices = DeviceSet(Endpoints(), emit=lambda ev: None)
    devices.end()
    devices.retarget(Endpoints(polarizer="/dev/null", camera="tcp://127.0.0.1:9"))
    devices.connect_all()
    assert devices.polarizer is None and devices.camera is None
