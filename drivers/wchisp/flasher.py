"""Flashing a CH32V203 through its ROM bootloader, in wchisp's order (``ch32v203.md`` §6.5).

identify → read config → (unprotect) → key → erase → program in 56-byte chunks → key → verify →
reset. Every check on the image runs before the first ERASE: an ELF, an image larger than the
chip's flash, or one whose vector table does not point into flash never erases anything.
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drivers.errors import DriverError
from drivers.wchisp import protocol as p
from drivers.wchisp.link import IspLink

log = logging.getLogger(__name__)

ERASE_TIMEOUT_S = 5.0
REENUMERATE_S = 5.0  # the bootloader comes back this soon after its reset (BOOT0 still high)

# progress(phase, done_bytes, total_bytes); phase is "erase" (once, before ERASE is sent),
# "program" or "verify"
Progress = Callable[[str, int, int], None]


class ChipRefused(DriverError):
    """The chip on the bootloader is not one this flasher writes, or its state forbids it."""


class VerifyMismatch(DriverError):
    """The chip's VERIFY found flash that differs from the image."""

    def __init__(self, address: int, *, where: str) -> None:
        self.address = address
        super().__init__(f"{where}: VERIFY failed at flash offset {address:#06x} "
                         f"({p.FLASH_BASE + address:#010x}): the flash differs from the image")


@dataclass(frozen=True)
class Chip:
    """Who answered IDENTIFY and READ_CONFIG."""

    chip_id: int
    device_type: int
    part: str
    flash_bytes: int
    config: p.ChipConfig

    def as_dict(self) -> dict[str, object]:
        return {"part": self.part, "chip_id": f"{self.chip_id:#04x}",
                "device_type": f"{self.device_type:#04x}", "flash_kb": self.flash_bytes // 1024,
                "bootloader": self.config.btver_text, "uid": self.config.uid_text,
                "read_protected": self.config.read_protected}


@dataclass(frozen=True)
class FlashReport:
    """What one flash (or verify-only) run did."""

    chip: Chip
    image_bytes: int
    erased_sectors: int
    programmed: bool
    verified: bool
    unprotected: bool
    elapsed_s: float

    def as_dict(self) -> dict[str, object]:
        return {"chip": self.chip.as_dict(), "image_bytes": self.image_bytes,
                "erased_sectors": self.erased_sectors, "programmed": self.programmed,
                "verified": self.verified, "unprotected": self.unprotected,
                "elapsed_s": round(self.elapsed_s, 3)}


