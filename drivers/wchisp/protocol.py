"""The WCH USB ISP bootloader's wire format (``ch32v203.md`` §6): frames, the XOR key, the chip's
config block, and the checks an image must pass before anything on the chip is erased.

Pure bytes in, values out: no USB here (``drivers.wchisp.link`` moves the frames).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

# Commands (§6.3).
IDENTIFY = 0xA1
ISP_END = 0xA2
ISP_KEY = 0xA3
ERASE = 0xA4
PROGRAM = 0xA5
VERIFY = 0xA6
READ_CONFIG = 0xA7
WRITE_CONFIG = 0xA8
COMMAND_NAMES = {IDENTIFY: "IDENTIFY", ISP_END: "ISP_END", ISP_KEY: "ISP_KEY", ERASE: "ERASE",
                 PROGRAM: "PROGRAM", VERIFY: "VERIFY", READ_CONFIG: "READ_CONFIG",
                 WRITE_CONFIG: "WRITE_CONFIG"}

MAX_FRAME = 64  # one bulk packet
CHUNK = 56  # 7 × 8 bytes: each chunk starts on key[0]
IDENTIFY_MAGIC = b"MCU ISP & WCH.CN"
CONFIG_ALL = 0x1F  # RDPR/USER/DATA/WPR | BTVER | UID
CONFIG_BITS = 0x07
KEY_SEED = bytes(30)  # every open tool sends an all-zero seed
RDPR_UNPROTECTED = 0xA5
SECTOR = 1024  # ERASE counts 1 KB sectors
MIN_ERASE_SECTORS = 8
FLASH_BASE = 0x0800_0000  # code flash; aliased at 0 when BOOT0 = 0
VECTOR_ENTRIES = 63  # §2.2: entries 0–62 after the reset jump at address 0

CH32V20X_TYPE = 0x19
# chip_id → (part, code flash bytes) for the CH32V203 members of device type 0x19 (§6.3).
CH32V203_CHIPS: dict[int, tuple[str, int]] = {
    0x30: ("CH32V203C8U6", 64 * 1024), 0x31: ("CH32V203C8T6", 64 * 1024),
    0x32: ("CH32V203K8T6", 64 * 1024), 0x33: ("CH32V203C6T6", 32 * 1024),
    0x34: ("CH32V203RBT6", 128 * 1024), 0x35: ("CH32V203K6T6", 32 * 1024),
    0x36: ("CH32V203G6U6", 32 * 1024), 0x37: ("CH32V203F6P6", 32 * 1024),
    0x39: ("CH32V203F6P6", 32 * 1024), 0x3A: ("CH32V203F8P6", 64 * 1024),
    0x3B: ("CH32V203G8R6", 64 * 1024),
}


class FrameError(ValueError):
    """A response that is not the answer to the request: wrong command, length or size."""


class ImageError(ValueError):
    """An image that must not be flashed (an ELF, too big, no vector table into flash)."""


def request(cmd: int, payload: bytes = b"") -> bytes:
    """One request frame: ``cmd | len u16 LE | payload``, at most 64 bytes."""
    frame = struct.pack("<BH", cmd, len(payload)) + payload
    if len(frame) > MAX_FRAME:
        raise ValueError(f"{COMMAND_NAMES.get(cmd, hex(cmd))}: frame of {len(frame)} bytes > 64")
    return frame


def response_payload(cmd: int, frame: bytes) -> bytes:
    """The payload of the response ``frame`` to ``cmd``.

    Raises
    ------
    FrameError : it echoes another command, or its length field disagrees with its size.
    """
    name = COMMAND_NAMES.get(cmd, f"{cmd:#04x}")
    if len(frame) < 4:
        raise FrameError(f"{name}: response of {len(frame)} bytes, shorter than its header")
    if frame[0] != cmd:
        raise FrameError(f"{name}: response echoes command {frame[0]:#04x}")
    (n,) = struct.unpack_from("<H", frame, 2)
    if len(frame) != 4 + n:
        raise FrameError(f"{name}: response says {n} payload bytes, carries {len(frame) - 4}")
    return bytes(frame[4:])


def identify_request(device_id: int = 0, device_type: int = 0) -> bytes:
    """IDENTIFY: any ids work for detection; the magic string must be there."""
    return request(IDENTIFY, bytes([device_id, device_type]) + IDENTIFY_MAGIC)


def chunk_request(cmd: int, address: int, data: bytes, key: bytes) -> bytes:
    """PROGRAM or VERIFY of ``data`` (≤ 56 bytes) at flash offset ``address``, XOR-ed with key."""
    if len(data) > CHUNK:
        raise ValueError(f"chunk of {len(data)} bytes > {CHUNK}")
    body = xor(data, key)
    return request(cmd, struct.pack("<IB", address, len(data) & 0xFF) + body)


def xor(data: bytes, key: bytes) -> bytes:
    """``data[i] ^ key[i % 8]``: the chunk cipher both ways."""
    return bytes(b ^ key[i % 8] for i, b in enumerate(data))


def uid_ok(uid: bytes) -> bool:
    """The UID self-check: LE u16 words w0 + w1 + w2 ≡ w3 (mod 2¹⁶)."""
    w = struct.unpack("<4H", uid)
    return (w[0] + w[1] + w[2]) & 0xFFFF == w[3]


def xor_key(uid: bytes, chip_id: int) -> bytes:
    """The 8-byte key the chip derives from an all-zero seed (§6.4)."""
    if len(uid) != 8:
        raise ValueError(f"uid: {len(uid)} bytes, want 8")
    s = sum(uid) & 0xFF
    return bytes([s] * 7 + [(s + chip_id) & 0xFF])


def key_checksum(key: bytes) -> int:
    """What ISP_KEY answers: the 8-bit sum of the key."""
    return sum(key) & 0xFF


@dataclass(frozen=True)
class ChipConfig:
    """READ_CONFIG(0x1F): the 12 config bytes, the bootloader version and the UID."""

    config: bytes  # RDPR nRDPR USER nUSER | DATA0 nDATA0 DATA1 nDATA1 | WPR0..3
    btver: bytes  # 00 major minor patch
    uid: bytes

    @property
    def rdpr(self) -> int:
        return self.config[0]

    @property
    def read_protected(self) -> bool:
        return self.rdpr != RDPR_UNPROTECTED

    @property
    def btver_text(self) -> str:
        return f"{self.btver[1]}.{self.btver[2]}{self.btver[3]}"  # 00 02 07 00: "2.70"

    @property
    def uid_text(self) -> str:
        return "-".join(f"{b:02X}" for b in self.uid)

    def unprotected(self) -> bytes:
        """The 12 config bytes with RDPR cleared to A5/5A and every write protection off."""
        return bytes([RDPR_UNPROTECTED, 0x5A]) + self.config[2:8] + b"\xff" * 4


def parse_config(payload: bytes) -> ChipConfig:
    """READ_CONFIG(0x1F)'s 26-byte payload: 2 skipped, 12 config, 4 BTVER, 8 UID."""
    if len(payload) != 26:
        raise FrameError(f"READ_CONFIG: {len(payload)} payload bytes, want 26")
    return ChipConfig(config=payload[2:14], btver=payload[14:18], uid=payload[18:26])


