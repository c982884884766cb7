"""The wire format against firmware/PROTOCOL.md, the byte log, and USB discovery."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from serial.tools.list_ports_common import ListPortInfo

from drivers.polarizer_link import ByteLog, find_ports, read_byte_log
from drivers.polarizer_protocol import (
    ERRORS_CSV,
    USB_PID,
    USB_VID,
    Banner,
    Event,
    LineSplitter,
    Reply,
    StatusFrame,
    format_angle,
    format_command,
    load_errors,
    parse_line,
)

PROTOCOL_MD = ERRORS_CSV.parent / "PROTOCOL.md"


def example_device_lines() -> list[str]:
    """Every device line of the example exchange in PROTOCOL.md §8."""
    text = PROTOCOL_MD.read_text()
    block = text[text.index("## 8. Example exchange"):]
    block = block[block.index("```") + 3:]
    block = block[: block.index("```")]
    return [ln[2:].split("   ")[0].strip() for ln in block.splitlines() if ln.startswith("< ")]


def test_every_example_device_line_parses():
    lines = example_device_lines()
    assert len(lines) >= 10  # the example is there and was read
    kinds = [type(parse_line(ln)) for ln in lines]
    assert set(kinds) == {Banner, Reply, Event, StatusFrame}


def test_example_lines_decode_to_their_fields():
    status = parse_line("ok@2 <IDLE|deg=?|tgt=?|pos=0|moving=0|homed=0|err=0|flags=0x00|t=1510>")
    assert isinstance(status, Reply) and status.tag == 2 and status.frame is not None
    assert status.frame.deg is None and not status.frame.homed and status.frame.device_ms == 1510
    frame = parse_line(
        "<IDLE|deg=44.979|tgt=45.000|pos=1600|moving=0|homed=1|err=0|flags=0x12|t=5>"
    )
    assert isinstance(frame, StatusFrame)
    got = (frame.deg, frame.target_deg, frame.pos_usteps, frame.flags)
    assert got == (44.979, 45.0, 1600, 0x12)
    err = parse_line("err@3:9 not homed\r\n")
    assert isinstance(err, Reply) and (err.ok, err.tag, err.code, err.text) == (False, 3, 9,
                                                                              "not homed")
    ev = parse_line("[EV:DONE deg=45.000 tgt=45.000 pos=1600 us=520000 t=5226]")
    assert isinstance(ev, Event) and ev.kind == "DONE" and ev.angle() == 45.0
    assert ev.fields["us"] == "520000" and ev.device_ms == 5226
    ban = parse_line("POLCTL fw=0.1.0 proto=1 serial=3F2A09C1D4E57B8600A1C2D3 boot=7 up=1503")
    assert ban == Banner("0.1.0", 1, "3F2A09C1D4E57B8600A1C2D3", 7, 1503)


@pytest.mark.parametrize("bad", ["", "hello", "<IDLE|deg=1>", "ok@x", "err@3 nine", "[EV:DONE"])
def test_malformed_device_lines_raise_value_error(bad: str):
    with pytest.raises(ValueError, match="device line"):
        parse_line(bad)


def test_commands_are_tagged_and_bounded():
    assert format_command("MOVE 45.000", tag=5) == b"@5 MOVE 45.000\n"
    # The XOR of "@5 STATUS" computed by hand: the suffix is its two hex digits.
    body = b"@5 STATUS"
    x = 0
    for b in body:
        x ^= b
    assert format_command("STATUS", tag=5, with_checksum=True) == body + b"*%02X\n" % x
    with pytest.raises(ValueError, match="64 bytes"):
        format_command("SET CAL " + "1" * 60, tag=1)
    with pytest.raises(ValueError, match="printable"):
        format_command("MOVE\x0145")


@pytest.mark.parametrize("command", ["MOVE 45\u00b0", "GET ?", "STOP!", "MOVE\x1845"])
def test_command_with_a_real_time_or_non_ascii_byte_is_refused(command: str):
    # "MOVE 45°" used to go out as "MOVE 45?": the device takes "?" out as a status request and
    # moves to 45; a "!" inside a line would stop the running move.
    with pytest.raises(ValueError, match="command"):
        format_command(command, tag=3)


@pytest.mark.parametrize(("deg", "text"), [(0, "0.000"), (45, "45.000"), (359.9996, "0.000"),
                                            (12.3456, "12.346"), (0.0004, "0.000")])
def test_angles_are_written_in_millidegrees(deg: float, text: str):
    assert format_angle(deg) == text


@pytest.mark.parametrize("deg", [-0.001, 360.0, float("nan"), float("inf")])
def test_angle_out_of_range_names_the_argument(deg: float):
    with pytest.raises(ValueError, match="target"):
        format_angle(deg, name="target")


def test_error_table_puts_codes_into_words():
    table = load_errors()
    assert table[9].text == "not homed"  # the text PROTOCOL.md's example shows for err:9
    assert sorted(table) == list(range(1, len(table) + 1))


def test_error_table_errors_name_file_and_line(tmp_path: Path):
    bad = tmp_path / "errors.csv"
    bad.write_text("code,name,meaning\n1,A,first\nx,B,second\n")
    with pytest.raises(ValueError, match=r"errors\.csv:3"):
        load_errors(bad)


def test_splitter_survives_garbage_and_resyncs(rng: np.random.Generator):
    sp = LineSplitter(max_bytes=640)
    garbage = rng.integers(0x21, 0x7F, 5000, dtype=np.uint8).tobytes().replace(b"\n", b"")
    assert sp.feed(garbage) == []
    assert sp.overflows >= 1
    lines = sp.feed(b"\nok@1\r\n<IDLE|deg=?")
    assert lines[-1] == b"ok@1"
    assert sp.feed(b"|x>\r\n") == [b"<IDLE|deg=?|x>"]


def test_byte_log_round_trips_every_byte_value(tmp_path: Path):
    path = tmp_path / "polarizer.jsonl"
    log = ByteLog(path)
    every = bytes(range(256))
    log.record("tx", every, t_ns=1)
    log.record("rx", b"ok@1\r\n", t_ns=2)
    log.close()
    assert read_byte_log(path) == [(1, "tx", every), (2, "rx", b"ok@1\r\n")]
    path.write_text(path.read_text() + "{not json\n")
    with pytest.raises(ValueError, match=r"polarizer\.jsonl:3"):
        read_byte_log(path)


def _port(device: str, vid: int, pid: int, serial: str) -> ListPortInfo:
    info = ListPortInfo(device, skip_link_detection=True)
    info.vid, info.pid, info.serial_number = vid, pid, serial
    info.apply_usb_info()
    return info


def test_discovery_matches_vid_pid_and_serial():
    ports = [
        _port("/dev/ttyACM0", 0x2E8A, 0x000A, "E66138935F"),
        _port("/dev/ttyACM2", USB_VID, USB_PID, "3F2A09C1D4E57B8600A1C2D3"),
        _port("/dev/ttyACM1", USB_VID, USB_PID, "00000000AAAAAAAABBBBBBBB"),
    ]
    assert find_ports(vid=USB_VID, pid=USB_PID, ports=ports) == ["/dev/ttyACM1", "/dev/ttyACM2"]
    assert find_ports(vid=USB_VID, pid=USB_PID, serial_number="3f2a09c1d4e57b8600a1c2d3",
                      ports=ports) == ["/dev/ttyACM2"]
    # The ids are the ones PROTOCOL.md §6 gives.
    assert re.search(r"VID:PID \| \*\*1209:0001\*\*", PROTOCOL_MD.read_text())
