"""``polarfuse sim controller`` and ``polarfuse polarizer …`` as separate processes on a pty."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.polarizer_protocol import move_duration_s

REPO = Path(__file__).resolve().parents[2]


def polarfuse(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=60)


@pytest.fixture
def controller(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], str]]:
    link = tmp_path / "ttyPOL"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "sim", "controller", "--link", str(link),
         "--rest-deg", "358", "--zero-offset", "0.5"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    yield proc, json.loads(line)["port"]
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=10)


@pytest.mark.slow
def test_controller_prints_its_port_and_serves_the_polarizer_verbs(controller):
    proc, port = controller
    assert Path(port).is_symlink()
    out = polarfuse("polarizer", "--port", port, "identify", "--json")
    assert out.returncode == 0, out.stderr
    ident = json.loads(out.stdout)
    assert set(ident) == {"firmware", "protocol", "serial", "boot_count"}
    assert ident["protocol"] == 1 and len(ident["serial"]) == 24 and ident["boot_count"] == 1

    status = json.loads(polarfuse("polarizer", "status", "--port", port, "--json").stdout)
    assert status == {"deg": None, "moving": False, "homed": False, "error": None}

    out = polarfuse("polarizer", "--port", port, "move", "45", "--json")
    assert out.returncode == 3 and out.stderr.count("\n") == 1 and "not homed" in out.stderr

    out = polarfuse("polarizer", "--port", port, "home", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["homed"] is True

    out = polarfuse("polarizer", "--port", port, "move", "45", "--json")
    assert out.returncode == 0, out.stderr
    move = json.loads(out.stdout)
    assert set(move) == {"target_deg", "reached_deg", "elapsed_s"}
    assert move["target_deg"] == 45.0 and abs(move["reached_deg"] - 45.0) <= 0.03
    # Host wall time from MOVE to the DONE event: the profile's 0.52 s plus pty and scheduling
    # latency on a shared machine, which stays well under 0.1 s.
    want_s = move_duration_s(1600, vmax=3200, amax=160_000)
    assert want_s <= move["elapsed_s"] < want_s + 0.1

    status = json.loads(polarfuse("polarizer", "--port", port, "status", "--json").stdout)
    assert status == {"deg": 45.0, "moving": False, "homed": True, "error": None}

    proc.send_signal(signal.SIGUSR2)  # reset the simulated MCU: the link comes back unhomed
    for _ in range(50):
        out = polarfuse("polarizer", "--port", port, "status", "--json")
        if out.returncode == 0:
            break
    assert json.loads(out.stdout)["homed"] is False
    out = polarfuse("polarizer", "--port", port, "identify", "--json")
    assert json.loads(out.stdout)["boot_count"] == 2

    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
    assert not os.path.lexists(port)


@pytest.mark.slow
def test_no_device_is_exit_3_with_one_line(tmp_path: Path):
    out = polarfuse("polarizer", "--port", str(tmp_path / "nothing"), "status", "--json")
    assert out.returncode == 3
    assert out.stderr.count("\n") == 1 and str(tmp_path / "nothing") in out.stderr
    # With --json the failure is a document on stdout too (it used to print nothing there).
    doc = json.loads(out.stdout)
    assert doc["exit"] == 3 and str(tmp_path / "nothing") in doc["error"]


@pytest.mark.slow
@pytest.mark.parametrize("deg", ["360", "-1", "north"])
def test_bad_angle_is_exit_2_naming_it(deg: str):
    out = polarfuse("polarizer", "--port", "/dev/null", "move", deg)
    assert out.returncode == 2 and "DEG" in out.stderr


@pytest.mark.slow
@pytest.mark.parametrize("timeout", ["0", "-1", "nan", "soon"])
def test_bad_timeout_is_exit_2_naming_it_before_any_device_is_opened(timeout: str):
    # A timeout that is not > 0 used to reach the driver (exit 3, "no answer") or, as 0, to
    # mean the 40 s default.
    out = polarfuse("polarizer", "--port", "/dev/null", "home", "--timeout", timeout)
    assert out.returncode == 2 and "argument --timeout" in out.stderr


@pytest.mark.slow
def test_flags_before_the_verb_are_honoured(controller):
    # --json given before the verb used to be undone by the verb's own default: text came out.
    _, port = controller
    for args in (("polarizer", "--port", port, "--json", "identify"),
                 ("--json", "polarizer", "--port", port, "identify")):
        out = polarfuse(*args)
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout)["protocol"] == 1


def _home(port: str, *, vmax: int = 3200) -> None:
    """Home, and set the cruise speed (the device keeps it until reset): at 400 µsteps/s a half
    turn takes 16 s, so a second command lands mid-move however loaded the machine is."""
    from drivers.polarizer import Polarizer

    out = polarfuse("polarizer", "--port", port, "home", "--json")
    assert out.returncode == 0, out.stderr
    with Polarizer.open(port) as pol:
        assert pol.set_setting("vmax", vmax) == vmax


@pytest.mark.slow
def test_ctrl_c_during_a_move_stops_the_motor_and_says_so(controller):
    # Ctrl-C used to end the command silently (rc 130) while the motor went on to 180°.
    _, port = controller
    _home(port, vmax=200)  # 32 s for the half turn: Ctrl-C lands mid-move even when starved
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "--log-level", "info", "polarizer", "--port", port,
         "move", "180"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # Ctrl-C as a terminal delivers it: a runner started in the background (as a CI job may
        # be) ignores SIGINT, and a child inherits that, so Python would install no handler.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    assert proc.stderr is not None
    seen = []
    for line in proc.stderr:  # wait until the device has accepted the move: 32 s planned
        seen.append(line)
        if "moving to 180.000" in line:
            break
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    err = "".join(seen) + err
    assert proc.returncode == 130, err
    assert "interrupted: move to 180.000 deg; motor stopped at" in err
    status = json.loads(polarfuse("polarizer", "--port", port, "status", "--json").stdout)
    assert status["moving"] is False and 0.0 < status["deg"] < 180.0
    said = float(err.split("motor stopped at ")[1].split(" deg")[0])
    assert said == status["deg"]


@pytest.mark.slow
def test_a_move_that_outlasts_its_timeout_says_what_the_device_said_and_stop_stops_it(controller):
    # --timeout 0.01 used to say "no answer" though the device had answered and was moving.
    _, port = controller
    _home(port, vmax=400)
    out = polarfuse("polarizer", "--port", port, "move", "180", "--timeout", "0.01")
    assert out.returncode == 3
    assert "accepted it (6400 µsteps, 16.00 s planned) and reports moving at" in out.stderr
    assert "no answer" not in out.stderr and out.stderr.count("\n") == 1
    out = polarfuse("polarizer", "--port", port, "stop", "--json")
    assert out.returncode == 0, out.stderr
    status = json.loads(out.stdout)
    assert status["moving"] is False and 0.0 < status["deg"] < 180.0
    out = polarfuse("polarizer", "--port", port, "stop")
    assert out.returncode == 0 and out.stdout == f"stopped at {status['deg']:.3f} deg\n"