def config_request(cfg: bytes) -> bytes:
    """WRITE_CONFIG of the 12 config bytes (RDPR/USER/DATA/WPR)."""
    if len(cfg) != 12:
        raise ValueError(f"config: {len(cfg)} bytes, want 12")
    return request(WRITE_CONFIG, bytes([CONFIG_BITS, 0]) + cfg)


def erase_sectors(image_size: int) -> int:
    """ERASE's count of 1 KB sectors for an image (§6.5: at least 8)."""
    return max(MIN_ERASE_SECTORS, image_size // SECTOR + 1)


def pad(image: bytes) -> bytes:
    """The image padded with 0x00 to whole 8-byte key periods."""
    return image + bytes(-len(image) % 8)


def check_image(image: bytes, *, name: str, flash_bytes: int | None = None) -> None:
    """Refuse an image that must not be flashed; ``flash_bytes`` (the chip's) when known.

    A flash image starts at address 0 with a jump to its reset code (JAL x0), followed by the
    vector table of absolute handler addresses (§2.2); every non-zero entry, and the jump's
    target, must lie in the image (at 0 or at its alias 0x0800_0000).

    Raises
    ------
    ImageError : naming ``name`` and what is wrong.
    """
    if image[:4] == b"\x7fELF":
        raise ImageError(f"{name}: is an ELF file; flash the objcopy .bin (make -C firmware "
                         "builds build/ch32/polarctl.bin)")
    head = 4 * (1 + VECTOR_ENTRIES)
    if len(image) < head:
        raise ImageError(f"{name}: {len(image)} bytes, too small to hold the reset jump and the "
                         f"{VECTOR_ENTRIES}-entry vector table ({head} bytes)")
    if flash_bytes is not None and len(image) > flash_bytes:
        raise ImageError(f"{name}: {len(image)} bytes do not fit the chip's "
                         f"{flash_bytes // 1024} KB flash")
    words = struct.unpack_from(f"<{1 + VECTOR_ENTRIES}I", image)
    jump = words[0]
    if jump & 0xFFF != 0x06F:  # JAL with rd = x0
        raise ImageError(f"{name}: does not start with a jump to its reset code "
                         f"(word 0 = {jump:#010x}); not a flash image for address 0")
    target = _jal_offset(jump)

    def inside(addr: int) -> bool:
        offset = addr - FLASH_BASE if addr >= FLASH_BASE else addr
        return 0 <= offset < len(image)

    if not inside(target):
        raise ImageError(f"{name}: the reset jump goes to {target:#x}, outside the image")
    handlers = [(i, a) for i, a in enumerate(words[1:]) if a]
    if not handlers:
        raise ImageError(f"{name}: the vector table is empty")
    for i, addr in handlers:
        if not inside(addr):
            raise ImageError(f"{name}: vector table entry {i} = {addr:#010x} does not point into "
                             f"the flash image (0..{len(image):#x} or {FLASH_BASE:#x}+)")


def _jal_offset(insn: int) -> int:
    """The signed byte offset of a JAL instruction (its 20-bit J immediate)."""
    imm = (((insn >> 31) & 1) << 20 | ((insn >> 12) & 0xFF) << 12
           | ((insn >> 20) & 1) << 11 | ((insn >> 21) & 0x3FF) << 1)
    return imm - (1 << 21) if imm & (1 << 20) else imm
