"""The Capture page on the sim bench: a whole capture, and one cancelled midway."""

from __future__ import annotations

import numpy as np
import pytest

from app.gui import sessions
from app.gui.health import Health
from drivers.session import open_session, verify
from tests.gui import shots

CAPTURE_MS = 120_000  # homing 16 s + four angles on a loaded machine


def _ready(gui, qtbot):
    bar = gui.window.device_bar.indicators
    qtbot.waitUntil(lambda: all(bar[d].health is not Health.OFF for d in bar), timeout=20_000)


@pytest.mark.slow
def test_capture_four_frames_per_angle(gui, qtbot, tmp_path, screenshots):
    page = gui.window.page("Capture")
    gui.window.tabs.setCurrentWidget(page)
    _ready(gui, qtbot)
    out = tmp_path / "cap"
    page.out.setText(str(out))
    page.frames.setValue(4)
    page.start_btn.click()
    assert gui.window.windowTitle().endswith(str(out))
    qtbot.waitUntil(lambda: page.result is not None, timeout=CAPTURE_MS)
    assert page.result.ok, page.result.error
    qtbot.waitUntil(lambda: page.polar is not None, timeout=10_000)
    for a, bar in page.per_angle.items():
        assert bar.value() == bar.maximum() == 4, a
        assert page.means[a].shown >= 1
    assert page.overall.value() == 100
    info = sessions.summarize(out)
    assert info.complete, info.lacks
    assert verify(open_session(out)) == []
    dop = page.polar.dop
    assert np.isfinite(dop).mean() > 0.5 and np.nanmax(dop) <= 1.0
    pixels = shots.save(gui.window, screenshots / "capture.png")
    assert shots.region(gui.window, page.dop, pixels).std() > 5
    # the devices are handed back to the Devices page afterwards
    qtbot.waitUntil(lambda: gui.window.device_bar.indicators["camera"].health
                    is Health.GREEN, timeout=20_000)


@pytest.mark.slow
def test_cancel_midway_leaves_a_readable_session(gui, qtbot, tmp_path):
    page = gui.window.page("Capture")
    _ready(gui, qtbot)
    out = tmp_path / "cancelled"
    page.out.setText(str(out))
    page.frames.setValue(8)
    page.start_btn.click()
    qtbot.waitUntil(lambda: page.last_event is not None
                    and page.last_event.kind == "frame", timeout=CAPTURE_MS)
    page.cancel_btn.click()
    qtbot.waitUntil(lambda: page.result is not None, timeout=30_000)
    assert page.result.ok and page.result.result.get("aborted"), page.result
    s = open_session(out)  # readable
    assert s.manifest["complete"] is False
    assert verify(s) == []
    info = sessions.summarize(out)
    assert not info.complete and info.lacks
    assert "cancelled" in page.status.text()
