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
    start = gui.window.page("Capture").start_btn  # once the kernels are loaded
    qtbot.waitUntil(start.isEnabled, timeout=120_000)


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
                    in (Health.GREEN, Health.AMBER), timeout=20_000)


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


@pytest.mark.slow
def test_opened_session_shows_its_means_and_polarization(gui, qtbot, tmp_path, screenshots):
    # A session whose four means are a known linear polarization: DoP 0.5, AoP 30° on S0 = 100.
    from drivers.session import SessionWriter

    s0, dop, aop = 100.0, 0.5, 30.0
    with SessionWriter(tmp_path / "known") as w:
        for a in (0, 45, 90, 135):
            i = 0.5 * s0 * (1 + dop * np.cos(np.radians(2 * (a - aop))))
            w.write_image(f"capture/I{a:03d}.tiff", np.full((48, 64), i, np.float32))
        w.update(angles_reached_deg={"0": 0.0, "45": 45.0, "90": 90.0, "135": 135.0},
                 black_level_dn=0.0)
    page = gui.window.page("Capture")
    gui.window.set_session(tmp_path / "known")
    qtbot.waitUntil(lambda: page.polar is not None, timeout=15_000)
    assert np.nanmedian(page.polar.dop) == pytest.approx(dop, abs=1e-3)
    assert np.nanmedian(page.polar.aop_deg) == pytest.approx(aop, abs=0.05)
    assert np.nanmedian(page.polar.s0) == pytest.approx(s0, rel=1e-3)
    assert all(p.shown == 1 for p in page.means.values())


LINGER_S = 5.0  # what "a short while after close" allows the app's threads to end in


@pytest.mark.slow
def test_closing_the_window_mid_capture_opens_no_device_again(qtbot, sim_bench, cal_path,
                                                               tmp_path):
    """The capture's end connects the devices again; after the window closed it must not:
    no controller running or holding its device, and no thread of the app left."""
    import threading
    import time

    from app.gui.app import WARM, build
    from app.gui.controllers import WorkerStatus

    before = set(threading.enumerate())
    g = build(sim_bench.endpoints, cal=cal_path, sessions_dir=tmp_path)
    qtbot.addWidget(g.window)
    g.window.show()
    page = g.window.page("Capture")
    _ready(g, qtbot)
    # the kernels' first compile (a cold cache) is no thread the close could end
    qtbot.waitUntil(lambda: all(t.name != f"job {WARM}" for t in threading.enumerate()),
                    timeout=CAPTURE_MS)
    page.out.setText(str(tmp_path / "closed"))
    page.frames.setValue(8)
    page.start_btn.click()
    qtbot.waitUntil(lambda: page.last_event is not None
                    and page.last_event.kind == "frame", timeout=CAPTURE_MS)
    g.window.close()
    t0 = time.monotonic()
    g.close()  # what `run` does once the event loop returns
    close_s = time.monotonic() - t0
    deadline = time.monotonic() + LINGER_S
    while time.monotonic() < deadline:
        left = [t for t in threading.enumerate() if t not in before and t.is_alive()]
        if not left:
            break
        time.sleep(0.1)
    ctls = [g.devices.polarizer, g.devices.camera, g.devices.lidar]
    assert all(c is not None for c in ctls)
    time.sleep(1.5 * max(c.retry_s for c in ctls))  # a late start would be running by now
    left = [t.name for t in threading.enumerate() if t not in before and t.is_alive()]
    assert not left, f"threads left {LINGER_S} s after close ({close_s:.1f} s): {left}"
    for c in ctls:
        assert not c.running and c.status in (WorkerStatus.STOPPED, WorkerStatus.IDLE), c
    assert g.devices.polarizer.pol is None
    assert g.devices.camera._src is None and g.devices.lidar._src is None
    s = open_session(tmp_path / "closed")  # the cancelled capture left it readable
    assert s.manifest["complete"] is False
