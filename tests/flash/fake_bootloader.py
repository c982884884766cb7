"""A simulated CH32V203 ROM bootloader behind a pyusb backend (``usb.backend.IBackend``).

The flasher's own pyusb code runs unchanged: ``usb.core.find`` enumerates the simulated device,
reads its descriptors, sets its configuration and claims its interface, and every request goes
out as a bulk OUT transfer and comes back as a bulk IN one. Behind the transfers, ``SimChip``
plays the chip side of ``ch32v203.md`` §6: IDENTIFY, READ_CONFIG, the XOR key it derives from
its UID, ERASE of 1 KB sectors, PROGRAM (decrypting with that key, and only onto erased flash),
VERIFY, WRITE_CONFIG (removing read protection erases the flash) and ISP_END (a reset: the link
drops and the device re-enumerates, as the bootloader again if BOOT0 is high, else it runs its
flash). Faults to inject: a stuck flash cell (VERIFY mismatch), a read-protected chip, and the
link dropped after N PROGRAM chunks.
"""

from __future__ import annotations

import array
import errno
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace

import usb.backend
import usb.core

from drivers.wchisp import protocol as p

ERASED = b"\x39\xe3"  # an erased CH32V203 half-word reads 0xE339 (firmware/README.md)
UID = bytes.fromhex("cdab1a35e2bdc99e")  # the worked example of §6.4
CONFIG = bytes.fromhex("a55a3fc000ff00ffffffffff")
BTVER = bytes.fromhex("00020700")
OK, FAIL = 0x00, 0xFE


