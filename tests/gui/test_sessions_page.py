"""Replay from the Sessions page: a recorded session back on the wires through ``polarfuse sim
replay``, every device of the app on it, every recorded frame received, and the devices let go
when the recording ends."""

from __future__ import annotations

import csv
import json

import pytest

from app.gui.health import Health
from tests.gui import shots
from tests.renders import rendered

WAIT_MS = 90_000  # the child starts in seconds on an idle machine, far longer on a loaded one


@pytest.mark.slow
def test_replay_a_session_through_sim_replay(qtbot, cal_path, screenshots):
    from app.gui.app import build
    from app.gui.simbench import Endpoints

    session = rendered("glass-door", seed=0, lux=1e-2, frames_per_angle=4)
    with (session / "streams" / "camera" / "index.csv").open() as f:
        n_camera = sum(1 for _ in csv.DictReader(f))
    n_lidar = json.loads((session / "truth.json").read_text())["lidar"]["frames"]
    g = build(Endpoints(), cal=cal_path, sessions_dir=session.parent, connect=False)
    qtbot.addWidget(g.window)
    g.window.show()
    try:
        page = g.window.page("Sessions")
        g.window.tabs.setCurrentWidget(page)
        names = [r.path for r in page.rows]
        page.table.selectRow(names.index(session))
        page.replay_btn.click()
        assert g.window.session == session  # the session in use at once, in the title
        qtbot.waitUntil(lambda: "replaying on every page" in page.result.text()
                        or "cannot replay" in page.result.text(), timeout=WAIT_MS)
        assert "replaying" in page.result.text(), page.result.text()
        pixels = shots.save(g.window, screenshots / "sessions.png")
        assert shots.distinct_colours(shots.region(g.window, page.table, pixels)) > 5
        lights = g.window.device_bar.indicators
        qtbot.waitUntil(lambda: all(lights[d].health in (Health.GREEN, Health.AMBER)
                                    for d in ("camera", "lidar")), timeout=WAIT_MS)
        # the replayed polarizer answers the recorded capture only: left closed, saying why
        assert lights["polarizer"].health is Health.OFF
        assert "replay" in lights["polarizer"].reason
        devices = g.window.page("Devices")
        qtbot.waitUntil(lambda: devices.lidar.last_panorama is not None
                        and devices.camera.view.shown > 0, timeout=WAIT_MS)
        g.window.tabs.setCurrentWidget(devices)
        pixels = shots.save(g.window, screenshots / "replay.png")
        assert shots.distinct_colours(shots.region(g.window, devices.camera.view, pixels)) > 50
        assert shots.distinct_colours(shots.region(g.window, devices.lidar.pano, pixels)) > 5
        cam, lidar = g.devices.camera, g.devices.lidar
        qtbot.waitUntil(lambda: "replay ended" in page.result.text(), timeout=WAIT_MS)
        # every recorded frame reached the app: the LiDAR's all taken; the camera's taken or,
        # when a loaded machine kept the live view behind, counted as dropped (never lost
        # unsaid: the light turns amber for them)
        assert cam is not None and cam.frames > 0 and cam.frames + cam.dropped == n_camera
        assert lidar is not None and lidar.frames == n_lidar
        qtbot.waitUntil(lambda: all(lights[d].health is Health.OFF for d in lights),
                        timeout=WAIT_MS)
        assert "disconnected" in lights["camera"].reason
    finally:
        g.close()
