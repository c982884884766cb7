"""Transports for the polarizer controller: the USB-CDC serial port, discovery, and the byte log.

A transport (``PolarizerLink``) moves bytes and nothing else; the line protocol is in
``drivers.polarizer_protocol``, the request/reply engine in ``drivers.polarizer_engine`` and the
device verbs in ``drivers.polarizer``. The real port (``SerialLink``) and the simulated bench's
``sim.controller.VirtualLink`` both satisfy it, so the same driver runs on hardware and, in
virtual time, on the bench.

Time: a link carries the :class:`~drivers.clock.Clock` it runs on as ``link.clock``
(``SerialLink(port, clock=…)``, ``SYSTEM_CLOCK`` by default). :func:`link_clock` gives the clock
of any link; for a link that has no ``clock`` attribute it builds one from the link's
``monotonic_s()`` and ``sleep()`` (the form links had before), with the host's wall clock.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.errors import LinkLost
from drivers.fileio import AppendStream

log = logging.getLogger(__name__)


@runtime_checkable
class PolarizerLink(Protocol):
    """A byte pipe to the controller.

    port : what it is connected to (a tty path, a URL), for messages.
    virtual_time : True when ``read``'s timeout is bench time, not wall time; the driver then
        waits by reading instead of on a reader thread.

    Its clock is found by :func:`link_clock` (module docstring).
    """

    port: str
    virtual_time: bool

    def write(self, data: bytes) -> None:
        """Send bytes; raises ``LinkLost`` when the link is gone."""
        ...

    def read(self, timeout_s: float) -> bytes:
        """Bytes that arrived within ``timeout_s`` (b"" if none); raises ``LinkLost``."""
        ...

    def close(self) -> None: ...


class _LinkTime:
    """The clock of a link without a ``clock``: its ``monotonic_s``/``sleep``, the host's wall."""

    def __init__(self, link: Any) -> None:
        self._link = link

    def time_ns(self) -> int:
        return SYSTEM_CLOCK.time_ns()

    def monotonic_ns(self) -> int:
        return round(float(self._link.monotonic_s()) * 1e9)

    def sleep(self, seconds: float) -> None:
        self._link.sleep(seconds)


def link_clock(link: PolarizerLink) -> Clock:
    """The clock ``link`` runs on: ``link.clock``, else one made from its ``monotonic_s``/``sleep``.

    Raises ``TypeError`` for a link that has neither (the message names its port).
    """
    clock = getattr(link, "clock", None)
    if clock is not None:
        return clock
    if callable(getattr(link, "monotonic_s", None)) and callable(getattr(link, "sleep", None)):
        return _LinkTime(link)
    raise TypeError(f"{link.port}: a link needs a clock (or monotonic_s and sleep)")


class SerialLink:
    """The controller's USB-CDC port through pyserial, opened exclusively.

    Every pyserial or OS error becomes ``LinkLost`` naming the port: on Linux an unplug shows up as
    a readable fd that returns no data, and some calls raise ``OSError`` directly.
    """

    virtual_time = False

    def __init__(self, port: str, *, baudrate: int = 115200, clock: Clock = SYSTEM_CLOCK) -> None:
        import serial  # pyserial

        self.port = port
        self.clock = clock
        self._serial_error: tuple[type[BaseException], ...] = (serial.SerialException, OSError)
        try:
            # The baud rate means nothing to USB-CDC or a pty; pyserial needs one.
            self._ser = serial.Serial(port, baudrate=baudrate, timeout=0.1, exclusive=True)
        except self._serial_error as exc:
            raise LinkLost(f"{port}: cannot open: {_reason(exc)}") from exc

    def write(self, data: bytes) -> None:
        try:
            self._ser.write(data)
        except self._serial_error as exc:
            raise LinkLost(f"{self.port}: write failed: {exc}") from exc

    def read(self, timeout_s: float) -> bytes:
        try:
            self._ser.timeout = max(0.0, timeout_s)
            data = self._ser.read(1)
            if data:
                waiting = self._ser.in_waiting
                if waiting:
                    data += self._ser.read(waiting)
            return bytes(data)
        except self._serial_error as exc:
            raise LinkLost(f"{self.port}: link lost: {exc}") from exc
        except (TypeError, AttributeError) as exc:
            # pyserial's read on a port closed by another thread dereferences a None fd.
            raise LinkLost(f"{self.port}: link closed") from exc

    def close(self) -> None:
        try:
            self._ser.close()
        except self._serial_error:
            log.debug("closing %s", self.port, exc_info=True)


