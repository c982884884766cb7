"""The Fusion page fuses the session in use (glass-door, 4 frames per angle, its true
calibration) in a job, and the range it shows agrees with the simulator's truth; its layers are
the files the fusion wrote, toggled, and its 2D overlay puts the LiDAR points on S0."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from app.cli import main
from app.gui import fusion_view as fv
from tests.gui import shots
from tests.renders import rendered


def test_box_segments_are_the_twelve_edges_of_the_box():
    seg = fv.box_segments(np.array([1.0, 5.0, -0.5]), np.array([0.7, 1.0, 0.5]))
    assert seg.shape == (12, 2, 3)
    lengths = np.sort(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1))
    assert np.allclose(lengths, np.repeat([0.5, 0.7, 1.0], 4))
    assert np.allclose(seg.reshape(-1, 3).min(axis=0), [0.65, 4.5, -0.75])
    assert np.allclose(seg.reshape(-1, 3).max(axis=0), [1.35, 5.5, -0.25])


@pytest.mark.slow
def test_fuse_and_read_the_range_off_the_widget(gui, qtbot, tmp_path, screenshots):
    session = tmp_path / "door"
    shutil.copytree(rendered("glass-door", seed=0, lux=1e-2, frames_per_angle=4), session)
    assert main(["sim", "truth-calib", str(session), "--out",
                 str(session / "calibration.json")]) == 0
    page = gui.window.page("Fusion")
    gui.window.tabs.setCurrentWidget(page)
    gui.window.set_session(session)
    page.fuse_btn.click()
    qtbot.waitUntil(lambda: page.summary is not None or bool(page.error), timeout=120_000)
    assert page.summary is not None, page.error
    m = re.match(r"target at (\d+\.\d+) ± (\d+\.\d+) m", page.target.text())
    assert m, page.target.text()
    range_m, sigma_m = float(m.group(1)), float(m.group(2))
    (true_t,) = json.loads((session / "truth.json").read_text())["targets"]
    r_true = true_t["footprint_range_m"]
    assert abs(range_m - r_true) <= 0.02 * r_true  # the fuse command's own promise
    assert abs(range_m - r_true) <= 2 * sigma_m + 0.0005  # the text rounds to 1 mm
    assert page.report_path() is not None and page.report_path().is_file()

    qtbot.waitUntil(lambda: page.scene is not None, timeout=60_000)
    _check_layers(page, session, qtbot)
    page.channel.setCurrentText("intensity")
    qtbot.wait(500)  # the view's still render
    pixels = shots.save(gui.window, screenshots / "fusion.png")
    # the screenshot shows the cloud with its layers and the overlay, not blank panels
    assert shots.distinct_colours(shots.region(gui.window, page.cloud, pixels)) > 50
    assert shots.distinct_colours(shots.region(gui.window, page.overlay, pixels)) > 200
    assert "target at" in page.target.text() and "glass:" in page.details.toPlainText()


def _check_layers(page, session, qtbot):
    from drivers.cloudio import read_cloud

    scene = page.scene
    ply = read_cloud(session / "fusion" / "fused.ply")
    n_lidar = int((ply.fields["source"] == 0).sum())
    n_fill = len(ply) - n_lidar
    assert n_fill > 0 and page.drawn_points == len(ply)
    page.layers["fill"].setChecked(False)
    assert page.drawn_points == n_lidar
    page.layers["lidar"].setChecked(False)
    page.layers["fill"].setChecked(True)
    assert page.drawn_points == n_fill
    page.layers["lidar"].setChecked(True)
    view = page.cloud
    qtbot.waitUntil(lambda: view.points_in("cloud") == len(ply), timeout=10_000)
    # the box only where target.json gives the whole extent; the range label always
    boxed = fv.target_box(scene.target)[1] is not None
    assert ("target" in view.layer_names()) == boxed and "target_range" in view.layer_names()
    for name, layers in (("glass", ("glass",)),
                         ("target", ("target", "target_range") if boxed else ("target_range",))):
        assert all(view.is_shown(n) for n in layers)
        page.layers[name].setChecked(False)
        assert not any(view.is_shown(n) for n in layers)
        page.layers[name].setChecked(True)
    for channel in fv.CHANNELS:
        page.channel.setCurrentText(channel)
        assert page.drawn_points == len(ply)
    # the glass polygon is the fusion's pane, within 5 cm of the simulator's
    truth = json.loads((session / "truth.json").read_text())["glass"]
    found = scene.glass_corners_m
    true_corners = np.asarray(truth["visible_corners_lidar"])
    assert found.shape == (4, 3)
    assert max(np.min(np.linalg.norm(true_corners - c, axis=1)) for c in found) < 0.05
    # the overlay: the LiDAR points that fall in the image, at least those the fusion saw
    seen = int(((ply.fields["source"] == 0) & (ply.fields["visible"] > 0)).sum())
    assert seen <= len(scene.overlay_uv_px) <= n_lidar
    h, w = scene.s0.shape
    assert (scene.overlay_uv_px >= -0.5).all()
    assert (scene.overlay_uv_px[:, 0] < w).all() and (scene.overlay_uv_px[:, 1] < h).all()
    assert page.overlay.shown == 1


def test_target_box_without_a_full_extent():
    assert fv.target_box(None) == (None, None)
    centre, size = fv.target_box({"center_lidar": [0.0, 5.0, -0.7], "size_m": [0.7, 1.0, None]})
    assert np.allclose(centre, [0.0, 5.0, -0.7]) and size is None


def test_summary_text_reads_as_lines():
    text = fv.summary_text({"glass": {"pane_points": 4168, "rms_m": 0.0102, "blind_slots": 7},
                            "target": {"range_m": 4.7353, "range_sigma_m": 0.0103,
                                       "range_interval_m": [4.71, 4.76], "case": "contact",
                                       "center_lidar": [0.0, 4.7, -0.7]},
                            "timings_s": {"cloud": 2.98}, "out": "/x/fusion"})
    assert text.splitlines() == [
        "glass: 4168 points on the pane, plane rms 10.2 mm, 7 slots blind behind it",
        "target: 4.735 ± 0.010 m (contact), interval 4.710–4.760 m, centre [0.000, 4.700, "
        "-0.700] m (LiDAR frame)", "times: cloud 3.0 s", "written to /x/fusion"]
    # a bounds target: its height is not known, its width is an interval
    bounds = fv.summary_text({"target": {"range_m": None, "range_interval_m": [4.1, 5.3],
                                         "case": "bounds", "center_lidar": [0.1, 4.7, None],
                                         "width_interval_m": [0.39, 0.5]}})
    assert bounds.splitlines()[1] == (
        "target: 4.10–5.30 m (bounds), interval 4.100–5.300 m, centre [0.100, 4.700, ?] m "
        "(LiDAR frame), 0.390–0.500 m wide at those ends")
