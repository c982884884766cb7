"""The main window and the Devices page driven on the simulated bench (offscreen platform)."""

from __future__ import annotations

import numpy as np
import pytest

from app.gui.health import Health
from tests.gui import shots

WAIT_MS = 15_000  # the bench and three connections on a loaded 2-core machine
LIVE = (Health.GREEN, Health.AMBER)  # amber: frames late or dropped on a loaded machine


def _health(gui, device):
    return gui.window.device_bar.indicators[device].health


@pytest.mark.slow
def test_device_bar_lights_and_log(gui, qtbot, screenshots):
    bar = gui.window.device_bar
    # Each light must come from its device's own reports. "Not grey" was not enough: on a
    # loaded machine a first open can fail (the controller's HELLO unanswered within 0.5 s),
    # and the red "lost" light it shows, retried a second later, carries no port or angle.
    qtbot.waitUntil(lambda: all(_health(gui, d) in LIVE for d in ("camera", "lidar", "polarizer")),
                    timeout=WAIT_MS)
    cam = bar.indicators["camera"].state
    assert cam is not None and cam.values["fps"] <= 27.5  # at most the bench's 25 fps
    lidar = bar.indicators["lidar"].state
    assert lidar is not None and lidar.values["frames"] > 0
    pol = bar.indicators["polarizer"]
    assert pol.state is not None and pol.state.values["port"] == gui.devices.endpoints.polarizer
    assert bar.indicators["camera"].reason in bar.indicators["camera"].toolTip()
    assert gui.window.windowTitle() == "polarfuse — no session"
    qtbot.waitUntil(lambda: "camera tcp://" in gui.window.log_pane.toPlainText(), timeout=WAIT_MS)
    page = gui.window.page("Devices")
    # The first frame drawn may be one the socket joined midway; a whole one follows in 0.1 s.
    qtbot.waitUntil(lambda: page.camera.view.shown > 0 and page.lidar.last_panorama is not None
                    and np.isfinite(page.lidar.last_panorama).mean() > 0.2, timeout=WAIT_MS)
    pixels = shots.save(gui.window, screenshots / "devices.png")
    cam_px = shots.region(gui.window, page.camera.view, pixels)
    assert cam_px.std() > 10  # the stretched frame, not a flat panel
    pano = page.lidar.last_panorama
    assert np.isfinite(pano).mean() > 0.2  # the room's walls fill the panorama
    assert shots.distinct_colours(shots.region(gui.window, page.lidar.pano, pixels)) > 20


@pytest.mark.slow
def test_disconnect_and_reconnect_camera(gui, qtbot):
    page = gui.window.page("Devices")
    qtbot.waitUntil(lambda: _health(gui, "camera") in LIVE, timeout=WAIT_MS)
    btn = page.camera.connect_btn
    assert btn.isChecked() and btn.text() == "Disconnect"
    # A device's coming and going resizes no view: each resize draws the page again (a
    # capture's start and end once stalled the event loop so).
    qtbot.waitUntil(lambda: page.camera.view.shown > 0, timeout=WAIT_MS)
    views = (page.camera.view, page.lidar.cloud, page.lidar.pano, page.polarizer)
    sizes = [v.size() for v in views]
    btn.click()
    qtbot.waitUntil(lambda: _health(gui, "camera") is Health.OFF, timeout=WAIT_MS)
    assert btn.text() == "Connect"
    qtbot.wait(100)  # the layouts' posted requests
    assert [v.size() for v in views] == sizes
    btn.click()  # at once: the old thread may still be closing
    qtbot.waitUntil(lambda: _health(gui, "camera") in LIVE, timeout=WAIT_MS)
    qtbot.waitUntil(lambda: page.camera.info.text().startswith("frame"), timeout=WAIT_MS)
    qtbot.wait(100)
    assert [v.size() for v in views] == sizes


@pytest.mark.slow
def test_home_and_move_polarizer(gui, qtbot, screenshots):
    page = gui.window.page("Devices")
    pol = page.polarizer
    qtbot.waitUntil(lambda: _health(gui, "polarizer") in LIVE, timeout=WAIT_MS)  # connected
    pol.home_btn.click()
    qtbot.waitUntil(lambda: pol.message.text() == "home: done", timeout=40_000)
    qtbot.waitUntil(lambda: _health(gui, "polarizer") is Health.GREEN, timeout=WAIT_MS)
    pol.angle.setValue(45.0)
    pol.move_btn.click()
    qtbot.waitUntil(lambda: pol.message.text() == "move 45: done", timeout=WAIT_MS)
    qtbot.waitUntil(lambda: pol.dial.reported_deg is not None and not pol.dial.moving
                    and abs(pol.dial.reported_deg - 45.0) < 0.05, timeout=WAIT_MS)
    assert pol.dial.target_deg == 45.0
    state = gui.window.device_bar.indicators["polarizer"].state
    assert state is not None and state.values["homed"] and "45.00°" in state.summary
    shots.save(gui.window, screenshots / "devices_polarizer.png")
