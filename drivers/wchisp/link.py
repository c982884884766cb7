"""The USB side of the WCH ISP bootloader (``ch32v203.md`` §6.1), over pyusb.

One request frame out on bulk 0x02, one response in on bulk 0x82. pyusb's errors become the
drivers' own: a timeout is ``DeviceTimeout``, anything else (unplug, reset) ``LinkLost``, each
naming the bootloader and the command. The pyusb backend is a parameter so a simulated chip can
stand behind the same code.
"""

from __future__ import annotations

import errno
import logging
import time
from typing import Any

from drivers.errors import DeviceTimeout, DriverError, LinkLost
from drivers.wchisp.protocol import COMMAND_NAMES, MAX_FRAME, response_payload

log = logging.getLogger(__name__)

BOOTLOADER_IDS = ((0x4348, 0x55E0), (0x1A86, 0x55E0))
EP_OUT = 0x02
EP_IN = 0x82
TIMEOUT_S = 1.0


def _usb() -> Any:
    try:
        import usb.core
    except ImportError as exc:  # pragma: no cover - pyusb is a dependency
        raise DriverError("pyusb is not installed (pip install pyusb)") from exc
    return usb


def find_bootloaders(*, backend: Any = None) -> list[Any]:
    """Every WCH bootloader on the bus (4348:55E0 or 1A86:55E0), as pyusb devices."""
    usb = _usb()
    found: list[Any] = []
    try:
        for vid, pid in BOOTLOADER_IDS:
            found += list(usb.core.find(find_all=True, idVendor=vid, idProduct=pid,
                                        backend=backend))
    except usb.core.NoBackendError as exc:
        raise DriverError("no libusb backend for pyusb (apt-get install libusb-1.0-0)") from exc
    return found


class IspLink:
    """An opened bootloader: ``transact(cmd, frame)`` sends one request and returns the payload."""

    def __init__(self, dev: Any) -> None:
        self._dev = dev
        self.name = f"bootloader {dev.idVendor:04X}:{dev.idProduct:04X}"
        usb = _usb()
        try:
            dev.set_configuration(1)
            usb.util.claim_interface(dev, 0)
        except usb.core.USBError as exc:
            hint = " (a udev rule for 4348:55e0, or root)" if exc.errno == errno.EACCES else ""
            raise LinkLost(f"{self.name}: cannot open: {exc}{hint}") from exc

    @classmethod
    def open(cls, *, backend: Any = None, wait_s: float = 0.0) -> IspLink:
        """Open the one bootloader on the bus, waiting up to ``wait_s`` for it to enumerate.

        Raises ``DriverError`` when none (naming the USB ids and how to enter it) or several.
        """
        deadline = time.monotonic() + wait_s
        while True:
            devs = find_bootloaders(backend=backend)
            if devs or time.monotonic() >= deadline:
                break
            time.sleep(0.1)
        if not devs:
            ids = " or ".join(f"{v:04X}:{p:04X}" for v, p in BOOTLOADER_IDS)
            raise DriverError(f"no WCH bootloader found (USB {ids}); put the board in its "
                              "bootloader: BOOT0 high, then reset")
        if len(devs) > 1:
            raise DriverError(f"{len(devs)} WCH bootloaders on the bus; leave one connected")
        return cls(devs[0])

    def transact(self, cmd: int, frame: bytes, *, timeout_s: float = TIMEOUT_S,
                 what: str = "") -> bytes:
        """Send ``frame`` (a request for ``cmd``) and return its response's payload."""
        usb = _usb()
        label = COMMAND_NAMES.get(cmd, f"{cmd:#04x}") + (f" {what}" if what else "")
        ms = max(1, round(timeout_s * 1000))
        try:
            self._dev.write(EP_OUT, frame, ms)
            answer = bytes(self._dev.read(EP_IN, MAX_FRAME, ms))
        except usb.core.USBTimeoutError as exc:
            raise DeviceTimeout(f"{self.name}: no answer to {label} within {timeout_s:g} s") \
                from exc
        except usb.core.USBError as exc:
            raise LinkLost(f"{self.name}: link lost during {label}: {exc}") from exc
        try:
            return response_payload(cmd, answer)
        except ValueError as exc:
            raise DriverError(f"{self.name}: {exc}") from exc

    def send_only(self, frame: bytes) -> None:
        """Send a request whose answer may never come (ISP_END resets the chip)."""
        usb = _usb()
        try:
            self._dev.write(EP_OUT, frame, round(TIMEOUT_S * 1000))
            self._dev.read(EP_IN, MAX_FRAME, round(TIMEOUT_S * 1000))
        except usb.core.USBError:
            log.debug("%s: no answer to ISP_END (it resets)", self.name)

    def close(self) -> None:
        usb = _usb()
        try:
            usb.util.dispose_resources(self._dev)
        except usb.core.USBError:
            log.debug("%s: gone before it was closed", self.name)
