"""The V4L2 capture source against a fake kernel side for both card families (stk1160, usbtv)."""

from __future__ import annotations

import errno
from pathlib import Path

import numpy as np
import pytest

from drivers.camera import open_camera
from drivers.camera import v4l2 as v4l2mod
from drivers.camera.v4l2 import V4l2Source, card_info, find_card, list_cards
from drivers.clock import ManualClock
from drivers.errors import DeviceTimeout, EndOfStream, LinkLost
from drivers.types import FrameSource
from tests.drivers.fake_v4l2 import NTSC, PAL, FakeCard, install

T0_MONO_NS = 5_000_000_000_000  # the card's first stamp: 5000 s after the host booted
FRAME_NS = 40_000_000  # PAL: 25 frames/s
WALL0_NS = 1_765_000_000_000_000_000


def _plan(seqs: list[int]) -> list[tuple[int, int]]:
    return [(s, T0_MONO_NS + s * FRAME_NS) for s in seqs]


def _expected_luma(seq: int, h: int = 576, w: int = 720) -> np.ndarray:
    rows, cols = np.mgrid[0:h, 0:w]
    return ((rows + cols + seq) % 256).astype(np.uint8)


@pytest.fixture
def clock() -> ManualClock:
    # Wall and monotonic 1.765e18 and 7000 s: the offset a frame's kernel stamp gets is their
    # difference, whatever the kernel stamped.
    return ManualClock(time_ns=WALL0_NS, monotonic_ns=7_000_000_000_000)


@pytest.mark.parametrize("family", ["stk1160", "usbtv"])
def test_frames_carry_luma_kernel_time_on_the_wall_clock_and_counted_gaps(
    monkeypatch: pytest.MonkeyPatch, clock: ManualClock, family: str
) -> None:
    card = FakeCard(family, plan=_plan([4, 5, 7, 8]))  # 6 lost
    install(monkeypatch, card)
    with open_camera("/dev/video0", clock=clock) as cam:
        assert isinstance(cam, FrameSource) and isinstance(cam, V4l2Source) and cam.is_live
        frames = [cam.read(timeout_s=2) for _ in range(4)]
        with pytest.raises(DeviceTimeout, match="v4l2:///dev/video0"):
            cam.read(timeout_s=0.2)
        counters = cam.counters()
    offset = WALL0_NS - 7_000_000_000_000
    assert cam.offset_ns == offset and counters["offset_ns"] == offset
    assert [f.seq for f in frames] == [4, 5, 7, 8]
    assert counters["seq_gaps"] == 1 and [f.meta["seq_gap"] for f in frames] == [0, 0, 1, 0]
    for f in frames:
        assert f.image.shape == (576, 720) and f.image.dtype == np.uint8
        np.testing.assert_array_equal(f.image, _expected_luma(f.seq))  # Y, not chroma
        t_kernel = T0_MONO_NS + f.seq * FRAME_NS
        assert f.meta["t_kernel_ns"] == t_kernel and f.t_ns == t_kernel + offset
    assert frames[0].meta["pixel_format"] == {"stk1160": "UYVY", "usbtv": "YUYV"}[family]
    # Input, then standard, then format, then buffers, before streaming: both families need it.
    order = [c for c in card.calls if c in ("S_INPUT", "S_STD", "S_FMT", "REQBUFS", "STREAMON")]
    assert order == ["S_INPUT", "S_STD", "S_FMT", "REQBUFS", "STREAMON", "REQBUFS"]  # + freeing
    assert card.std == PAL and not card.streaming and card.buffers == [] and card.open_files == 0


def test_usbtv_starts_in_ntsc_and_is_set_to_pal(monkeypatch: pytest.MonkeyPatch) -> None:
    card = FakeCard("usbtv", plan=_plan([0]))
    install(monkeypatch, card)
    assert card_info("/dev/video0").standard == "ntsc"
    with V4l2Source("/dev/video0") as cam:
        assert cam.read(timeout_s=2).image.shape == (576, 720)
    assert card.std == PAL


