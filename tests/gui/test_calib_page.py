"""The Calibration page on three rendered calib-board poses: corners found and drawn, the solve
equal to ``polarfuse calibrate --board``'s and near the simulator's truth, a pair dropped, a
pose left out, a manual pair picked on S0 and the panorama, CALIB.json and the exports saved."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from tests.gui import shots
from tests.renders import rendered

POSES = (0, 1, 2)
WAIT_MS = 180_000


@pytest.fixture(scope="module")
def boards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with the three poses (the shared renders, linked: the page only reads them),
    beside it K.json and the true calibration from the first pose's truth."""
    root = tmp_path_factory.mktemp("boards")
    for pose in POSES:
        (root / f"pose{pose}").symlink_to(rendered("calib-board", seed=0, pose=pose))
    truth = json.loads((root / "pose0" / "truth.json").read_text())
    k_json = root.parent / f"{root.name}-K.json"
    k_json.write_text(json.dumps(truth["intrinsics"]))
    assert main(["sim", "truth-calib", str(root / "pose0"), "--out",
                 str(root.parent / f"{root.name}-true.json")]) == 0
    return root


@pytest.fixture
def page(qtbot, boards: Path):
    from app.gui.app import build
    from app.gui.simbench import Endpoints

    g = build(Endpoints(), sessions_dir=boards, connect=False)
    qtbot.addWidget(g.window)
    g.window.show()
    p = g.window.page("Calibration")
    g.window.tabs.setCurrentWidget(p)
    p.k_json.setText(str(boards.parent / f"{boards.name}-K.json"))
    yield p
    g.close()


def _settled(page) -> bool:
    return not (page._solving or page._dirty) and (page.solved is not None or bool(page.error))


@pytest.mark.slow
@pytest.mark.timeout(900)  # five solves of three poses, each with three held-out refits
def test_calibrate_from_boards_drop_pick_and_save(page, qtbot, boards, tmp_path, screenshots):
    from app.io_calib import load_calibration
    from fusion.calibration import rotation_angle_deg

    page.load_btn.click()
    qtbot.waitUntil(lambda: _settled(page), timeout=WAIT_MS)
    assert page.solved is not None, page.error
    assert [p.ok for p in page.poses] == [True] * len(POSES)
    # the corners drawn on S0 are the pairs' pixels, in the image's pixel-centre convention
    shown = np.column_stack(page.image_corners.getData())
    uv0 = page.poses[page.pose_list.currentRow()].found.pairs.uv_px
    assert np.allclose(shown, uv0 + 0.5)
    assert len(page.pano_corners.getData()[0]) == len(uv0)
    assert page.cloud.points_in("corners") == len(uv0)  # and on the cloud

    # the page's solve is the command's: same pairs, same functions, same matrix
    cli_out = tmp_path / "cli.json"
    assert main(["calibrate", "--board", *(str(boards / f"pose{p}") for p in POSES),
                 "--K", page.k_json.text(), "--out", str(cli_out)]) == 0
    cal = page.solved.run.run.calibration
    cli = load_calibration(cli_out)
    assert np.allclose(cal.M, cli.M, rtol=1e-7, atol=1e-9)
    true = load_calibration(boards.parent / f"{boards.name}-true.json")
    # the board calibration's own promise (tests/calib/test_calib_board.py)
    assert rotation_angle_deg(cal.R, true.R) < 0.5
    assert np.linalg.norm(np.ravel(cal.t) - np.ravel(true.t)) < 0.03  # metres
    n_all = len(page.solved.refs)
    qtbot.wait(500)  # the 3D view's still render
    pixels = shots.save(page.window(), screenshots / "calibration.png")
    for widget, least in ((page.image, 100), (page.cloud, 20), (page.bars, 5), (page.pano, 10)):
        assert shots.distinct_colours(shots.region(page.window(), widget, pixels)) > least

    # drop the worst pair: one fewer, and that one gone
    worst = int(np.argmax(page.solved.run.fit_px))
    dropped = page.solved.refs[worst]
    page.choose_pair(worst)
    assert page.drop_btn.isEnabled()
    page.drop_btn.click()
    qtbot.waitUntil(lambda: _settled(page) and len(page.solved.refs) == n_all - 1,
                    timeout=WAIT_MS)
    assert dropped not in page.solved.refs

    # leaving a pose out of three leaves too few: refused in words, and back when ticked again
    page.set_pose_used(1, False)
    qtbot.waitUntil(lambda: _settled(page) and page.solved is None, timeout=WAIT_MS)
    assert "need 3" in page.status.text()
    assert not page.save_btn.isEnabled()
    page.set_pose_used(1, True)
    qtbot.waitUntil(lambda: _settled(page) and page.solved is not None, timeout=WAIT_MS)

    # a manual pair: a board slot picked on the panorama, the pixel where the truth sees it
    i = page.pose_list.currentRow()
    view = page.poses[i]
    m = view.pano_map
    _, inverse, count = np.unique(np.column_stack([m["u"], m["v"]]), axis=0,
                                  return_inverse=True, return_counts=True)
    alone = count[inverse.ravel()] == 1  # slots with a panorama pixel of their own
    board = np.flatnonzero(np.isin(view.cloud.slot, m["slot"][alone]))
    corner_slot = int(view.cloud.slot[board[np.argmin(np.linalg.norm(
        view.cloud.xyz_m[board] - view.found.pairs.xyz_m[0], axis=1))]])
    k = int(np.flatnonzero(m["slot"] == corner_slot)[0])
    uv_true = true.project(view.point_of_slot(corner_slot)[None])[0]
    page.add_btn.setChecked(True)
    page.pick_pixel(*uv_true)
    page.pick_panorama(float(m["u"][k]), float(m["v"][k]))
    qtbot.waitUntil(lambda: _settled(page) and any(r.manual for r in page.solved.refs),
                    timeout=WAIT_MS)
    (j,) = [n for n, r in enumerate(page.solved.refs) if r.manual]
    (picked,) = page.selection.manual
    assert picked.slot == corner_slot and np.allclose(picked.uv_px, uv_true)
    # its error is the calibration's own at that point: under 0.5° and 3 cm, ≲ 8 px at 900 px
    err = np.linalg.norm(page.solved.run.run.calibration.project(
        np.array([picked.xyz_m]))[0] - uv_true)
    assert page.solved.run.fit_px[j] == pytest.approx(err, abs=1e-6) and err < 8.0

    # save: CALIB.json, its figure and the three exports; an existing one refused
    out = tmp_path / "saved" / "CALIB.json"
    out.parent.mkdir()
    page.out.setText(str(out))
    page.save_btn.click()
    qtbot.waitUntil(lambda: page.save_btn.isEnabled(), timeout=WAIT_MS)
    assert page.status.text().startswith("saved"), page.status.text()
    saved = load_calibration(out)
    assert np.allclose(saved.M, page.solved.run.run.calibration.M)
    doc = json.loads(out.read_text())
    assert len(doc["board"]["poses"]) == len(POSES)
    for suffix in (".png", ".kitti.txt", ".ros.yaml", ".koide3.json"):
        assert out.with_suffix(suffix).stat().st_size > 0, suffix
    before = out.stat().st_mtime_ns
    page.save_btn.click()
    qtbot.waitUntil(lambda: page.save_btn.isEnabled(), timeout=WAIT_MS)
    assert "not saved" in page.status.text() and "exists" in page.status.text()
    assert out.stat().st_mtime_ns == before
