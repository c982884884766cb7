"""The Fusion page fuses the session in use (glass-door, 4 frames per angle, its true
calibration) in a job, and the range it shows agrees with the simulator's truth."""

from __future__ import annotations

import json
import re

import pytest

from app.cli import main
from tests.gui import shots


@pytest.mark.slow
def test_fuse_and_read_the_range_off_the_widget(gui, qtbot, tmp_path, screenshots):
    from app.simrender import render_session

    session = tmp_path / "door"
    render_session(session, scene="glass-door", seed=0, lux=1e-2, frames_per_angle=4)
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
    shots.save(gui.window, screenshots / "fusion.png")