def _reason(exc: BaseException) -> str:
    """The OS's words for why a port failed, without pyserial's wrapping of the same errno
    ("[Errno 2] could not open port P: [Errno 2] No such file or directory: 'P'")."""
    code = exc.args[0] if exc.args and isinstance(exc.args[0], int) else None
    if code is None:
        code = getattr(exc, "errno", None)
    return os.strerror(code) if isinstance(code, int) and code > 0 else str(exc)


def find_ports(
    *, vid: int, pid: int, serial_number: str | None = None, ports: Iterable[Any] | None = None
) -> list[str]:
    """Device paths of USB serial ports with this VID:PID (and USB serial number, if given).

    Parameters
    ----------
    vid, pid : the USB vendor and product ids.
    serial_number : the USB iSerial string; ``None`` accepts any.
    ports : ``serial.tools.list_ports_common.ListPortInfo`` records to search; default the
        system's (``serial.tools.list_ports.comports()``).

    Returns
    -------
    list of str : matching device paths, sorted.
    """
    if ports is None:
        from serial.tools import list_ports

        ports = list_ports.comports()
    found = [
        p.device
        for p in ports
        if p.vid == vid
        and p.pid == pid
        and (serial_number is None or (p.serial_number or "").upper() == serial_number.upper())
    ]
    return sorted(found)


class ByteLog:
    """Every byte to and from the controller, as JSON lines ``{t_ns, dir, data}``.

    ``t_ns`` is host wall-clock nanoseconds (the ``t_ns`` given to :meth:`record`, else the log's
    ``clock``) when the bytes were handed to or taken from the transport; ``dir`` is ``"tx"``
    (host → device) or ``"rx"``; ``data`` is the bytes as a string, one character per byte
    (Latin-1), so any byte survives JSON and
    ``data.encode("latin-1")`` gives the bytes back. Each record is flushed at once, so an unplug
    or a crash leaves everything already exchanged on disk (the session's
    ``streams/polarizer.jsonl``).
    """

    def __init__(self, path: str | Path, *, clock: Clock = SYSTEM_CLOCK) -> None:
        self.path = Path(path)
        self.clock = clock
        self._out = AppendStream(self.path)
        self._lock = threading.Lock()

    def record(self, direction: str, data: bytes, *, t_ns: int | None = None) -> None:
        if direction not in ("tx", "rx"):
            raise ValueError(f"direction: {direction!r} is not 'tx' or 'rx'")
        if not data:
            return
        line = json.dumps(
            {"t_ns": self.clock.time_ns() if t_ns is None else t_ns, "dir": direction,
             "data": data.decode("latin-1")},
            ensure_ascii=True,
        )
        with self._lock:
            self._out.write(line.encode("ascii") + b"\n")

    def close(self) -> None:
        with self._lock:
            self._out.close()


def read_byte_log(path: str | Path) -> list[tuple[int, str, bytes]]:
    """The records of a ``ByteLog`` file as (t_ns, dir, bytes); bad lines raise ``ValueError``."""
    out = []
    with open(path, encoding="ascii") as fh:
        for lineno, line in enumerate(fh, 1):
            try:
                rec = json.loads(line)
                out.append((int(rec["t_ns"]), str(rec["dir"]), rec["data"].encode("latin-1")))
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise ValueError(f"{path}:{lineno}: not a byte-log record: {exc}") from exc
    return out
