"""The 3D view: its software renderer against ground truth and the widget on ``offscreen`` in
this process; then the whole app under Xvfb (xcb), each in a child on a private X display, and
``polarfuse gui`` run whole."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from app.gui.imaging import Camera, Splat, clip_segments, pack_argb
from tests.gui.xvfb import REPO, gl_env, run_gl, xvfb, xvfb_path

needs_xvfb = pytest.mark.skipif(xvfb_path() is None, reason="Xvfb not installed (make test "
                                "installs it: sh .ci/system-deps xvfb)")
RED, GREEN = 0xFFFF0000, 0xFF00FF00


def test_camera_puts_the_centre_mid_image_at_its_distance():
    cam = Camera(center_m=(1.0, 6.0, 0.5), distance_m=8.0, azimuth_deg=-90.0,
                 elevation_deg=0.0, fov_deg=60.0)
    u, v, depth = cam.project(np.array([[1.0, 6.0, 0.5], [2.0, 6.0, 0.5], [1.0, 6.0, 1.5]]),
                              width_px=800, height_px=600)
    assert np.allclose([u[0], v[0], depth[0]], [400, 300, 8.0], atol=1e-4)
    f = 400 / np.tan(np.radians(30))  # +X is to the right, +Z up, 1 m at 8 m: f / 8 px
    assert u[1] - 400 == pytest.approx(f / 8, rel=1e-5) and v[1] == pytest.approx(300)
    assert 300 - v[2] == pytest.approx(f / 8, rel=1e-5) and u[2] == pytest.approx(400)


def test_camera_orbit_keeps_the_centre_and_the_distance():
    cam = Camera().orbit(37.0, 25.0).orbit(0.0, 200.0)
    assert cam.elevation_deg == 90.0  # stops overhead
    u, v, depth = Camera().orbit(123.0, -10.0).project(np.array([Camera().center_m]),
                                                       width_px=640, height_px=480)
    assert np.allclose([u[0], v[0], depth[0]], [320, 240, Camera().distance_m], atol=1e-4)
    eye = -Camera().orbit(80.0, 0.0).rotation().T @ [0.0, 0.0, -Camera().distance_m]
    assert np.linalg.norm(eye) == pytest.approx(Camera().distance_m)  # the eye on its sphere


def test_splat_nearest_point_wins_in_either_order():
    cam = Camera(elevation_deg=0.0)
    near, far = np.array([[0.0, 4.0, 0.0]], np.float32), np.array([[0.0, 9.0, 0.0]], np.float32)
    for first, second in (((near, RED), (far, GREEN)), ((far, GREEN), (near, RED))):
        s = Splat(width_px=64, height_px=48)
        for xyz, c in (first, second):
            s.add(cam, xyz, np.array([c], np.uint32))
        img = s.image()
        assert img[24, 32] == RED and (img != 0).sum() == 1


def test_splat_drops_points_behind_the_eye_and_outside_the_view():
    cam = Camera(elevation_deg=0.0)  # the eye at y = -6 looking along +Y
    xyz = np.array([[0, -10, 0], [500, 6, 0], [0, 6, 0]], np.float32)
    s = Splat(width_px=64, height_px=48)
    assert s.add(cam, xyz, np.full(3, RED, np.uint32)) == 1


def test_pack_argb_of_float_and_bytes():
    assert pack_argb(np.array([[1.0, 0.0, 0.5, 0.2]])).tolist() == [0xFFFF0080]
    assert pack_argb(np.array([[1, 2, 3]], np.uint8)).tolist() == [0xFF010203]
    with pytest.raises(ValueError, match="rgba"):
        pack_argb(np.zeros((3, 2)))


def test_clip_segments_cuts_at_the_near_plane():
    cam = Camera(elevation_deg=0.0)  # eye at y = -6
    seg = np.array([[[0, -20, 0], [0, 6, 0]], [[0, -20, 0], [0, -30, 0]]], float)
    out = clip_segments(cam, seg)
    assert len(out) == 1  # the second is wholly behind
    assert out[0, 0, 1] == pytest.approx(-6 + cam.near_m) and out[0, 1, 1] == 6


def test_gui_and_cli_panoramas_put_each_slot_on_the_same_pixel(rng):
    from app.cmd_panorama import panorama as cli_panorama
    from app.gui.imaging import panorama as gui_panorama
    az, el = rng.uniform(-70, 70, 5000), rng.uniform(-20, 20, 5000)
    dirs = np.column_stack([np.cos(np.radians(el)) * np.sin(np.radians(az)),
                            np.cos(np.radians(el)) * np.cos(np.radians(az)),
                            np.sin(np.radians(el))])
    refl = rng.integers(1, 255, (1, 5000)).astype(np.uint8)
    img, m = cli_panorama(dirs, refl, np.ones_like(refl, bool), px_per_deg=2.0)
    (h, w), ppd = img.shape, 2.0
    extent = (az.min() - 0.5 / ppd, az.min() + (w - 0.5) / ppd,  # the CLI image's edges
              el.max() - (h - 0.5) / ppd, el.max() + 0.5 / ppd)
    az_rad, el_rad = np.radians(az), np.radians(el)
    az_rad.setflags(write=False)
    el_rad.setflags(write=False)  # as the angle table's: the slot map is kept
    for _ in range(2):
        gui = gui_panorama(az_rad, el_rad, np.arange(5000.0), np.ones(5000, bool),
                           shape=(h, w), extent_deg=extent)
        assert np.array_equal(np.isfinite(gui), img > 0)  # the same pixels lit
        won = gui[m["v"], m["u"]].astype(int)  # the slot shown where the CLI put each slot
        assert np.array_equal(m["u"][won], m["u"]) and np.array_equal(m["v"][won], m["v"])
    half = np.arange(5000) < 2500  # a later frame with other returns: its own values drawn
    gui = gui_panorama(az_rad, el_rad, np.full(5000, 7.0), half, shape=(h, w), extent_deg=extent)
    assert np.isfinite(gui).sum() == len({(v, u) for v, u in zip(m["v"][half], m["u"][half],
                                                                   strict=True)})
    assert set(np.unique(gui[np.isfinite(gui)])) == {7.0}


def _pixels(view) -> np.ndarray:
    from tests.gui import shots
    return shots.to_array(view.grab().toImage())


@pytest.fixture
def view(qtbot):
    from app.gui.views import CloudView
    v = CloudView(max_points_moving=5_000, max_points_still=400_000)
    v.resize(320, 240)
    v.hide_layer("grid")
    qtbot.addWidget(v)
    v.show()
    qtbot.waitExposed(v)
    return v


def test_cloud_view_draws_a_point_where_the_camera_sees_it(view, qtbot):
    view.set_camera(view.camera.orbit(0.0, -view.camera.elevation_deg))  # level, centre ahead
    view.set_cloud(np.array([view.camera.center_m], np.float32), np.array([[1.0, 0, 0, 1]]))
    qtbot.waitUntil(lambda: not view.is_moving())
    px = _pixels(view)
    lit = np.argwhere(px.max(axis=2) > 0)
    assert len(lit) == 4  # one point of 2 × 2 px
    assert np.abs(lit.mean(axis=0) - [120, 160]).max() <= 1.5
    assert tuple(px[tuple(lit[0])]) == (255, 0, 0)
    assert view.drawn_points == 1


def test_cloud_view_samples_while_turning_and_draws_all_when_still(view, qtbot, rng):
    n = 300_000  # over the view's SYNC_POINTS: made on its worker
    xyz = (rng.normal(size=(n, 3)) * [3, 3, 1] + [0, 6, 0]).astype(np.float32)
    view.set_cloud(xyz, values=xyz[:, 2])
    qtbot.waitUntil(lambda: view.points_in("cloud") == n, timeout=10_000)
    view.orbit(5.0, 0.0)
    view.repaint()
    assert view.is_moving() and view.drawn_points == view.max_points_moving
    moving = (_pixels(view).max(axis=2) > 0).mean()
    qtbot.waitUntil(lambda: view.drawn_points == n, timeout=10_000)
    still = (_pixels(view).max(axis=2) > 0).mean()
    assert still > moving + 0.05  # 60× the points cover visibly more of the view
    sample = view._layers["cloud"].sample_xyz[: view.max_points_moving]
    assert np.abs(sample.mean(axis=0) - xyz.mean(axis=0)).max() < 0.1  # a uniform sample
    assert np.abs(sample.std(axis=0) / xyz.std(axis=0) - 1).max() < 0.05


def test_cloud_view_paints_a_turning_view_at_most_max_fps(view, qtbot):
    from PySide6 import QtCore

    from app.gui.views import MAX_FPS
    spin = QtCore.QTimer()
    spin.setInterval(2)  # asked 500 times a second
    spin.timeout.connect(lambda: view.orbit(0.5, 0.0))
    p0, t0 = view.paints, time.perf_counter()
    spin.start()
    qtbot.wait(1000)
    spin.stop()
    elapsed_s = time.perf_counter() - t0
    # ours come ≥ 1/MAX_FPS apart; offscreen Qt adds an occasional one of its own right after
    # one of ours (seen: 2–10 a second), so the bound is 1.5 × MAX_FPS, not the 500 asked for
    assert 2 <= view.paints - p0 <= 1.5 * MAX_FPS * elapsed_s + 2


def test_cloud_view_colours_by_values_as_colours_by_does(view, qtbot, rng):
    from app.gui.views import colours_by
    xyz = rng.normal(size=(1000, 3)).astype(np.float32)
    view.set_points("a", xyz, values=xyz[:, 2], levels=(-1.0, 1.0))
    view.set_points("b", xyz, colours_by(xyz[:, 2], levels=(-1.0, 1.0)))
    a, b = view._layers["a"], view._layers["b"]
    assert np.array_equal(np.sort(a.argb), np.sort(b.argb))


def test_cloud_view_layers_show_hide_and_remove(view, qtbot, screenshots):
    from tests.gui import shots
    cam = view.camera
    c = np.array(cam.center_m)
    view.set_lines("box", np.array([[np.subtract(c, (2, 0, 0)), np.add(c, (2, 0, 0))]]),
                   colour=(0, 1, 0, 1),
                   width_px=3)
    view.set_polygon("pane", np.add(c, [[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]]),
                     colour=(0, 0, 1, 1), fill_alpha=0.5)
    view.set_label("range", c, "6.00 ± 0.05 m")
    assert view.layer_names() == ["grid", "cloud", "box", "pane", "range"]
    px = shots.save(view, screenshots / "cloud_layers.png").astype(int)
    green = (px[:, :, 1] > 200) & (px[:, :, 0] < 80) & (px[:, :, 2] < 80)
    blue = (px[:, :, 2] > 100) & (px[:, :, 0] < 80) & (px[:, :, 1] < 80)
    white = px.min(axis=2) > 150
    assert green.sum() > 80 and blue.sum() > 1000 and white.sum() > 20  # 4 m, 2 m at 12 m
    assert np.abs(np.argwhere(green).mean(axis=0) - [120, 160]).max() < 3  # through the centre
    view.hide_layer("box")
    view.hide_layer("pane")
    px = _pixels(view).astype(int)
    assert not ((px[:, :, 1] > 200) & (px[:, :, 0] < 80) & (px[:, :, 2] < 80)).any()
    assert not ((px[:, :, 2] > 100) & (px[:, :, 0] < 80) & (px[:, :, 1] < 80)).any()
    assert (px.min(axis=2) > 150).sum() == white.sum()  # the label stays
    assert not view.is_shown("box")
    view.show_layer("box")
    view.remove_layer("box")
    assert "box" not in view.layer_names()
    with pytest.raises(ValueError, match="box"):
        view.hide_layer("box")
    with pytest.raises(ValueError, match="segments_m"):
        view.set_lines("bad", np.zeros((3, 3)))
    with pytest.raises(ValueError, match="rgba or values"):
        view.set_points("bad", np.zeros((2, 3)))


@pytest.fixture(scope="module")
def display():
    with xvfb() as d:
        yield d


def test_cloud_view_takes_pyqtgraph_gl_items_as_layers(view):
    import pyqtgraph.opengl as gl
    c = np.array(view.camera.center_m)
    square = np.add(c, [[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1], [-1, 0, -1]])
    names = [view.add_item(gl.GLLinePlotItem(pos=square, color=(0.0, 1.0, 0.0, 1.0), width=3,
                                             mode="line_strip")),
             view.add_item(gl.GLScatterPlotItem(pos=square[:4], color=(1.0, 0.0, 0.0, 1.0),
                                                size=8.0, pxMode=True)),
             view.add_item(gl.GLTextItem(pos=c, text="target", color=(255, 80, 80, 255)))]
    assert names == ["item 0", "item 1", "item 2"]
    px = _pixels(view).astype(int)
    green = (px[:, :, 1] > 200) & (px[:, :, 0] < 80)
    red = (px[:, :, 0] > 200) & (px[:, :, 1] < 100)
    assert green.sum() > 4 * 30 and red.sum() > 4 * 30  # four sides; four dots and the text
    with pytest.raises(ValueError, match="GLBoxItem"):
        view.add_item(gl.GLBoxItem())
    view.clear_items()
    assert view.layer_names() == ["grid", "cloud"]
    assert _pixels(view).max() == 0


@needs_xvfb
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


@needs_xvfb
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


@needs_xvfb
@pytest.mark.slow
def test_gui_without_a_display_says_so():
    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM")}
    r = subprocess.run([sys.executable, "-m", "app.cli", "gui"], env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "no display" in r.stderr and "make demo" in r.stderr
    assert "Traceback" not in r.stderr
