"""``polarfuse lidar …`` as a stranger uses it: wrong pairings, existing outputs, full disks,
missing and wrong inputs. Each refusal is one line naming what is wrong, and nothing is left
half-written."""

from __future__ import annotations

import resource
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from app.cli import main
from drivers.pcap import read_udp

from .conftest import Capture

REPO = Path(__file__).resolve().parents[2]


def _err(capsys: pytest.CaptureFixture[str], argv: list[str], rc: int) -> str:
    assert main(argv) == rc
    return capsys.readouterr().err.strip()


def _base(shared_data: Path, name: str) -> tuple[str, str]:
    return str(shared_data / f"ml30s/{name}.pcap"), str(shared_data / f"ml30s/{name}.cal")


def _warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]


def test_a_table_of_another_device_is_warned_naming_both(shared_data, tmp_path, caplog) -> None:
    plus, _ = _base(shared_data, "ML30SPlus_Default")
    a1, a1_cal = _base(shared_data, "ML30S_A1_Default")
    out = str(tmp_path / "x.npz")
    assert main(["lidar", "export", plus, "--cal", a1_cal, "--frames", "0:3", "--out", out]) == 0
    (said,) = _warnings(caplog)  # once, not once a frame
    assert "ML30S_A1_Default.cal" in said and "ML30S+" in said, said
    caplog.clear()
    # Its own table: no word.
    argv = ["lidar", "export", a1, "--cal", a1_cal, "--frames", "0", "--out", out, "--overwrite"]
    assert main(argv) == 0 and _warnings(caplog) == []


def test_plus_correction_on_an_ml30s_capture_is_refused(a1: Capture, tmp_path, capsys) -> None:
    out = tmp_path / "x.npz"
    argv = ["lidar", "export", str(a1.pcap), "--cal", str(a1.cal), "--plus-correction",
            "--out", str(out)]  # fmt: skip
    err = _err(capsys, argv, 2)
    assert "--plus-correction" in err and "ML30S_A1_Default.pcap" in err and "ML30S" in err
    assert len(err.splitlines()) == 1 and not out.exists()


def test_existing_outputs_are_refused_unless_overwrite(a1: Capture, tmp_path, capsys) -> None:
    old = tmp_path / "old.pcap"
    old.write_bytes(b"an 8.7 MB recording")
    cases = [
        ["lidar", "listen", "--port", "0", "--seconds", "0.2", "--record", str(old)],
        ["lidar", "export", str(a1.pcap), "--cal", str(a1.cal), "--out", str(tmp_path / "o.npz")],
        ["lidar", "calibration", "127.0.0.1", "--tcp-port", "1", "--out", str(tmp_path / "o.cal")],
    ]
    (tmp_path / "o.npz").write_bytes(b"kept")
    (tmp_path / "o.cal").write_bytes(b"kept")
    for argv in cases:
        err = _err(capsys, argv, 2)
        assert "already exists" in err and "--overwrite" in err and len(err.splitlines()) == 1
    assert old.read_bytes() == b"an 8.7 MB recording"
    assert (tmp_path / "o.npz").read_bytes() == (tmp_path / "o.cal").read_bytes() == b"kept"
    assert main([*cases[1], "--overwrite"]) == 0 and (tmp_path / "o.npz").stat().st_size > 1000


def _limited(limit_bytes: int):
    """A child's file size limit: past it a write fails (EFBIG), as on a full disk."""

    def pre() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return pre


