"""The firmware core's host build, loaded through ctypes (``firmware/host/pf_host.h``).

The core keeps its state in C globals, so one loaded library is one MCU. Each ``FirmwareCore``
loads its own private copy of ``libpolarcore.so``: two simulated controllers in one process (a
test's, a bench's) never share a motion planner.

The library is built on first use with the firmware's own Makefile (``make -C firmware host``,
its build folder pointed into the user's cache) and kept in ``$XDG_CACHE_HOME/polarfuse/`` under a
hash of the sources it is built from. So a plain (non-editable) install, whose firmware folder in
site-packages may be read-only, builds it once; a source edit gets a new library; and nothing is
left in ``/tmp`` by a kill or a traceback: the private copies are unlinked as soon as loaded.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from drivers.errors import DriverError

log = logging.getLogger(__name__)

FIRMWARE_DIR = Path(__file__).resolve().parent.parent / "firmware"
# What the host build reads (firmware/Makefile's ``host`` target): its hash names the library.
_HOST_SOURCES = ("Makefile", "core/*.c", "core/*.h", "host/*.c", "host/*.h")
_LEFTOVER_AGE_S = 600.0  # a build or private copy this old was left by a killed process
_DRAIN_CAP = 4096


class CoreBuildError(DriverError):
    """The simulated controller cannot start: its core did not build (make's output included)."""


def cache_dir() -> Path:
    """The folder the core is built into: ``$XDG_CACHE_HOME/polarfuse`` (``~/.cache/polarfuse``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "polarfuse"


def _usable(folder: Path) -> Path:
    """``folder``, created; or, when it cannot be (a read-only home), a per-user one in /tmp."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if os.access(folder, os.W_OK | os.X_OK):
            return folder
    except OSError as exc:
        log.debug("%s: not usable (%s)", folder, exc)
    fallback = Path(tempfile.gettempdir()) / f"polarfuse-{os.getuid()}"
    log.warning("%s is not writable; building the firmware core in %s", folder, fallback)
    fallback.mkdir(mode=0o700, exist_ok=True)
    return fallback


def source_digest(firmware_dir: Path = FIRMWARE_DIR) -> str:
    """A hash of every file the host build reads (names and contents), 16 hex digits."""
    h = hashlib.sha256()
    files = sorted({f for pattern in _HOST_SOURCES for f in firmware_dir.glob(pattern)})
    for f in files:
        h.update(f.relative_to(firmware_dir).as_posix().encode() + b"\0")
        h.update(f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    # Parallel test processes, or a bench and a test, may both find the library missing.
    with open(folder / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _sweep_leftovers(folder: Path) -> None:
    """Remove build folders and private copies that a killed process left behind."""
    now = time.time()
    for path in [*folder.glob(".build-*"), *folder.glob(".run-*")]:
        with contextlib.suppress(OSError):
            if now - path.lstat().st_mtime > _LEFTOVER_AGE_S:
                shutil.rmtree(path) if path.is_dir() else path.unlink()


def build_core(*, firmware_dir: Path = FIRMWARE_DIR, cache: Path | None = None) -> Path:
    """Path to the host build of the core for these sources, building it on first use.

    The build runs in a fresh folder inside ``cache`` and its library is renamed into place, so a
    concurrent or interrupted build never leaves a partial library under the final name.

    Parameters
    ----------
    firmware_dir : the firmware's sources (the installed copy by default).
    cache : where libraries are kept; default :func:`cache_dir`.

    Raises
    ------
    FileNotFoundError : the firmware folder is missing.
    CoreBuildError : the build failed, or make is missing (its output is in the message).
    """
    if not (firmware_dir / "Makefile").is_file():
        raise FileNotFoundError(f"{firmware_dir / 'Makefile'}: no firmware to build the core from")
    folder = cache or cache_dir()
    lib = folder / f"libpolarcore-{source_digest(firmware_dir)}.so"
    if lib.is_file():
        return lib
    folder = _usable(folder)
    lib = folder / lib.name
    if lib.is_file():
        return lib
    with _locked(folder):
        _sweep_leftovers(folder)
        if lib.is_file():
            return lib
        log.info("building %s from %s", lib, firmware_dir)
        with tempfile.TemporaryDirectory(prefix=".build-", dir=folder) as tmp:
            cmd = ["make", "-s", "-C", str(firmware_dir), f"B={tmp}", "host"]
            try:
                out = subprocess.run(cmd, capture_output=True, text=True)
            except FileNotFoundError as exc:
                raise CoreBuildError(
                    "make not found: the simulated controller builds the firmware core with make "
                    "and a C compiler (apt-get install make gcc)") from exc
            built = Path(tmp) / "host" / "libpolarcore.so"
            if out.returncode != 0 or not built.is_file():
                raise CoreBuildError(f"{' '.join(cmd)} failed:\n{out.stdout}{out.stderr}")
            os.replace(built, lib)
    return lib


def _load_private(src: Path) -> ctypes.CDLL:
    """Load a copy of ``src`` of its own (own globals: one MCU), unlinked once it is mapped.

    The copy's random name keeps the dynamic loader from handing back an earlier copy, and the
    mapping keeps its inode alive, so no later file can be taken for it.
    """
    folder = _usable(cache_dir())
    fd, name = tempfile.mkstemp(prefix=".run-", suffix=".so", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f, open(src, "rb") as s:
            shutil.copyfileobj(s, f)
        return ctypes.CDLL(name, mode=os.RTLD_LOCAL)
    finally:
        os.unlink(name)


class FirmwareCore:
    """One MCU: a private copy of the host-built core and typed wrappers of its C API.

    Time advances only through ``step(now_us)``; ``now_us`` is the MCU's own clock, microseconds
    since its last power-on reset.
    """

    def __init__(self, library: Path | None = None) -> None:
        lib = _load_private(library or build_core())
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
        """Nothing on disk to remove (the private copy was unlinked when loaded); kept so owners
        can close a core like any other resource."""
