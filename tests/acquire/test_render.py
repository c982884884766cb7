"""``sim render``: the sim's devices in virtual time, captured by the one capture sequence."""

from __future__ import annotations

import argparse
import stat
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.cmd_session import check_session
from app.simrender import make_render, render_session
from drivers.fileio import umask_mode
from drivers.polarizer_link import read_byte_log
from drivers.session import open_session

pytestmark = pytest.mark.slow


def test_render_passes_session_verify(rendered, capsys) -> None:
    assert main(["session", "verify", str(rendered)]) == 0
    assert "complete" in capsys.readouterr().out
    m = open_session(rendered).manifest
    assert m["complete"] is True and set(m["frames_kept"]) == {"0", "45", "90", "135"}
    # The timing model is recorded with the settings it was judged by.
    assert m["settings"]["capture"]["timing"]["latency_s"] == pytest.approx(0.012)
    # The first move, to 0 deg, was sent though the shaft stood there after homing.
    assert m["moves"][0]["angle_deg"] == 0.0 and m["moves"][0]["device_us"] == 0


def test_every_file_gets_the_umask_mode(rendered) -> None:
    want = umask_mode()
    modes = {p.relative_to(rendered).as_posix(): stat.S_IMODE(p.stat().st_mode)
             for p in rendered.rglob("*") if p.is_file()}
    assert modes and {rel for rel, mode in modes.items() if mode != want} == set()


def test_selection_never_reads_the_sims_truth_metadata(rendered, tmp_path) -> None:
    # The sim camera's frames carry their true angles and a "moving" flag a real card cannot
    # send; with them stripped the same seed must keep the same frames, to the byte.
    out = tmp_path / "stripped"
    render_session(out, scene="glass-cart", seed=11, frames_per_angle=8, truth_meta=False)
    a, b = open_session(rendered), open_session(out)
    assert b.manifest["frames_kept"] == a.manifest["frames_kept"]
    for k in ("000", "045", "090", "135"):
        assert (out / "capture" / f"I{k}.tiff").read_bytes() == (
            rendered / "capture" / f"I{k}.tiff").read_bytes()


@pytest.mark.parametrize(("argv", "name"), [
    (["--lux", "1e300"], "--lux"),
    (["--lux", "inf"], "--lux"),
    (["--frames-per-angle", "1000000000"], "--frames-per-angle"),
])
def test_huge_arguments_are_refused_naming_them_and_write_nothing(tmp_path, capsys, argv,
                                                                   name) -> None:
    out = tmp_path / "s"
    try:
        rc = main(["sim", "render", "--out", str(out), *argv])
    except SystemExit as exc:  # refused by the argument's own type
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and name in err[0]
    assert not out.exists()
    with pytest.raises(ValueError, match=name):
        render_session(out, lux=1e300 if name == "--lux" else None,
                       frames_per_angle=4 if name == "--lux" else 10**9)
    assert not out.exists()


def test_ctrl_c_keeps_an_intact_incomplete_session_and_says_what(tmp_path, capsys) -> None:
    from app.cmd_capture import run_controller

    out = tmp_path / "cut"
    kept = []

    def interrupt(ev) -> None:
        if ev.kind == "frame" and ev.verdict == "kept":
            kept.append(ev.seq)
            if ev.angle_deg == 90.0 and ev.kept == 3:
                raise KeyboardInterrupt

    ctl, bench = make_render(out, scene="glass-cart", seed=5, frames_per_angle=4,
                             on_event=interrupt)
    try:
        rc = run_controller(argparse.Namespace(json=False), ctl, lambda s: (s, ""))
    finally:
        bench.close()
    err = capsys.readouterr().err
    assert rc == 130
    assert "interrupted during taking frames at 90 deg" in err and "0 deg, 45 deg" in err
    v = check_session(out)
    assert v.code == 4 and v.missing == ["capture/I090.tiff", "capture/I135.tiff"]
    s = open_session(out)
    for rel in s.files:
        if rel.endswith(".png"):
            assert s.read_image(rel).shape == (576, 720)  # every frame written is whole
    assert main(["session", "verify", str(out)]) == 4
    assert "missing: capture/I090.tiff, capture/I135.tiff" in capsys.readouterr().err
    # The partial folder is not taken for a finished session: it is named, and --overwrite
    # replaces it.
    assert main(["sim", "render", "--out", str(out), "--frames-per-angle", "2"]) == 2
    assert "incomplete session" in capsys.readouterr().err
    assert main(["sim", "render", "--out", str(out), "--frames-per-angle", "2",
                 "--overwrite"]) == 0
    assert check_session(out).code == 0


