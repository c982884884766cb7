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


def test_no_device_is_exit_3_with_one_line(tmp_path: Path):
    out = polarfuse("polarizer", "--port", str(tmp_path / "nothing"), "status", "--json")
    assert out.returncode == 3
    assert out.stderr.count("\n") == 1 and str(tmp_path / "nothing") in out.stderr
    assert out.stdout == ""


@pytest.mark.parametrize("deg", ["360", "-1", "north"])
def test_bad_angle_is_exit_2_naming_it(deg: str):
    out = polarfuse("polarizer", "--port", "/dev/null", "move", deg)
    assert out.returncode == 2 and "DEG" in out.stderr


@pytest.mark.parametrize("timeout", ["0", "-1", "nan", "soon"])
def test_bad_timeout_is_exit_2_naming_it_before_any_device_is_opened(timeout: str):
    # A timeout that is not > 0 used to reach the driver (exit 3, "no answer") or, as 0, to
    # mean the 40 s default.
    out = polarfuse("polarizer", "--port", "/dev/null", "home", "--timeout", timeout)
    assert out.returncode == 2 and "argument --timeout" in out.stderr