def test_export_on_a_full_disk_is_exit_2_naming_the_file_nothing_left(a1: Capture, tmp_path):
    out = tmp_path / "big.npz"
    r = subprocess.run(
        [sys.executable, "-m", "app.cli", "lidar", "export", str(a1.pcap), "--cal", str(a1.cal),
         "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, preexec_fn=_limited(1 << 20), timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert str(out) in last and "cannot write" in last and "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []  # no temporary, no half file


@pytest.mark.slow
def test_listen_recording_on_a_full_disk_is_exit_2_and_keeps_whole_records(a1: Capture, tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    rec = tmp_path / "rec.pcap"
    limit = 300_000  # about 220 of the 1,600 packets
    listener = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "lidar", "listen", "--host", "127.0.0.1", "--port",
         str(port), "--seconds", "8", "--record", str(rec)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=_limited(limit),
    )  # fmt: skip

    def send() -> None:
        threading.Event().wait(1.5)  # the listener binds first
        subprocess.run([sys.executable, "-m", "tests.lidar.sender", str(a1.pcap), "127.0.0.1",
                        str(port), "--rate", "4000"], cwd=REPO, check=True, capture_output=True)

    t = threading.Thread(target=send)
    t.start()
    _, err = listener.communicate(timeout=60)
    t.join()
    assert listener.returncode == 2, err
    last = err.strip().splitlines()[-1]
    assert str(rec) in last and "cannot write" in last and "device error" not in err, err
    # What fit is a capture of whole records, every one a packet that was sent.
    kept = list(read_udp(rec))
    assert len(kept) > 100 and rec.stat().st_size <= limit
    assert (rec.stat().st_size - 24) % (16 + 1346) == 0
    sent = {d.payload for d in read_udp(a1.pcap)}
    assert all(d.payload in sent for d in kept)


def test_messages_name_the_real_problem(a1: Capture, tmp_path, capsys) -> None:
    out = str(tmp_path / "x.npz")
    export = ["lidar", "export", str(a1.pcap), "--out", out]
    cases = [
        # No --frames given: the port is what selects nothing.
        ([*export, "--cal", str(a1.cal), "--port", "1"], "no ML-30S frames on UDP port 1"),
        ([*export, "--cal", str(tmp_path / "none.cal")], "--cal"),
        ([*export, "--cal", str(tmp_path)], "is a folder"),
        (["lidar", "info", str(tmp_path)], "is a folder, not a capture file"),
        (["lidar", "info", str(tmp_path / "none.pcap")], "no such capture file"),
    ]
    for argv, words in cases:
        err = _err(capsys, argv, 2)
        assert words in err and len(err.splitlines()) == 1, err
        assert "Errno" not in err and "--frames" not in err, err
    with pytest.raises(SystemExit) as exc:
        main(["lidar", "info", str(a1.pcap), "--device-ip", "999.1.1.1"])
    assert exc.value.code == 2 and "999.1.1.1" in capsys.readouterr().err


def test_a_torn_record_is_warned_about_once(a1: Capture, tmp_path, caplog) -> None:
    torn = tmp_path / "torn.pcap"
    torn.write_bytes(a1.pcap.read_bytes()[:-100])
    # The port is found by a first pass over the file, the frames by a second.
    assert main(["lidar", "export", str(torn), "--cal", str(a1.cal), "--out",
                 str(tmp_path / "x.npz")]) == 0  # fmt: skip
    assert sum("torn record" in w for w in _warnings(caplog)) == 1, caplog.text


@pytest.mark.slow
def test_listen_stopped_mid_stream_counts_the_frames_info_counts(a1: Capture, tmp_path, capsys):
    import json

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    rec = tmp_path / "rec.pcap"

    def send() -> None:
        threading.Event().wait(0.5)
        subprocess.run([sys.executable, "-m", "tests.lidar.sender", str(a1.pcap), "127.0.0.1",
                        str(port), "--rate", "1600", "--repeat", "4"], cwd=REPO, check=True,
                       capture_output=True)  # fmt: skip

    t = threading.Thread(target=send)
    t.start()
    # Stopped while packets still flow: the last frame is open when the listener closes.
    argv = ["lidar", "listen", "--host", "127.0.0.1", "--port", str(port), "--seconds", "2.5",
            "--record", str(rec), "--json"]  # fmt: skip
    assert main(argv) == 0
    got = json.loads(capsys.readouterr().out)
    t.join()
    assert main(["lidar", "info", str(rec), "--port", str(port), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert 0 < got["datagrams"] < 6400  # stopped before the sender was done
    assert (got["frames"], got["complete_frames"]) == (info["frames"], info["complete_frames"])
    assert got["packets"] == info["packets"]


def test_every_lidar_verb_is_in_the_readme_table() -> None:
    import argparse
    import re

    from app.cli import build_parser

    parser = build_parser()
    top = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    lidar = top.choices["lidar"]
    verbs = next(a for a in lidar._actions if isinstance(a, argparse._SubParsersAction)).choices
    readme = (REPO / "README.md").read_text()
    listed = set(re.findall(r"^\| `lidar (\w+)", readme, flags=re.MULTILINE))
    assert set(verbs) == listed