class Flasher:
    """The bootloader's verbs over one ``IspLink``; ``backend`` is pyusb's (None: libusb)."""

    def __init__(self, *, backend: Any = None, wait_s: float = 0.0) -> None:
        self._backend = backend
        self._link = IspLink.open(backend=backend, wait_s=wait_s)
        self._key: bytes | None = None

    def close(self) -> None:
        self._link.close()

    def __enter__(self) -> Flasher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def identify(self) -> Chip:
        """IDENTIFY and READ_CONFIG; refuses anything but the CH32V203 family."""
        ans = self._link.transact(p.IDENTIFY, p.identify_request())
        if len(ans) != 2:
            raise DriverError(f"{self._link.name}: IDENTIFY answered {len(ans)} bytes, want 2")
        chip_id, device_type = ans
        known = p.CH32V203_CHIPS.get(chip_id) if device_type == p.CH32V20X_TYPE else None
        if known is None:
            raise ChipRefused(
                f"{self._link.name}: chip id {chip_id:#04x}, device type {device_type:#04x} is "
                f"not a CH32V203 (device type {p.CH32V20X_TYPE:#04x}, chip ids "
                f"{min(p.CH32V203_CHIPS):#04x}..{max(p.CH32V203_CHIPS):#04x}); not flashing it")
        cfg = p.parse_config(self._link.transact(
            p.READ_CONFIG, p.request(p.READ_CONFIG, bytes([p.CONFIG_ALL, 0]))))
        if not p.uid_ok(cfg.uid):
            log.warning("%s: UID %s fails its self-check", self._link.name, cfg.uid_text)
        return Chip(chip_id, device_type, known[0], known[1], cfg)

    def unprotect(self, chip: Chip) -> Chip:
        """Clear read protection (this erases the whole flash), reset, and open the bootloader
        again once it has come back."""
        log.warning("%s: removing read protection erases the flash", self._link.name)
        self._result(p.WRITE_CONFIG, p.config_request(chip.config.unprotected()))
        self.reset()
        self._link.close()
        try:
            self._link = IspLink.open(backend=self._backend, wait_s=REENUMERATE_S)
        except DriverError as exc:
            raise DriverError(f"read protection removed and the chip reset, but its bootloader "
                              f"did not come back ({exc}); enter it again and flash again") \
                from exc
        chip = self.identify()
        if chip.config.read_protected:
            raise ChipRefused(f"{self._link.name}: still read-protected (RDPR "
                              f"{chip.config.rdpr:#04x}) after WRITE_CONFIG")
        return chip

    def key(self, chip: Chip) -> None:
        """ISP_KEY with the zero seed, checking the chip derived the same key."""
        key = p.xor_key(chip.config.uid, chip.chip_id)
        ans = self._link.transact(p.ISP_KEY, p.request(p.ISP_KEY, p.KEY_SEED))
        if len(ans) != 1 or ans[0] != p.key_checksum(key):
            got = ans.hex() or "nothing"
            raise DriverError(f"{self._link.name}: ISP_KEY answered {got}, the key's checksum "
                              f"is {p.key_checksum(key):#04x}: the chip derived another key")
        self._key = key

    def erase(self, image_bytes: int) -> int:
        """ERASE enough 1 KB sectors for the image; returns how many."""
        n = p.erase_sectors(image_bytes)
        self._result(p.ERASE, p.request(p.ERASE, struct.pack("<I", n)), timeout_s=ERASE_TIMEOUT_S,
                     what=f"of {n} sectors")
        return n

    def program(self, image: bytes, progress: Progress | None = None) -> None:
        """PROGRAM the (padded) image in 56-byte chunks, then the empty end-of-image chunk."""
        self._chunks(p.PROGRAM, image, progress)
        end = len(image)
        self._result(p.PROGRAM, p.chunk_request(p.PROGRAM, end, b"", self._need_key()),
                     what=f"end marker at {end:#06x}")

    def verify(self, image: bytes, progress: Progress | None = None) -> None:
        """VERIFY the image chunk by chunk; raises ``VerifyMismatch`` at the first difference."""
        self._chunks(p.VERIFY, image, progress)

    def reset(self) -> None:
        """ISP_END(1): the chip resets (and runs its flash unless BOOT0 is still high)."""
        self._link.send_only(p.request(p.ISP_END, b"\x01"))

    def _chunks(self, cmd: int, image: bytes, progress: Progress | None) -> None:
        key = self._need_key()
        phase = p.COMMAND_NAMES[cmd].lower()
        for addr in range(0, len(image), p.CHUNK):
            data = image[addr:addr + p.CHUNK]
            try:
                self._result(cmd, p.chunk_request(cmd, addr, data, key), what=f"at {addr:#06x}")
            except _Rejected as exc:
                if cmd == p.VERIFY:
                    raise VerifyMismatch(addr, where=self._link.name) from exc
                raise
            if progress is not None:
                progress(phase, addr + len(data), len(image))

    def _need_key(self) -> bytes:
        if self._key is None:
            raise DriverError(f"{self._link.name}: PROGRAM/VERIFY before ISP_KEY")
        return self._key

    def _result(self, cmd: int, frame: bytes, *, timeout_s: float = 1.0, what: str = "") -> None:
        ans = self._link.transact(cmd, frame, timeout_s=timeout_s, what=what)
        if not ans or ans[0] != 0:
            code = f"{ans[0]:#04x}" if ans else "nothing"
            raise _Rejected(f"{self._link.name}: {p.COMMAND_NAMES[cmd]} {what} refused "
                            f"(result {code})".replace("  ", " "))


class _Rejected(DriverError):
    """A command the chip answered with a non-zero result byte."""


def flash_image(
    image: bytes,
    *,
    name: str,
    unprotect: bool = False,
    verify_only: bool = False,
    backend: Any = None,
    wait_s: float = 0.0,
    progress: Progress | None = None,
) -> FlashReport:
    """Check, erase, program, verify and reset; or with ``verify_only`` only verify.

    Parameters
    ----------
    image : the objcopy ``.bin`` (flash offset 0 first).
    name : the image's file name, for messages.
    unprotect : remove read protection when the chip has it (this erases the flash); without it
        a protected chip is refused before anything changes.
    wait_s : how long to wait for the bootloader to enumerate.

    Raises
    ------
    ImageError : the image must not be flashed (before anything is erased).
    ChipRefused : not a CH32V203, or read-protected without ``unprotect``.
    VerifyMismatch, DeviceTimeout, LinkLost, DriverError : the chip or its link failed.
    """
    t0 = time.monotonic()
    p.check_image(image, name=name)
    with Flasher(backend=backend, wait_s=wait_s) as fl:
        chip = fl.identify()
        p.check_image(image, name=name, flash_bytes=chip.flash_bytes)
        was_protected = chip.config.read_protected
        if was_protected:
            if verify_only or not unprotect:
                raise ChipRefused(
                    f"{chip.part} (UID {chip.config.uid_text}) is read-protected (RDPR "
                    f"{chip.config.rdpr:#04x}); --unprotect removes the protection and with it "
                    "ERASES the whole flash")
            chip = fl.unprotect(chip)
        padded = p.pad(image)
        sectors = 0
        if not verify_only:
            fl.key(chip)
            if progress is not None:
                progress("erase", 0, len(padded))
            sectors = fl.erase(len(padded))
            fl.program(padded, progress)
        fl.key(chip)
        fl.verify(padded, progress)
        if not verify_only:
            fl.reset()
    return FlashReport(chip=chip, image_bytes=len(image), erased_sectors=sectors,
                       programmed=not verify_only, verified=True,
                       unprotected=was_protected, elapsed_s=time.monotonic() - t0)