@dataclass
class SimChip:
    """The chip side of the ISP protocol; ``handle(frame)`` answers one request frame."""

    chip_id: int = 0x31
    device_type: int = p.CH32V20X_TYPE
    flash_bytes: int = 64 * 1024
    uid: bytes = UID
    rdpr: int = p.RDPR_UNPROTECTED
    boot0_high: bool = False  # on ISP_END: re-enter the bootloader (True) or run the flash
    stuck: dict[int, int] = field(default_factory=dict)  # flash offset → value it always reads
    drop_after_programs: int | None = None  # the link drops after this many PROGRAM frames
    on_run: Callable[[bytes], None] | None = None  # called with the flash when it boots it
    flash: bytearray = field(init=False)
    attached: bool = field(default=True)
    log: list[int] = field(default_factory=list)  # the commands received, in order
    _key: bytes | None = field(default=None, init=False)
    _erased: set[int] = field(default_factory=set, init=False)  # 1 KB sectors erased since reset
    _programs: int = field(default=0, init=False)
    _config: bytearray = field(init=False)

    def __post_init__(self) -> None:
        self.flash = bytearray(b"\x5a" * self.flash_bytes)  # whatever was there before
        self._config = bytearray(CONFIG)
        self._config[0] = self.rdpr
        self._config[1] = self.rdpr ^ 0xFF

    @property
    def read_protected(self) -> bool:
        return self._config[0] != p.RDPR_UNPROTECTED

    def derived_key(self) -> bytes:
        return p.xor_key(self.uid, self.chip_id)

    def handle(self, frame: bytes) -> bytes | None:
        cmd, n = struct.unpack_from("<BH", frame)
        body = frame[3:]
        if len(body) != n or len(frame) > p.MAX_FRAME:
            return self._answer(cmd, bytes([FAIL]))
        self.log.append(cmd)
        handler = {
            p.IDENTIFY: self._identify, p.READ_CONFIG: self._read_config,
            p.ISP_KEY: self._isp_key, p.ERASE: self._erase, p.PROGRAM: self._program,
            p.VERIFY: self._verify, p.WRITE_CONFIG: self._write_config, p.ISP_END: self._end,
        }.get(cmd)
        if handler is None:
            return self._answer(cmd, bytes([FAIL]))
        return handler(body)

    @staticmethod
    def _answer(cmd: int, payload: bytes) -> bytes:
        return struct.pack("<BBH", cmd, 0, len(payload)) + payload

    def _identify(self, body: bytes) -> bytes:
        if body[2:] != p.IDENTIFY_MAGIC:
            return self._answer(p.IDENTIFY, bytes([0xF1, 0x00]))
        return self._answer(p.IDENTIFY, bytes([self.chip_id, self.device_type]))

    def _read_config(self, body: bytes) -> bytes:
        return self._answer(p.READ_CONFIG, b"\x1f\x00" + bytes(self._config) + BTVER + self.uid)

    def _isp_key(self, body: bytes) -> bytes:
        if len(body) != 30:
            return self._answer(p.ISP_KEY, bytes([FAIL]))
        self._key = self.derived_key()
        return self._answer(p.ISP_KEY, bytes([p.key_checksum(self._key)]))

    def _erase(self, body: bytes) -> bytes:
        (count,) = struct.unpack("<I", body)
        if self.read_protected or count < p.MIN_ERASE_SECTORS:
            return self._answer(p.ERASE, bytes([FAIL]))
        for s in range(min(count, self.flash_bytes // p.SECTOR)):
            self.flash[s * p.SECTOR:(s + 1) * p.SECTOR] = ERASED * (p.SECTOR // 2)
            self._erased.add(s)
        return self._answer(p.ERASE, bytes([OK]))

    def _chunk(self, body: bytes) -> tuple[int, bytes] | None:
        if self._key is None or self.read_protected or len(body) < 5:
            return None
        (addr,) = struct.unpack_from("<I", body)
        data = p.xor(body[5:], self._key)
        if addr + len(data) > self.flash_bytes:
            return None
        return addr, data

    def _program(self, body: bytes) -> bytes:
        self._programs += 1
        if self.drop_after_programs is not None and self._programs > self.drop_after_programs:
            self.attached = False
            return b""  # never answered: the link is gone
        chunk = self._chunk(body)
        if chunk is None:
            return self._answer(p.PROGRAM, bytes([FAIL]))
        addr, data = chunk
        sectors = {a // p.SECTOR for a in range(addr, addr + len(data))}
        if not sectors <= self._erased:
            return self._answer(p.PROGRAM, bytes([FAIL]))  # flash is written only once erased
        for i, b in enumerate(data):
            self.flash[addr + i] = self.stuck.get(addr + i, b)
        return self._answer(p.PROGRAM, bytes([OK]))

    def _verify(self, body: bytes) -> bytes:
        chunk = self._chunk(body)
        if chunk is None:
            return self._answer(p.VERIFY, bytes([FAIL]))
        addr, data = chunk
        same = bytes(self.flash[addr:addr + len(data)]) == data
        return self._answer(p.VERIFY, bytes([OK if same else 0xF5]))

    def _write_config(self, body: bytes) -> bytes:
        if len(body) != 14 or body[0] != p.CONFIG_BITS:
            return self._answer(p.WRITE_CONFIG, bytes([FAIL]))
        new = body[2:]
        if self.read_protected and new[0] == p.RDPR_UNPROTECTED:
            self.flash[:] = ERASED * (self.flash_bytes // 2)  # unprotecting erases everything
        self._config[:] = new
        return self._answer(p.WRITE_CONFIG, bytes([OK]))

    def _end(self, body: bytes) -> bytes:
        self.reset()
        return b""  # it resets before answering

    def reset(self) -> None:
        """The chip resets: the bootloader's state is gone and the device leaves the bus."""
        self._key = None
        self._erased.clear()
        self._programs = 0
        self.drop_after_programs = None
        self.attached = self.boot0_high
        if not self.boot0_high and self.on_run is not None:
            self.on_run(bytes(self.flash))


class FakeBackend(usb.backend.IBackend):
    """pyusb's backend interface with ``SimChip`` as the one device on the bus."""

    def __init__(self, chip: SimChip, *, vid: int = 0x4348) -> None:
        self.chip = chip
        self.vid = vid
        self.address = 5
        self._pending = b""
        self._generation = 0  # bumped at each re-enumeration: old handles are stale
        self._attached_seen = chip.attached

    def _refresh(self) -> None:
        if self.chip.attached and not self._attached_seen:
            self._generation += 1
            self.address += 1
        self._attached_seen = self.chip.attached

    def enumerate_devices(self):
        self._refresh()
        if self.chip.attached:
            yield ("sim", self._generation)

    def get_device_descriptor(self, dev):
        return SimpleNamespace(
            bLength=18, bDescriptorType=1, bcdUSB=0x0110, bDeviceClass=0xFF, bDeviceSubClass=0x80,
            bDeviceProtocol=0x55, bMaxPacketSize0=64, idVendor=self.vid, idProduct=0x55E0,
            bcdDevice=0x0270, iManufacturer=0, iProduct=0, iSerialNumber=0,
            bNumConfigurations=1, address=self.address, bus=1, port_number=2,
            port_numbers=(2,), speed=usb.util.SPEED_FULL)

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError(config)
        return SimpleNamespace(bLength=9, bDescriptorType=2, wTotalLength=32, bNumInterfaces=1,
                               bConfigurationValue=1, iConfiguration=0, bmAttributes=0x80,
                               bMaxPower=50, extra_descriptors=[])

    def get_interface_descriptor(self, dev, intf, alt, config):
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError((intf, alt, config))
        return SimpleNamespace(bLength=9, bDescriptorType=4, bInterfaceNumber=0,
                               bAlternateSetting=0, bNumEndpoints=2, bInterfaceClass=0xFF,
                               bInterfaceSubClass=0x80, bInterfaceProtocol=0x55, iInterface=0,
                               extra_descriptors=[])

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        if ep > 1 or (intf, alt, config) != (0, 0, 0):
            raise IndexError(ep)
        return SimpleNamespace(bLength=7, bDescriptorType=5, bEndpointAddress=(0x02, 0x82)[ep],
                               bmAttributes=0x02, wMaxPacketSize=64, bInterval=0, bRefresh=0,
                               bSynchAddress=0, extra_descriptors=[])

    def open_device(self, dev):
        self._check(dev)
        return dev

    def close_device(self, dev_handle) -> None:
        pass

    def set_configuration(self, dev_handle, config_value) -> None:
        self._check(dev_handle)

    def get_configuration(self, dev_handle) -> int:
        return 1

    def claim_interface(self, dev_handle, intf) -> None:
        self._check(dev_handle)

    def release_interface(self, dev_handle, intf) -> None:
        pass

    def _check(self, handle) -> None:
        self._refresh()
        if not self.chip.attached or handle[1] != self._generation:
            raise usb.core.USBError("No such device (it may have been disconnected)", -4,
                                    errno.ENODEV)

    def bulk_write(self, dev_handle, ep, intf, data, timeout) -> int:
        self._check(dev_handle)
        if ep != 0x02:
            raise usb.core.USBError("Pipe error", -9, errno.EPIPE)
        answer = self.chip.handle(bytes(data))
        self._pending = answer or b""
        return len(data)

    def bulk_read(self, dev_handle, ep, intf, buff: array.array, timeout) -> int:
        self._check(dev_handle)
        if not self._pending:
            raise usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)
        n = len(self._pending)
        buff[:n] = array.array("B", self._pending)
        self._pending = b""
        return n
