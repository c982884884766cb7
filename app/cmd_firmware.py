"""``polarfuse firmware build`` and ``polarfuse firmware flash [IMAGE.bin]``.

build  cross-builds the controller firmware (``make -C firmware``: build/ch32/polarctl.bin).
flash  writes the .bin through the CH32V203's ROM bootloader over USB (``drivers.wchisp``),
       verifies it, resets the chip, then waits for the controller to enumerate and shows what
       ``polarizer identify`` says. Put the board in its bootloader first: BOOT0 high, reset.
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from app.common import EXIT_USAGE, emit, group, number_arg

log = logging.getLogger(__name__)

EXIT_INCOMPLETE = 4
MAX_IMAGE_BYTES = 1 << 20  # past any CH32V203's flash: refused before reading further
USB_BACKEND: Any = None  # pyusb's backend for the bootloader (None: libusb); a seam for tests
_seconds = number_arg(float, lo=0, hi=600)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    verbs = group(sub, "firmware", help="the controller's firmware: build it, flash it over USB",
                  common=common)
    p = verbs.add_parser("build", parents=[common], help="cross-build build/ch32/polarctl.bin",
                         description="Cross-build the controller firmware (make -C firmware).")
    p.set_defaults(func=cmd_build)
    p = verbs.add_parser(
        "flash", parents=[common], help="flash the firmware through the chip's USB bootloader",
        description="Flash IMAGE.bin through the CH32V203's ROM bootloader (4348:55E0 or "
        "1A86:55E0): put the board in it with BOOT0 high and a reset.")
    p.add_argument("image", nargs="?", default=None, metavar="IMAGE.bin",
                   help="the objcopy image (default: the firmware build's polarctl.bin)")
    p.add_argument("--verify-only", action="store_true",
                   help="only compare the chip's flash with the image; erase and write nothing")
    p.add_argument("--unprotect", action="store_true",
                   help="remove read protection if the chip has it: this ERASES its flash")
    p.add_argument("--wait", type=_seconds, default=10.0, metavar="S",
                   help="seconds to wait for the bootloader, and after flashing for the "
                   "controller, to enumerate (default 10)")
    p.add_argument("--port", default=None,
                   help="the controller's tty after flashing (default: find it by USB VID:PID)")
    p.set_defaults(func=cmd_flash)


def _firmware_dir() -> Path:
    from sim.core import FIRMWARE_DIR

    return FIRMWARE_DIR


def build_dir() -> Path:
    """Where the cross build goes: firmware/build, or the user's cache when that is read-only
    (an installed copy)."""
    fw = _firmware_dir()
    if os.access(fw, os.W_OK):
        return fw / "build"
    from sim.core import cache_dir

    return cache_dir() / "firmware-build"


def default_image() -> Path:
    return build_dir() / "ch32" / "polarctl.bin"


def cmd_build(args: argparse.Namespace) -> int:
    fw = _firmware_dir()
    cmd = ["make", "--no-print-directory", "-C", str(fw), f"B={build_dir()}", "all"]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True)
    except FileNotFoundError:
        print("polarfuse: error: make not found (apt-get install make)", file=sys.stderr)
        return EXIT_USAGE
    if out.returncode != 0:
        tail = (out.stderr or out.stdout).strip().splitlines()[-5:]
        print(f"polarfuse: error: {' '.join(cmd)} failed:", *tail, sep="\n", file=sys.stderr)
        return EXIT_USAGE
    image = default_image()
    size_line = next((ln for ln in out.stdout.splitlines() if "flash" in ln), "")
    emit(args, {"image": str(image), "bytes": image.stat().st_size, "size": size_line},
         text=f"{image}: {image.stat().st_size} bytes\n{size_line}")
    return 0


def _read_image(path: Path) -> bytes:
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, not an image file")
    if not path.exists():
        raise ValueError(f"{path}: no such image file")
    with open(path, "rb") as f:
        data = f.read(MAX_IMAGE_BYTES + 1)
    if len(data) > MAX_IMAGE_BYTES:
        raise ValueError(f"{path}: over {MAX_IMAGE_BYTES // 1024} KB, larger than any "
                         "CH32V203's flash")
    return data


class _Bar:
    """A one-line progress bar on stderr, drawn only when stderr is a terminal."""

    def __init__(self) -> None:
        self.on = sys.stderr.isatty()
        self.phase = ""
        self.started = False  # ERASE went out: the chip's flash is no longer what it was

    def __call__(self, phase: str, done: int, total: int) -> None:
        self.started = self.started or phase in ("erase", "program")
        if not self.on:
            return
        if phase != self.phase and self.phase:
            sys.stderr.write("\n")
        self.phase = phase
        filled = round(30 * done / max(total, 1))
        sys.stderr.write(f"\r{phase:<8} [{'#' * filled}{'.' * (30 - filled)}] "
                         f"{done / 1024:5.1f}/{total / 1024:.1f} KB")
        sys.stderr.flush()

    def close(self) -> None:
        if self.on and self.phase:
            sys.stderr.write("\n")
            self.phase = ""


def cmd_flash(args: argparse.Namespace) -> int:
    from drivers.wchisp import flash_image

    path = Path(args.image) if args.image else default_image()
    if args.image is None and not path.is_file():
        raise ValueError(f"no IMAGE.bin given and {path} is not built; run: polarfuse firmware "
                         "build")
    image = _read_image(path)
    bar = _Bar()
    try:
        report = flash_image(image, name=str(path), unprotect=args.unprotect,
                             verify_only=args.verify_only, backend=USB_BACKEND,
                             wait_s=args.wait, progress=bar)
    except KeyboardInterrupt:
        bar.close()
        if bar.started:
            print("polarfuse: interrupted: the chip's flash may be partly written; enter the "
                  "bootloader again (BOOT0 high, reset) and flash again", file=sys.stderr)
        else:
            print("polarfuse: interrupted before anything was written", file=sys.stderr)
        return 130
    finally:
        bar.close()
    chip = report.chip
    done = "verified" if args.verify_only else (
        f"{report.erased_sectors} KB erased, programmed and verified")
    text = (f"{chip.part} (UID {chip.config.uid_text}, bootloader {chip.config.btver_text}): "
            f"{path.name}, {report.image_bytes} bytes {done} in {report.elapsed_s:.2f} s")
    if report.unprotected:
        text += "\nread protection removed (the flash was erased first)"
    payload: dict[str, Any] = {"image": str(path), "flash": report.as_dict()}
    if args.verify_only:
        emit(args, payload, text=text)
        return 0
    try:
        ident = _wait_for_controller(args.port, args.wait)
    except KeyboardInterrupt:
        emit(args, payload, text=text)
        print("polarfuse: interrupted while waiting for the controller (the flash is written "
              "and verified)", file=sys.stderr)
        return 130
    payload["controller"] = ident
    if ident is None:
        emit(args, payload, text=text)
        print("polarfuse: flashed, but no controller enumerated within "
              f"{args.wait:g} s; set BOOT0 low and reset the board, then run polarfuse "
              "polarizer identify", file=sys.stderr)
        return EXIT_INCOMPLETE
    emit(args, payload, text=text + "\ncontroller: " + " ".join(
        f"{k}={v}" for k, v in ident.items()))
    return 0


def _wait_for_controller(port: str | None, wait_s: float) -> dict[str, object] | None:
    """``polarizer identify`` once the flashed controller enumerates; None if it never does."""
    from drivers.errors import DriverError
    from drivers.polarizer import Polarizer

    deadline = time.monotonic() + wait_s
    while True:
        try:
            with Polarizer.open(port) as pol:
                return pol.identify().as_dict()
        except DriverError as exc:
            if time.monotonic() >= deadline:
                log.info("no controller after flashing: %s", exc)
                return None
        time.sleep(0.2)

