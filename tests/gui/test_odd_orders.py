"""Buttons pressed in an order nobody planned: each page says what is missing, in words, and
nothing is started or written."""

from __future__ import annotations

import pytest


@pytest.fixture
def bare(qtbot, tmp_path):
    """The app with no devices and an empty sessions folder."""
    from app.gui.app import build
    from app.gui.simbench import Endpoints

    g = build(Endpoints(), sessions_dir=tmp_path, connect=False)
    qtbot.addWidget(g.window)
    g.window.show()
    yield g
    g.close()


def test_calibration_before_anything_is_loaded(bare, tmp_path):
    page = bare.window.page("Calibration")
    assert not page.save_btn.isEnabled() and not page.drop_btn.isEnabled()
    page.save()
    assert page.status.text() == "nothing solved yet"
    page.folder.setText(str(tmp_path / "nowhere"))
    page.load()
    assert "not a folder" in page.status.text() and page.load_btn.isEnabled()
    page.folder.setText(str(tmp_path))
    page.load()
    assert "no session folders" in page.status.text()
    page.pick_panorama(10.0, 10.0)  # the LiDAR half of a pair before its pixel
    assert page.status.text() == "click a pixel on S0 first" and not page.selection.manual
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_fusion_and_sessions_with_nothing_to_work_on(bare, qtbot):
    fusion = bare.window.page("Fusion")
    fusion.fuse_btn.click()
    assert fusion.target.text() == "no session in use" and fusion.fuse_btn.isEnabled()
    sessions = bare.window.page("Sessions")
    for btn in (sessions.replay_btn, sessions.verify_btn, sessions.open_btn):
        btn.click()
        assert "no" in sessions.result.text() and "session" in sessions.result.text()
    assert bare.window.session is None and bare.keeper.benches == []