def test_the_standard_goes_in_as_a_64_bit_value_not_an_int(monkeypatch) -> None:
    # linuxpy's set_std(int) hands the kernel an int where it reads a pointer: EFAULT (#84).
    from linuxpy.video import device as vdev

    card = FakeCard("stk1160")
    install(monkeypatch, card)
    fd = card.open("/dev/video0").fileno()
    with pytest.raises(OSError) as exc:
        vdev.set_std(fd, PAL)
    assert exc.value.errno == errno.EFAULT
    with V4l2Source("/dev/video0"):
        pass  # and the source's own S_STD got through


@pytest.mark.parametrize("family", ["stk1160", "usbtv"])
def test_s_std_while_streaming_is_ebusy_and_restart_changes_the_standard(
    monkeypatch: pytest.MonkeyPatch, family: str
) -> None:
    import ctypes

    from linuxpy.ioctl import ioctl
    from linuxpy.video import raw

    card = FakeCard(family, plan=_plan([0, 1]))
    install(monkeypatch, card)
    with V4l2Source("/dev/video0") as cam:
        assert cam.read(timeout_s=2).image.shape == (576, 720)
        with pytest.raises(OSError) as exc:  # what the card says to S_STD while it streams
            ioctl(card.fd, raw.IOC.S_STD, ctypes.c_uint64(NTSC))
        assert exc.value.errno == errno.EBUSY
        card._plan.extend(_plan([0, 1]))  # the card's counter restarts with the stream
        cam.restart(standard="ntsc")
        f = cam.read(timeout_s=2)
        assert card.std == NTSC and f.image.shape == (480, 720) and f.meta["standard"] == "NTSC"
        np.testing.assert_array_equal(f.image, _expected_luma(0, 480))
        assert cam.counters()["seq_gaps"] == 0


def test_controls_are_listed_and_set_and_a_bad_one_is_named(monkeypatch) -> None:
    card = FakeCard("stk1160", plan=_plan([0]))
    install(monkeypatch, card)
    info = card_info("/dev/video0")
    brightness = next(c for c in info.controls if c.name == "brightness")
    assert (brightness.minimum, brightness.maximum, brightness.default, brightness.value) == (
        0, 255, 128, 128
    )
    assert [c.name for c in info.controls] == ["brightness", "contrast", "saturation", "hue"]
    with V4l2Source("/dev/video0", controls={"contrast": 100}) as cam:
        assert {c.name: c.value for c in cam.controls()}["contrast"] == 100
        assert cam.set_control("brightness", 200) == 200
        with pytest.raises(ValueError, match=r"brightness=300: must be in 0\.\.255"):
            cam.set_control("brightness", 300)
        with pytest.raises(ValueError, match=r"no control 'gain'.*brightness, contrast"):
            cam.set_control("gain", 1)  # gain belongs to the camera, not the card


def test_unplug_midstream_is_link_lost_and_close_ends(monkeypatch) -> None:
    card = FakeCard("usbtv", plan=_plan([0]))
    install(monkeypatch, card)
    cam = V4l2Source("/dev/video0")
    cam.read(timeout_s=2)
    card.unplugged = True
    with pytest.raises(LinkLost, match="/dev/video0"):
        cam.read(timeout_s=2)
    cam.close()
    with pytest.raises(LinkLost):  # still an error: the stream did not end cleanly
        cam.read(timeout_s=1)


def test_bad_options_and_missing_devices_are_named(monkeypatch) -> None:
    card = FakeCard("stk1160")
    install(monkeypatch, card)
    with pytest.raises(ValueError, match="standard='secam'"):
        V4l2Source("/dev/video0", standard="secam")
    with pytest.raises(ValueError, match=r"input 7: the card has 4 \(Composite0"):
        V4l2Source("/dev/video0", input_index=7)
    assert not card.buffers and card.open_files == 0  # nothing left allocated or open
    with pytest.raises(LinkLost, match="/dev/video9: cannot open"):
        V4l2Source("/dev/video9")


