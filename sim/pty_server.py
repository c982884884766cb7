"""A ``VirtualController`` served in real time behind a pseudo-terminal, like a USB-CDC port.

The serving thread advances the bench clock with the wall clock, feeds the bytes the host writes
into the firmware core and writes what the core sends back. A stable symlink (``link``) points at
the current pty, the way ``/dev/serial/by-id/…`` points at ``/dev/ttyACM0``:

- ``unplug()`` closes the pty (the host's next read or write fails as on a USB unplug) and
  removes the symlink; the MCU keeps running, and what it sends meanwhile is discarded (DTR low,
  PROTOCOL.md §6). ``replug()``, or the ``replug_after_s`` given to ``unplug``, makes a new pty
  and points the symlink at it.
- ``reset()`` restarts the MCU; as on USB, the device re-enumerates, so the link drops too.

A link is served by one process at a time: the server holds an ``flock`` on ``LINK.lock`` from
construction to ``stop()`` (the kernel lets go of it when the process dies, even by ``kill -9``),
and a second server for the same link raises ``sim.wires.Busy`` without touching the link.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import select
import threading
import time
import tty
from pathlib import Path
from typing import Protocol

from sim.wires import Busy


class SerialDevice(Protocol):
    """What the server drives: ``sim.controller.VirtualController``, or a replayed device."""

    @property
    def now_s(self) -> float: ...

    def advance(self, t_s: float) -> None: ...

    def write(self, data: bytes) -> None: ...

    def read(self) -> bytes: ...

    def reset(self) -> None: ...

    def true_angle_deg(self, t_s: float) -> float: ...

log = logging.getLogger(__name__)


class PtyController:
    """Serve ``controller`` on a pty in real time.

    Parameters
    ----------
    controller : the simulated MCU and shaft; its bench clock is driven from here.
    link : a symlink kept pointing at the current pty; None: the pty's own name is the port.
        ``ValueError`` when it names something other than a symlink, or a missing folder;
        ``sim.wires.Busy`` when another live server holds it.
    tick_s : longest the server sleeps between bench-clock updates, seconds.

    The serving thread drives ``controller``; hold ``lock`` to read it from another thread
    (``with server.lock: vc.true_angle_deg(t)``), or use ``true_angle_deg`` here.
    """

    def __init__(
        self, controller: SerialDevice, link: str | Path | None = None, *,
        tick_s: float = 1e-3,
    ) -> None:
        self.controller = controller
        self.link = Path(link) if link is not None else None
        if self.link is not None:
            # The link is replaced on every replug and removed on stop: never do that to a file
            # of the user's (a symlink left by an earlier run is fair game).
            if self.link.exists() and not self.link.is_symlink():
                raise ValueError(f"{self.link}: exists and is not a symlink; not replacing it")
            if not self.link.parent.is_dir():
                raise ValueError(f"{self.link}: no such directory {self.link.parent}")
        self._lock_fd = self._claim(self.link) if self.link is not None else None
        self.tick_s = tick_s
        self.lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self._tty_name = ""
        self._replug_at: float | None = None
        self._thread: threading.Thread | None = None
        self._running = False
        self.unplugs = 0

    @staticmethod
    def _claim(link: Path) -> int:
        """Hold ``LINK.lock`` for this process; ``Busy`` naming the holder if another has it."""
        lock_path = link.with_name(link.name + ".lock")
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise Busy(f"{link}: already served by another live process (pid {holder}); "
                       "stop it first or give another --link") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        return fd

    @classmethod
    def check_link(cls, link: str | Path) -> None:
        """``Busy`` now if another live server holds ``link`` (before a slow start-up)."""
        fd = cls._claim(Path(link))
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)

    def _release(self) -> None:
        if self._lock_fd is None or self.link is None:
            return
        # Unlinked while still held: a server that opens the name after this makes a new file.
        with contextlib.suppress(OSError):
            self.link.with_name(self.link.name + ".lock").unlink()
        fcntl.flock(self._lock_fd, fcntl.LOCK_UN)  # a forked child may share the descriptor
        os.close(self._lock_fd)
        self._lock_fd = None

    @property
    def path(self) -> str:
        """What a host opens: the symlink if there is one, else the current pty's name."""
        return str(self.link) if self.link is not None else self._tty_name

    def true_angle_deg(self, t_s: float) -> float:
        """The shaft's true optical angle at past bench time ``t_s`` (see ``VirtualController``)."""
        with self.lock:
            return self.controller.true_angle_deg(float(t_s))

    def start(self) -> str:
        """Open the pty and start serving; returns ``path``."""
        self._plug()
        self._running = True
        self._t0_wall = time.monotonic()
        self._t0_bench = self.controller.now_s
        self._thread = threading.Thread(target=self._serve, name="pty controller", daemon=True)
        self._thread.start()
        return self.path

    def stop(self) -> None:
        """Stop serving, close the pty, remove the symlink and let go of the link."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._unplug_now()
        self._release()

    def unplug(self, *, replug_after_s: float | None = 0.2) -> None:
        """Pull the cable: the pty closes now; a new one appears after ``replug_after_s``
        (None: only on ``replug()``)."""
        self._unplug_now()
        with self.lock:
            self._replug_at = (
                None if replug_after_s is None else time.monotonic() + replug_after_s
            )

    def replug(self) -> str:
        """Put the cable back: a new pty behind the same symlink."""
        with self.lock:
            self._replug_at = None
        self._plug()
        return self.path

    def reset(self, *, replug_after_s: float | None = 0.2) -> None:
        """Restart the MCU mid-whatever; the USB link drops and comes back as after an unplug."""
        with self.lock:
            self.controller.reset()
        self.unplug(replug_after_s=replug_after_s)

    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: a CDC port passes bytes through
        os.set_blocking(master, False)  # the device's TX never blocks on a host that is not reading
        name = os.ttyname(slave)
        with self.lock:
            self._master, self._slave, self._tty_name = master, slave, name
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".new")
            tmp.unlink(missing_ok=True)
            os.symlink(name, tmp)
            os.replace(tmp, self.link)  # atomic: a host never sees a half-made link
        log.info("simulated controller on %s (%s)", name, self.path)

    def _unplug_now(self) -> None:
        with self.lock:
            fds = [fd for fd in (self._master, self._slave) if fd is not None]
            self._master = self._slave = None
            if fds:
                self.unplugs += 1
        for fd in fds:
            os.close(fd)
        if self.link is not None and self.link.is_symlink():
            self.link.unlink(missing_ok=True)

    def _serve(self) -> None:
        vc = self.controller
        while self._running:
            with self.lock:
                replug_due = self._replug_at is not None and time.monotonic() >= self._replug_at
            if replug_due:
                self.replug()
                continue
            # The lock is held across select and read, so unplug() never closes an fd under them.
            with self.lock:
                master = self._master
                if master is not None:
                    ready, _, _ = select.select([master], [], [], self.tick_s)
                    if ready:
                        data = self._read(master)
                        if data:
                            # Bring the MCU up to now before it gets the bytes: fed at the
                            # bench time of the last pass (stale by however long this thread
                            # was held up), it would act on them before the host sent them.
                            vc.advance(self._bench_now())
                            vc.write(data)
            if master is None:
                time.sleep(self.tick_s)
            with self.lock:
                vc.advance(self._bench_now())
                out = vc.read()
                if out and self._master is not None:
                    self._write(self._master, out)

    def _bench_now(self) -> float:
        """Bench time that corresponds to the wall clock now, seconds."""
        return self._t0_bench + time.monotonic() - self._t0_wall

    def _read(self, master: int) -> bytes:
        try:
            return os.read(master, 4096)
        except OSError as exc:
            # EIO: no process has the slave open (our own slave fd was just closed by unplug).
            if exc.errno not in (errno.EIO, errno.EBADF, errno.EAGAIN):
                raise
            return b""

    def _write(self, master: int, data: bytes) -> None:
        try:
            os.write(master, data)
        except OSError as exc:
            # A full pty (host not reading) drops the bytes: the firmware's TX never blocks.
            if exc.errno not in (errno.EAGAIN, errno.EIO, errno.EBADF):
                raise
            log.debug("dropped %d device bytes: %s", len(data), exc)
