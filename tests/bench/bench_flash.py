"""The flasher on the simulated bootloader: time to flash (erase, program, verify, reset) a 20 KB
image over pyusb's transfer path, per KB. The simulated link answers at once, so this is the
host side's cost (framing, XOR, pyusb) — a real chip adds its own flash and USB frame times."""

from __future__ import annotations

from drivers.wchisp import flash_image
from tests.bench.run import Case, Measurement, time_ms
from tests.flash.conftest import build_image
from tests.flash.fake_bootloader import FakeBackend, SimChip

IMAGE_KB = 20


def _flash_per_kb() -> Measurement:
    firmware = build_image()
    image = firmware + bytes(IMAGE_KB * 1024 - len(firmware))  # the firmware, padded to 20 KB

    def once() -> None:
        flash_image(image, name="bench.bin", backend=FakeBackend(SimChip()))

    ms = time_ms(once, repeat=15, warmup=2)
    return Measurement(ms / IMAGE_KB, "ms/KB", f"1 core, {IMAGE_KB} KB image, simulated link")


def cases() -> list[Case]:
    return [Case("wchisp flash 20 KB (erase+program+verify)", _flash_per_kb)]
