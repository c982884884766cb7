"""The ISP wire format: the worked example of ch32v203.md §6.4, frames, and the image checks."""

from __future__ import annotations

import struct

import pytest

from drivers.wchisp import protocol as p

# READ_CONFIG's payload from the real CH32V203C8T6 transcript (wchisp issue #103), with the two
# leading bytes both tools skip.
WORKED = bytes.fromhex("1f00" "a55a3fc000ff00ffffffffff" "00020700" "cdab1a35e2bdc99e")


def test_worked_example_of_the_key():
    cfg = p.parse_config(WORKED)
    assert not cfg.read_protected and cfg.rdpr == 0xA5
    assert cfg.btver_text == "2.70"
    assert cfg.uid == bytes([0xCD, 0xAB, 0x1A, 0x35, 0xE2, 0xBD, 0xC9, 0x9E])
    assert p.uid_ok(cfg.uid)  # 0xABCD + 0x351A + 0xBDE2 = 0x9EC9 mod 2^16
    key = p.xor_key(cfg.uid, 0x31)
    assert key == bytes([0xCD] * 7 + [0xFE])
    assert p.key_checksum(key) == 0x99


def test_uid_self_check_catches_one_flipped_bit():
    uid = bytearray(p.parse_config(WORKED).uid)
    uid[3] ^= 0x10
    assert not p.uid_ok(bytes(uid))


def test_unprotected_config_clears_rdpr_and_write_protection_only():
    protected = p.parse_config(WORKED[:2] + b"\x00\xff" + WORKED[4:])
    assert protected.read_protected
    new = protected.unprotected()
    assert new[:2] == b"\xa5\x5a" and new[2:8] == WORKED[4:10] and new[8:] == b"\xff" * 4
    frame = p.config_request(new)
    assert frame[:5] == bytes([p.WRITE_CONFIG, 14, 0, 0x07, 0]) and frame[5:] == new


def test_a_full_program_chunk_is_one_64_byte_packet_and_decrypts_back():
    key = p.xor_key(p.parse_config(WORKED).uid, 0x31)
    data = bytes(range(56))
    frame = p.chunk_request(p.PROGRAM, 0x38, data, key)
    assert len(frame) == p.MAX_FRAME
    cmd, n, addr = struct.unpack_from("<BHI", frame)
    assert (cmd, n, addr) == (p.PROGRAM, 61, 0x38)
    assert frame[8:16] == bytes(b ^ k for b, k in zip(data, [0xCD] * 7 + [0xFE], strict=False))
    assert p.xor(frame[8:], key) == data
    with pytest.raises(ValueError, match="57 bytes > 56"):
        p.chunk_request(p.PROGRAM, 0, bytes(57), key)


def test_responses_are_matched_to_their_request():
    assert p.response_payload(p.ISP_KEY, bytes([0xA3, 0, 1, 0, 0x99])) == b"\x99"
    with pytest.raises(p.FrameError, match="echoes command 0xa4"):
        p.response_payload(p.ISP_KEY, bytes([0xA4, 0, 1, 0, 0]))
    with pytest.raises(p.FrameError, match="says 2 payload bytes, carries 1"):
        p.response_payload(p.ISP_KEY, bytes([0xA3, 0, 2, 0, 0]))
    with pytest.raises(p.FrameError, match="shorter than its header"):
        p.response_payload(p.ISP_KEY, b"\xa3")


def test_erase_counts_sectors_as_wchisp_does():
    assert p.erase_sectors(100) == 8
    assert p.erase_sectors(17880) == 18
    assert p.erase_sectors(20480) == 21


def test_the_firmware_image_passes_and_broken_ones_are_refused(firmware_bin: bytes):
    p.check_image(firmware_bin, name="polarctl.bin", flash_bytes=64 * 1024)
    with pytest.raises(p.ImageError, match=r"x\.elf: is an ELF file"):
        p.check_image(b"\x7fELF" + firmware_bin[4:], name="x.elf")
    with pytest.raises(p.ImageError, match="do not fit the chip's 16 KB flash"):
        p.check_image(firmware_bin, name="x", flash_bytes=16 * 1024)
    bad = bytearray(firmware_bin)
    bad[4 * 4:4 * 5] = struct.pack("<I", 0x2000_1000)  # entry 3 (HardFault) into RAM
    with pytest.raises(p.ImageError, match=r"entry 3 = 0x20001000 does not point into"):
        p.check_image(bytes(bad), name="x")
    with pytest.raises(p.ImageError, match="does not start with a jump"):
        p.check_image(b"hello world\n" * 40, name="notes.txt")
    with pytest.raises(p.ImageError, match="too small"):
        p.check_image(firmware_bin[:100], name="x")
    far = bytearray(firmware_bin)
    far[:4] = struct.pack("<I", 0x0000006F | (0x7FE << 20))  # j +0x7FE past a short image
    with pytest.raises(p.ImageError, match="reset jump goes to 0x7fe, outside"):
        p.check_image(bytes(far[:1024]), name="x")
