"""Transports for the polarizer controller: the USB-CDC serial port, discovery, and the byte log.

A transport (``PolarizerLink``) moves bytes and nothing else; the line protocol is in
``drivers.polarizer_protocol`` and the state machine in ``drivers.polarizer``. The real port
(``SerialLink``) and the simulated bench's ``sim.controller.VirtualLink`` both satisfy it, so the
same driver runs on hardware and, in virtual time, on the bench.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any, Protocol, runtime_checkable

from drivers.errors import LinkLost

log = logging.getLogger(__name__)


@runtime_checkable
class PolarizerLink(Protocol):
    """A byte pipe to the controller.

    port : what it is connected to (a tty path, a URL), for messages.
    virtual_time : True when ``read``'s timeout and ``sleep`` are bench time, not wall time; the
        driver then waits by reading instead of on a reader thread.
    """

    port: str
    virtual_time: bool

    def write(self, data: bytes) -> None:
        """Send bytes; raises ``LinkLost`` when the link is gone."""
        ...

    def read(self, timeout_s: float) -> bytes:
        """Bytes that arrived within ``timeout_s`` (b"" if none); raises ``LinkLost``."""
        ...

    def sleep(self, dt_s: float) -> None: ...

    def monotonic_s(self) -> float:
        """The link's monotonic clock, seconds (wall time for hardware, bench time in the sim)."""
        ...

    def close(self) -> None: ...


class SerialLink:
    """The controller's USB-CDC port through pyserial, opened exclusively.

    Every pyserial or OS error becomes ``LinkLost`` naming the port: on Linux an unplug shows up as
    a readable fd that returns no data, and some calls raise ``OSError`` directly.
    """

    virtual_time = False

    def __init__(self, port: str, *, baudrate: int = 115200) -> None:
        import serial  # pyserial

        self.port = port
        self._serial_error: tuple[type[BaseException], ...] = (serial.SerialException, OSError)
        try:
            # The baud rate means nothing to USB-CDC or a pty; pyserial needs one.
            self._ser = serial.Serial(port, baudrate=baudrate, timeout=0.1, exclusive=True)
        except self._serial_error as exc:
            raise LinkLost(f"{port}: cannot open: {exc}") from exc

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

    def sleep(self, dt_s: float) -> None:
        time.sleep(max(0.0, dt_s))

    def monotonic_s(self) -> float:
        return time.monotonic()

    def close(self) -> None:
        try:
            self._ser.close()
        except self._serial_error:
            log.debug("closing %s", self.port, exc_info=True)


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

    ``t_ns`` is host wall-clock nanoseconds (``time.time_ns()``) when the bytes were handed to or
    taken from the transport; ``dir`` is ``"tx"`` (host → device) or ``"rx"``; ``data`` is the bytes
    as a string, one character per byte (Latin-1), so any byte survives JSON and
    ``data.encode("latin-1")`` gives the bytes back. Each record is flushed at once, so an unplug
    or a crash leaves everything already exchanged on disk (the session's
    ``streams/polarizer.jsonl``).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh: IO[str] = open(self.path, "a", encoding="ascii")  # noqa: SIM115 - kept open
        self._lock = threading.Lock()

    def record(self, direction: str, data: bytes, *, t_ns: int | None = None) -> None:
        if direction not in ("tx", "rx"):
            raise ValueError(f"direction: {direction!r} is not 'tx' or 'rx'")
        if not data:
            return
        line = json.dumps(
            {"t_ns": time.time_ns() if t_ns is None else t_ns, "dir": direction,
             "data": data.decode("latin-1")},
            ensure_ascii=True,
        )
        with self._lock:
            self._fh.write(line + "\n")
            self._fh.flush()

    def close(self) -> None:
        with self._lock:
            self._fh.close()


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
