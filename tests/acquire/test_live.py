"""``polarfuse capture`` against the live simulated bench and a replay, as a user runs it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.cmd_session import check_session
from drivers.session import open_session

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]


def _children(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (from /proc), deepest last."""
    out, todo = [], [pid]
    while todo:
        parent = todo.pop()
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == parent and fields[0] != "Z":
                child = int(stat.parent.name)
                out.append(child)
                todo.append(child)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _capture(*argv: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "app.cli", "capture", *argv, "--json",
                             "--log-level", "error"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_capture_sim_passes_verify_and_leaves_no_bench_behind(tmp_path) -> None:
    out = tmp_path / "S"
    proc = _capture("--sim", "glass-cart", "--frames-per-angle", "8", "--out", str(out))
    kids: list[int] = []
    deadline = time.monotonic() + 120
    while not kids and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
        kids = _children(proc.pid)
    assert kids, "the live bench runs as a child of the capture"
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["complete"] and summary["cycle_s"] > 0
    assert set(summary["frames_kept"]) == {"0", "45", "90", "135"}
    assert check_session(out).code == 0
    assert not [k for k in kids if _alive(k)]


def test_kill_9_mid_capture_leaves_an_intact_incomplete_session(tmp_path) -> None:
    out = tmp_path / "K"
    proc = _capture("--sim", "glass-cart", "--frames-per-angle", "8", "--out", str(out))
    index = out / "streams" / "camera" / "index.csv"
    deadline = time.monotonic() + 300
    kids: list[int] = []
    while time.monotonic() < deadline:
        kids = kids or _children(proc.pid)
        if index.is_file() and len(index.read_text().splitlines()) > 12:
            break
        time.sleep(0.2)
    kids = _children(proc.pid) or kids
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    v = check_session(out)
    assert v.code == 4, v
    s = open_session(out)
    pngs = [rel for rel in s.files if rel.endswith(".png")]
    assert pngs
    for rel in pngs:  # every frame listed is whole (its sha256 was checked by verify)
        assert s.read_image(rel).shape == (576, 720)
    t_end = time.monotonic() + 20
    while time.monotonic() < t_end and [k for k in kids if _alive(k)]:
        time.sleep(0.2)
    assert kids and not [k for k in kids if _alive(k)], "a sim process outlived the capture"
    # Its replay would run out of frames before a capture of it could finish: refused as bad
    # input, naming the folder, before any bench starts or any output is made.
    again = _capture("--replay", str(out), "--frames-per-angle", "8", "--out",
                     str(tmp_path / "KR"))
    _, stderr = again.communicate(timeout=60)
    assert again.returncode == 2, stderr
    assert f"{out}: its capture is incomplete (it stopped while running)" in stderr
    assert not (tmp_path / "KR").exists()


def test_capture_of_a_replay_keeps_the_recorded_frames(rendered, tmp_path) -> None:
    # The replay serves R's streams on one timeline; a capture of it must judge every frame as
    # the render did, so it keeps the same sequence numbers and averages the same bytes.
    out = tmp_path / "RR"
    proc = _capture("--replay", str(rendered), "--frames-per-angle", "8", "--out", str(out))
    _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    r, c = open_session(rendered).manifest, open_session(out).manifest
    assert c["frames_kept"] == r["frames_kept"]
    for k in ("000", "045", "090", "135"):
        assert (out / "capture" / f"I{k}.tiff").read_bytes() == (
            rendered / "capture" / f"I{k}.tiff").read_bytes()


@pytest.mark.parametrize("kind", ["unplug", "reset"])
def test_live_fault_mid_capture_resumes_and_finishes(tmp_path, kind) -> None:
    # The live bench pulls the controller's cable (or resets its MCU) 0.1 s after 45 deg is
    # reached; the capture reconnects, homes again if the device says so, takes 45 deg again.
    import argparse
    import threading

    from app.acquire import CaptureController
    from app.benchcfg import BenchConfig
    from app.cmd_capture import open_bench, settings_from

    args = argparse.Namespace(sim="glass-cart", replay=None, seed=4, lux=None, cal=None,
                              polarizer=None, camera=None, lidar=None, frames_per_angle=4,
                              settle_s=None, dark=0)
    cfg = BenchConfig()
    with open_bench(args, cfg) as devices:
        control = devices.control
        assert control is not None

        def on_event(ev) -> None:
            if ev.kind == "angle_reached" and ev.angle_deg == 45.0 and not fired:
                fired.append(ev)
                if kind == "reset":
                    control({"cmd": "reset", "device": "polarizer"})
                else:
                    control({"cmd": "stop", "device": "polarizer"})
                    threading.Timer(0.5, control, [{"cmd": "start",
                                                    "device": "polarizer"}]).start()

        fired: list[object] = []
        ctl = CaptureController(tmp_path / kind, devices, settings=settings_from(args, cfg),
                                on_event=on_event)
        summary = ctl.run()
    assert summary["complete"] and summary["faults"] >= 1
    for k, reached in summary["angles_reached_deg"].items():
        assert reached == pytest.approx(float(k), abs=0.05)
    m = open_session(tmp_path / kind).manifest
    angles = [mv["angle_deg"] for mv in m["moves"]]
    assert angles[:2] == [0.0, 45.0] and angles[-2:] == [90.0, 135.0] and angles.count(45.0) >= 2
    assert check_session(tmp_path / kind).code == 0