def test_cards_are_found_by_path_or_by_name(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setattr(v4l2mod, "DEV_DIR", tmp_path)
    cards = [FakeCard("stk1160", path=str(tmp_path / "video0"), fd=900),
             FakeCard("usbtv", path=str(tmp_path / "video2"), fd=902)]  # fmt: skip
    for c in cards:
        Path(c.path).touch()
    (tmp_path / "video1").touch()  # a node that is no card (the fake refuses to open it)
    install(monkeypatch, *cards)
    found = list_cards()
    assert [(c.path, c.driver) for c in found] == [(cards[0].path, "stk1160"),
                                                   (cards[1].path, "usbtv")]  # fmt: skip
    assert find_card("usbtv") == cards[1].path and find_card("/dev/video5") == "/dev/video5"
    with pytest.raises(LinkLost, match="no capture card named 'easycap'"):
        find_card("easycap")
    with V4l2Source("stk1160") as cam:
        assert cam.path == cards[0].path
    assert isinstance(EndOfStream("x"), LinkLost)


def test_camera_grab_writes_frames_with_kernel_timestamps_and_sequence_numbers(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import csv
    import json

    from app.cli import main

    card = FakeCard("stk1160", plan=_plan([10, 11, 13, 14]))  # 12 lost by the card
    install(monkeypatch, card)
    out = tmp_path / "grab"
    assert main(["camera", "grab", "/dev/video0", "--out", str(out), "--frames", "4",
                 "--set", "brightness=90", "--json"]) == 0  # fmt: skip
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 4 and summary["counters"]["seq_gaps"] == 1
    rows = list(csv.DictReader((out / "frames.csv").open()))
    assert [int(r["seq"]) for r in rows] == [10, 11, 13, 14]
    offset = int(rows[0]["offset_ns"])
    for r in rows:
        t_kernel = T0_MONO_NS + int(r["seq"]) * FRAME_NS
        assert int(r["t_kernel_ns"]) == t_kernel and int(r["t_ns"]) == t_kernel + offset
        pgm = (out / r["file"]).read_bytes()
        assert pgm.startswith(b"P5\n720 576\n255\n")
        img = np.frombuffer(pgm, np.uint8, offset=len(b"P5\n720 576\n255\n")).reshape(576, 720)
        np.testing.assert_array_equal(img, _expected_luma(int(r["seq"])))
    assert [int(r["seq_gap"]) for r in rows] == [0, 0, 1, 0]
    grab = json.loads((out / "grab.json").read_text())
    assert {c["name"]: c["value"] for c in grab["card"]["controls"]}["brightness"] == 128
    assert card.controls[0x00980900][4] == 90  # set before streaming

    # A second grab into the same folder is refused unless --overwrite; info names the card.
    assert main(["camera", "grab", "/dev/video0", "--out", str(out)]) == 2
    assert "holds a grab already" in capsys.readouterr().err
    assert main(["camera", "info", "/dev/video0", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["driver"] == "stk1160" and info["standards"] == ["PAL", "NTSC"]
    other = tmp_path / "other"
    assert main(["camera", "grab", "/dev/video0", "--out", str(other), "--set", "gain=3"]) == 2
    assert "no control 'gain'" in capsys.readouterr().err
    assert not other.exists() and card.open_files == 0 and not card.buffers


def test_camera_grab_takes_the_sim_frame_stream_too(tmp_path: Path, capsys) -> None:
    import csv
    import threading

    from app.cli import main
    from drivers.types import Frame
    from sim.wires import FrameServer

    server = FrameServer()
    stop = threading.Event()
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)

    def publish() -> None:
        seq = 0
        while not stop.wait(0.02):
            server.publish(Frame(img, 1_700_000_000_000_000_000 + seq, seq, {}))
            seq += 1

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        out = tmp_path / "g"
        assert main(["camera", "grab", server.url, "--out", str(out), "--frames", "3"]) == 0
    finally:
        stop.set()
        t.join()
        server.close()
    rows = list(csv.DictReader((out / "frames.csv").open()))
    assert len(rows) == 3 and all(r["t_kernel_ns"] == "" for r in rows)  # no kernel stamps here
    seqs = [int(r["seq"]) for r in rows]
    assert seqs == sorted(seqs) and all(int(r["t_ns"]) == 1_700_000_000_000_000_000 + s
                                        for r, s in zip(rows, seqs, strict=True))
    assert (out / rows[0]["file"]).read_bytes() == b"P5\n4 3\n255\n" + img.tobytes()
    assert "3 frames from tcp://" in capsys.readouterr().out
