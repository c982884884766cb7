"""The firmware core's host build, loaded through ctypes (``firmware/host/pf_host.h``).

The core keeps its state in C globals, so one loaded library is one MCU. Each ``FirmwareCore``
loads its own private copy of ``libpolarcore.so``: two simulated controllers in one process (a
test's, a bench's) never share a motion planner. The library is built on demand with
``make -C firmware host`` when it is missing or older than any firmware source.
"""

from __future__ import annotations

import ctypes
import fcntl
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

FIRMWARE_DIR = Path(__file__).resolve().parent.parent / "firmware"
LIBRARY = FIRMWARE_DIR / "build" / "host" / "libpolarcore.so"
_SOURCE_SUFFIXES = {".c", ".h", ".S", ".ld", ".mk", ".csv"}
_DRAIN_CAP = 4096


def _newest_source_mtime(root: Path) -> float:
    newest = 0.0
    for path in root.rglob("*"):
        if "build" in path.relative_to(root).parts:
            continue
        if path.suffix in _SOURCE_SUFFIXES or path.name == "Makefile":
            newest = max(newest, path.stat().st_mtime)
    return newest


def build_core(*, firmware_dir: Path = FIRMWARE_DIR) -> Path:
    """Path to an up-to-date host build of the core, running ``make -C firmware host`` if needed.

    Raises
    ------
    FileNotFoundError : the firmware folder is missing.
    RuntimeError : the build failed (its output is in the message).
    """
    if not (firmware_dir / "Makefile").is_file():
        raise FileNotFoundError(f"{firmware_dir / 'Makefile'}: no firmware to build the core from")
    lib = firmware_dir / "build" / "host" / "libpolarcore.so"
    lock_path = Path(tempfile.gettempdir()) / f"polarcore-{os.getuid()}.lock"
    # Parallel test processes or a bench and a test may both find the library stale.
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if lib.is_file() and lib.stat().st_mtime >= _newest_source_mtime(firmware_dir):
            return lib
        log.info("building %s", lib)
        out = subprocess.run(
            ["make", "-s", "-C", str(firmware_dir), "host"], capture_output=True, text=True
        )
        if out.returncode != 0 or not lib.is_file():
            raise RuntimeError(f"make -C {firmware_dir} host failed:\n{out.stdout}{out.stderr}")
    return lib


class FirmwareCore:
    """One MCU: a private copy of the host-built core and typed wrappers of its C API.

    Time advances only through ``step(now_us)``; ``now_us`` is the MCU's own clock, microseconds
    since its last power-on reset.
    """

    def __init__(self, library: Path | None = None) -> None:
        src = library or build_core()
        self._dir = tempfile.TemporaryDirectory(prefix="polarcore-")
        private = Path(self._dir.name) / "libpolarcore.so"
        shutil.copyfile(src, private)
        lib = ctypes.CDLL(str(private), mode=os.RTLD_LOCAL)
        u8p = ctypes.POINTER(ctypes.c_uint8)
        lib.pf_host_init.argtypes = [ctypes.c_uint32, ctypes.c_uint32]
        lib.pf_host_init.restype = None
        lib.pf_host_rx.argtypes = [u8p, ctypes.c_size_t]
        lib.pf_host_rx.restype = None
        lib.pf_host_step.argtypes = [ctypes.c_uint64]
        lib.pf_host_step.restype = None
        lib.pf_host_tx.argtypes = [u8p, ctypes.c_size_t]
        lib.pf_host_tx.restype = ctypes.c_size_t
        lib.pf_host_position_usteps.argtypes = []
        lib.pf_host_position_usteps.restype = ctypes.c_int32
        lib.pf_host_step_log.argtypes = [
            ctypes.POINTER(ctypes.c_uint64),
            ctypes.POINTER(ctypes.c_int8),
            ctypes.c_size_t,
        ]
        lib.pf_host_step_log.restype = ctypes.c_size_t
        lib.pf_host_set_home_sensor_usteps.argtypes = [ctypes.c_int32]
        lib.pf_host_set_home_sensor_usteps.restype = None
        self._lib = lib
        self._tx_buf = (ctypes.c_uint8 * _DRAIN_CAP)()
        self._log_t = np.zeros(_DRAIN_CAP, dtype=np.uint64)
        self._log_dir = np.zeros(_DRAIN_CAP, dtype=np.int8)

    def init(self, uid_seed: int, boot_count: int) -> None:
        """Power-on reset of the MCU."""
        self._lib.pf_host_init(uid_seed & 0xFFFFFFFF, boot_count & 0xFFFFFFFF)

    def rx(self, data: bytes) -> None:
        """Bytes from the USB host into the MCU."""
        if data:
            buf = (ctypes.c_uint8 * len(data)).from_buffer_copy(data)
            self._lib.pf_host_rx(buf, len(data))

    def step(self, now_us: int) -> None:
        """Run the MCU (timer interrupts and main loop) up to its clock ``now_us``."""
        self._lib.pf_host_step(int(now_us))

    def tx(self) -> bytes:
        """Drain every byte the device has sent."""
        chunks = []
        while True:
            n = self._lib.pf_host_tx(self._tx_buf, _DRAIN_CAP)
            if n == 0:
                break
            chunks.append(bytes(self._tx_buf[:n]))
            if n < _DRAIN_CAP:
                break
        return b"".join(chunks)

    def position_usteps(self) -> int:
        """Step pulses emitted since the last reset, signed."""
        return int(self._lib.pf_host_position_usteps())

    def step_log(self) -> tuple[np.ndarray, np.ndarray]:
        """Drain the step edges: (t_us uint64 (N,), dir int8 (N,) of ±1)."""
        times, dirs = [], []
        t_ptr = self._log_t.ctypes.data_as(ctypes.POINTER(ctypes.c_uint64))
        d_ptr = self._log_dir.ctypes.data_as(ctypes.POINTER(ctypes.c_int8))
        while True:
            n = self._lib.pf_host_step_log(t_ptr, d_ptr, _DRAIN_CAP)
            if n == 0:
                break
            times.append(self._log_t[:n].copy())
            dirs.append(self._log_dir[:n].copy())
            if n < _DRAIN_CAP:
                break
        if not times:
            return np.zeros(0, dtype=np.uint64), np.zeros(0, dtype=np.int8)
        return np.concatenate(times), np.concatenate(dirs)

    def set_home_sensor_usteps(self, pos: int) -> None:
        """Where, in the MCU's step count, the home flag trips."""
        self._lib.pf_host_set_home_sensor_usteps(int(pos))

    def close(self) -> None:
        self._dir.cleanup()
