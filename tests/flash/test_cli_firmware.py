"""``polarfuse firmware flash`` end to end on the simulated bootloader.

When the simulated chip is reset into its flash, a simulated controller (the firmware's own core,
host-built from the same sources, on a pty) comes up in its place, so the command's wait for the
controller and its ``polarizer identify`` run against the real driver.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from drivers.wchisp import protocol as p
from sim.controller import PtyController, VirtualController
from tests.flash.fake_bootloader import FakeBackend, SimChip

VERSION = (Path(__file__).resolve().parents[2] / "firmware/core/pf_core.h").read_text() \
    .split('PF_FW_VERSION "')[1].split('"')[0]


@pytest.fixture
def bootloader(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    servers: list[PtyController] = []
    link = tmp_path / "polarctl"

    def boot(_flash: bytes) -> None:
        server = PtyController(VirtualController(seed=3), str(link))
        server.start()
        servers.append(server)

    chip = SimChip(on_run=boot)
    monkeypatch.setattr("app.cmd_firmware.USB_BACKEND", FakeBackend(chip))
    yield chip, link
    for server in servers:
        server.stop()


def test_flash_then_identify_the_new_controller(bootloader, firmware_bin, tmp_path, capsys):
    chip, link = bootloader
    image = tmp_path / "polarctl.bin"
    image.write_bytes(firmware_bin)
    rc = main(["firmware", "flash", str(image), "--port", str(link), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert bytes(chip.flash[:len(firmware_bin)]) == firmware_bin
    assert out["flash"]["verified"] and out["flash"]["chip"]["part"] == "CH32V203C8T6"
    assert out["controller"]["firmware"] == VERSION and out["controller"]["protocol"] == 1


def test_text_output_names_the_chip_and_the_controller(bootloader, firmware_bin, tmp_path,
                                                       capsys):
    _, link = bootloader
    image = tmp_path / "polarctl.bin"
    image.write_bytes(firmware_bin)
    assert main(["firmware", "flash", str(image), "--port", str(link)]) == 0
    text = capsys.readouterr().out
    assert "CH32V203C8T6 (UID CD-AB-1A-35-E2-BD-C9-9E, bootloader 2.70)" in text
    assert "18 KB erased, programmed and verified" in text
    assert f"controller: firmware={VERSION} protocol=1" in text


def test_verify_only_writes_nothing(bootloader, firmware_bin, tmp_path, capsys):
    chip, _ = bootloader
    image = tmp_path / "polarctl.bin"
    image.write_bytes(firmware_bin)
    chip.flash[:len(firmware_bin)] = firmware_bin
    assert main(["firmware", "flash", str(image), "--verify-only"]) == 0
    assert "verified" in capsys.readouterr().out
    assert not {p.ERASE, p.PROGRAM, p.ISP_END} & set(chip.log)


def test_no_controller_after_flashing_is_incomplete(monkeypatch, firmware_bin, tmp_path, capsys):
    monkeypatch.setattr("app.cmd_firmware.USB_BACKEND", FakeBackend(SimChip()))
    image = tmp_path / "polarctl.bin"
    image.write_bytes(firmware_bin)
    rc = main(["firmware", "flash", str(image), "--port", str(tmp_path / "none"), "--wait", "0.3"])
    assert rc == 4
    assert "flashed, but no controller enumerated within 0.3 s" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("make", "rc", "says"),
    [
        (lambda d, b: (d / "x.elf", b"\x7fELF" + b[4:]), 2, "x.elf: is an ELF file"),
        (lambda d, b: (d / "e.bin", b""), 2, "e.bin: 0 bytes, too small"),
        (lambda d, b: (d, None), 2, "is a folder, not an image file"),
        (lambda d, b: (d / "missing.bin", None), 2, "missing.bin: no such image file"),
        (lambda d, b: (d / "huge.bin", b + bytes(2 << 20)), 2, "larger than any CH32V203"),
    ],
)
def test_bad_images_are_usage_errors_and_reach_no_chip(make, rc, says, firmware_bin, tmp_path,
                                                       monkeypatch, capsys):
    chip = SimChip()
    monkeypatch.setattr("app.cmd_firmware.USB_BACKEND", FakeBackend(chip))
    path, data = make(tmp_path, firmware_bin)
    if data is not None:
        path.write_bytes(data)
    assert main(["firmware", "flash", str(path)]) == rc
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert chip.log == []


def test_device_failures_exit_3(monkeypatch, firmware_bin, tmp_path, capsys):
    image = tmp_path / "polarctl.bin"
    image.write_bytes(firmware_bin)
    monkeypatch.setattr("app.cmd_firmware.USB_BACKEND", FakeBackend(SimChip(attached=False)))
    assert main(["firmware", "flash", str(image), "--wait", "0"]) == 3
    assert "no WCH bootloader found" in capsys.readouterr().err
    protected = SimChip(rdpr=0x00)
    monkeypatch.setattr("app.cmd_firmware.USB_BACKEND", FakeBackend(protected))
    assert main(["firmware", "flash", str(image)]) == 3
    assert "--unprotect" in capsys.readouterr().err and p.ERASE not in protected.log


class _CtrlCChip(SimChip):
    """The user presses Ctrl-C when the chip receives command ``at``."""

    at = p.PROGRAM

    def handle(self, frame: bytes) -> bytes | None:
        if frame[0] == self.at and self.log.count(self.at) >= 10:
            raise KeyboardInterrupt
        return super().handle(frame)


@pytest.mark.parametrize(("at", "says"), [
    (p.PROGRAM, "the chip's flash may be partly written; enter the bootloader again"),
    (p.IDENTIFY, "interrupted before anything was written"),
])
def test_ctrl_c_says_what_state_the_chip_is_in(at, says, monkeypatch, firmware_bin, tmp_path,
                                               capsys):
    chip = _CtrlCChip()
    chip.at = at
    if at == p.IDENTIFY:
        chip.log.extend([p.IDENTIFY] * 10)  # interrupt the very first IDENTIFY
    monkeypatch.setattr("app.cmd_firmware.USB_BACKEND", FakeBackend(chip))
    image = tmp_path / "polarctl.bin"
    image.write_bytes(firmware_bin)
    assert main(["firmware", "flash", str(image)]) == 130
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err
