"""The flasher against a simulated CH32V203 bootloader behind pyusb (tests/flash/fake_bootloader).

The simulated chip decrypts each chunk with the key it derives itself, so an image that reads back
from its flash byte for byte proves the key, the chunking and the addresses; every refusal is
checked to have sent no ERASE (nor anything else that changes the chip).
"""

from __future__ import annotations

import struct

import pytest

from drivers.errors import DeviceTimeout, DriverError, LinkLost
from drivers.wchisp import ChipRefused, ImageError, VerifyMismatch, flash_image
from drivers.wchisp import protocol as p
from tests.flash.fake_bootloader import ERASED, FakeBackend, SimChip

CHANGES = {p.ERASE, p.PROGRAM, p.WRITE_CONFIG}


def _flash(chip: SimChip, image: bytes, **kw: object):
    return flash_image(image, name="polarctl.bin", backend=FakeBackend(chip), **kw)  # type: ignore[arg-type]


def test_the_firmware_image_is_flashed_verified_and_run(firmware_bin: bytes):
    booted: list[bytes] = []
    chip = SimChip(on_run=booted.append)
    report = _flash(chip, firmware_bin)
    n = len(firmware_bin)
    assert report.verified and report.programmed and report.image_bytes == n
    assert bytes(chip.flash[:n]) == firmware_bin  # decrypted with the chip's own key
    sectors = p.erase_sectors(n + (-n % 8))
    assert report.erased_sectors == sectors == 18
    # past the image (its 8-byte padding aside) the erased sectors read erased
    pad_end = n + (-n % 8)
    assert bytes(chip.flash[n:pad_end]) == bytes(pad_end - n)
    assert bytes(chip.flash[pad_end:sectors * 1024]) == ERASED * ((sectors * 1024 - pad_end) // 2)
    assert chip.flash[sectors * 1024:] == b"\x5a" * (64 * 1024 - sectors * 1024)  # untouched
    chunks = -(-pad_end // p.CHUNK)
    assert chip.log == [p.IDENTIFY, p.READ_CONFIG, p.ISP_KEY, p.ERASE,
                        *[p.PROGRAM] * (chunks + 1), p.ISP_KEY, *[p.VERIFY] * chunks, p.ISP_END]
    assert booted == [bytes(chip.flash)] and not chip.attached  # reset into the firmware
    assert report.chip.part == "CH32V203C8T6" and report.chip.config.uid_text.startswith("CD-AB")


def test_the_second_vendor_id_is_found_too(firmware_bin: bytes):
    chip = SimChip()
    flash_image(firmware_bin, name="x", backend=FakeBackend(chip, vid=0x1A86))
    assert bytes(chip.flash[:len(firmware_bin)]) == firmware_bin


def test_progress_counts_every_byte_of_both_passes(firmware_bin: bytes):
    seen: list[tuple[str, int, int]] = []
    _flash(SimChip(), firmware_bin, progress=lambda *a: seen.append(a))
    total = len(p.pad(firmware_bin))
    assert seen[0] == ("erase", 0, total)  # said before ERASE goes out
    for phase in ("program", "verify"):
        done = [d for ph, d, t in seen if ph == phase and t == total]
        assert done == sorted(done) and done[-1] == total and done[0] == p.CHUNK


def _refused_before_erase(chip: SimChip, before: bytes) -> None:
    assert not CHANGES & set(chip.log) and bytes(chip.flash) == before


@pytest.mark.parametrize(
    ("chip_id", "device_type", "named"),
    [(0x80, 0x19, "chip id 0x80, device type 0x19"),  # a CH32V208 (same family byte)
     (0x70, 0x17, "chip id 0x70, device type 0x17"),  # a CH32V307
     (0x31, 0x11, "chip id 0x31, device type 0x11")],
)
def test_another_chip_is_refused_naming_the_id_read(firmware_bin, chip_id, device_type, named):
    chip = SimChip(chip_id=chip_id, device_type=device_type)
    before = bytes(chip.flash)
    with pytest.raises(ChipRefused, match=f"{named} is not a CH32V203"):
        _flash(chip, firmware_bin)
    _refused_before_erase(chip, before)


def test_an_image_larger_than_the_chips_flash_is_refused_before_erase(firmware_bin: bytes):
    chip = SimChip(chip_id=0x33, flash_bytes=32 * 1024)  # CH32V203C6T6: 32 KB
    before = bytes(chip.flash)
    big = firmware_bin + bytes(40 * 1024 - len(firmware_bin))
    with pytest.raises(ImageError, match="40960 bytes do not fit the chip's 32 KB flash"):
        _flash(chip, big)
    _refused_before_erase(chip, before)
    assert chip.log == [p.IDENTIFY, p.READ_CONFIG]


def test_an_elf_or_a_bad_vector_table_never_reaches_the_chip(firmware_bin: bytes):
    elf = b"\x7fELF" + firmware_bin[4:]
    bad = bytearray(firmware_bin)
    bad[4 * 13:4 * 14] = struct.pack("<I", 0x1FFF_8000)  # SysTick into the ROM bootloader
    for image, why in ((elf, "is an ELF"), (bytes(bad), "entry 12 = 0x1fff8000")):
        chip = SimChip()
        with pytest.raises(ImageError, match=why):
            _flash(chip, image)
        assert chip.log == []


def test_a_read_protected_chip_is_refused_without_unprotect(firmware_bin: bytes):
    chip = SimChip(rdpr=0x00)
    before = bytes(chip.flash)
    with pytest.raises(ChipRefused, match=r"read-protected .*--unprotect .* ERASES the whole"):
        _flash(chip, firmware_bin)
    _refused_before_erase(chip, before)
    with pytest.raises(ChipRefused, match="read-protected"):
        _flash(chip, firmware_bin, verify_only=True, unprotect=True)
    _refused_before_erase(chip, before)


def test_unprotect_erases_resets_and_flashes(firmware_bin: bytes):
    chip = SimChip(rdpr=0x00, boot0_high=True)  # BOOT0 held high: it comes back as bootloader
    report = _flash(chip, firmware_bin, unprotect=True)
    assert report.unprotected and report.verified
    assert not chip.read_protected
    assert chip.log[:5] == [p.IDENTIFY, p.READ_CONFIG, p.WRITE_CONFIG, p.ISP_END, p.IDENTIFY]
    assert bytes(chip.flash[:len(firmware_bin)]) == firmware_bin


def test_unprotect_says_so_when_the_bootloader_does_not_come_back(firmware_bin, monkeypatch):
    monkeypatch.setattr("drivers.wchisp.flasher.REENUMERATE_S", 0.2)
    chip = SimChip(rdpr=0x00, boot0_high=False)
    with pytest.raises(DriverError, match=r"read protection removed .* did not come back"):
        _flash(chip, firmware_bin, unprotect=True)
    assert not chip.read_protected and p.PROGRAM not in chip.log


def test_a_stuck_cell_fails_verify_at_its_chunk(firmware_bin: bytes):
    addr = 1000
    assert firmware_bin[addr] != 0x00
    chip = SimChip(stuck={addr: 0x00})
    with pytest.raises(VerifyMismatch, match=r"VERIFY failed at flash offset 0x03b8") as err:
        _flash(chip, firmware_bin)
    assert err.value.address == addr // p.CHUNK * p.CHUNK
    assert p.ISP_END not in chip.log  # a chip that failed verify is not reset into its flash


def test_a_link_dropped_mid_program_is_named(firmware_bin: bytes):
    chip = SimChip(drop_after_programs=100)
    with pytest.raises(LinkLost, match=r"link lost during PROGRAM at 0x15e0"):
        _flash(chip, firmware_bin)
    assert chip.log.count(p.PROGRAM) == 101 and p.VERIFY not in chip.log


def test_verify_only_compares_and_changes_nothing(firmware_bin: bytes):
    chip = SimChip()
    _flash(chip, firmware_bin)
    chip.attached, chip.log = True, []
    report = _flash(chip, firmware_bin, verify_only=True)
    assert report.verified and not report.programmed
    assert chip.log == [p.IDENTIFY, p.READ_CONFIG, p.ISP_KEY,
                        *[p.VERIFY] * -(-len(p.pad(firmware_bin)) // p.CHUNK)]
    other = bytearray(firmware_bin)
    other[5000] ^= 0xFF
    with pytest.raises(VerifyMismatch, match="0x1378"):  # 5000 // 56 * 56
        _flash(chip, bytes(other), verify_only=True)


class _OtherKeyChip(SimChip):
    def derived_key(self) -> bytes:  # a chip that mixes the seed in another way
        return bytes(8)


def test_a_key_checksum_mismatch_stops_before_erase(firmware_bin: bytes):
    chip = _OtherKeyChip()
    with pytest.raises(DriverError, match="ISP_KEY answered 00, the key's checksum is 0x99"):
        _flash(chip, firmware_bin)
    assert chip.log == [p.IDENTIFY, p.READ_CONFIG, p.ISP_KEY]


def test_no_bootloader_on_the_bus_says_how_to_enter_it(firmware_bin: bytes):
    chip = SimChip(attached=False)
    with pytest.raises(DriverError, match=r"no WCH bootloader found .*BOOT0 high, then reset"):
        _flash(chip, firmware_bin, wait_s=0.0)


class _SilentEraseChip(SimChip):
    def _erase(self, body: bytes) -> bytes | None:  # type: ignore[override]
        return None


def test_an_unanswered_erase_is_a_timeout(firmware_bin: bytes):
    with pytest.raises(DeviceTimeout, match="no answer to ERASE of 18 sectors within 5 s"):
        _flash(_SilentEraseChip(), firmware_bin)