def _true_axis_ok(out: Path) -> None:
    s = open_session(out)
    truth = s.read_json("truth.json")
    pol = truth["polarization"]
    for k, axis in pol["true_axis_deg"].items():
        # The shaft's true axis during the kept frames: nominal + the mount's zero offset, to
        # its static error (microstep non-linearity and friction, < 0.1 deg).
        assert axis - float(k) == pytest.approx(pol["zero_offset_deg"], abs=0.1)
    kept = [q for seqs in s.manifest["frames_kept"].values() for q in seqs]
    assert not [q for q in kept if truth["camera_frames"][str(q)]["moving"]]


@pytest.mark.parametrize("kind", ["unplug", "reset"])
def test_a_fault_mid_capture_resumes_at_the_angle_in_progress(tmp_path, kind) -> None:
    out = tmp_path / kind
    summary = render_session(out, scene="glass-cart", seed=3, frames_per_angle=4,
                             faults=[(kind, 45.0, 0.05)])
    assert summary["complete"] and summary["faults"] == 1
    assert set(summary["angles_reached_deg"]) == {"0", "45", "90", "135"}
    assert check_session(out).code == 0
    m = open_session(out).manifest
    assert [mv["angle_deg"] for mv in m["moves"]] == [0.0, 45.0, 45.0, 90.0, 135.0]
    tx = b"".join(d for _, direction, d in read_byte_log(out / "streams/polarizer.jsonl")
                  if direction == "tx")
    # After a reset the device says it is not homed, so it is homed again; an unplug alone
    # leaves the position known.
    assert tx.count(b" HOME") == (2 if kind == "reset" else 1)
    _true_axis_ok(out)


def test_a_dark_capture_gives_the_black_level_per_pixel_and_removes_the_clip_bias(tmp_path):
    out = tmp_path / "dark"
    render_session(out, scene="glass-cart", seed=2, frames_per_angle=8, dark_frames=16)
    s = open_session(out)
    dark = s.read_image("capture/dark.tiff").astype(np.float64)
    truth = s.read_json("truth.json")
    assert dark.shape == (576, 720)
    assert s.manifest["black_level_file"] == "capture/dark.tiff"
    assert s.manifest["black_level_dn"] == pytest.approx(dark.mean(), rel=1e-6)
    assert len([r for r in s.camera_index() if r["verdict"] == "dark"]) == 16
    # At 1e-3 lx the card clips the noise below black (Y >= 1), so S0 computed with the nominal
    # black level reads high (measured +1.06 DN over a truth mean of 3.2 DN); the dark frame
    # went through the same clip, and with it per pixel the bias drops to -0.30 DN.
    imgs = [s.read_image(f"capture/I{a:03d}.tiff").astype(np.float64) for a in (0, 45, 90, 135)]
    s0 = sum(imgs) / 2
    s0_true = s.read_npz("truth.npz")["stokes_dn"][0].astype(np.float64)
    black = truth["camera"]["black_level_dn"]
    nominal_bias = float((s0 - 2 * black - s0_true).mean())
    dark_bias = float((s0 - 2 * dark - s0_true).mean())
    assert nominal_bias > 0.7
    assert abs(dark_bias) < 0.5 and abs(dark_bias) < nominal_bias / 2
