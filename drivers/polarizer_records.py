"""The polarizer driver's records: who the device is, its status, a move and how it ended.

Plain values the device verbs (``drivers.polarizer``) return; importable from there too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from drivers.errors import DriverError, LinkLost
from drivers.polarizer_protocol import StatusFrame

__all__ = ["DeviceReset", "Identity", "MoveHandle", "MoveResult", "MoveStopped", "Status"]

_MOVE_MARGIN_S = 1.0  # allowed beyond the planned duration of a move before it is a timeout


class DeviceReset(LinkLost):
    """Raised when the controller reset (its banner's boot count changed or its uptime fell):
    the position is lost (``homed=0``) and whatever was in progress was abandoned."""


class MoveStopped(DriverError):
    """Raised when a move or homing ended early (``STOP``, ``!``, abort or fault)."""


@dataclass(frozen=True)
class Identity:
    """Who the controller is: ``{firmware, protocol, serial, boot_count}`` and its uptime, ms."""

    firmware: str
    protocol: int
    serial: str
    boot_count: int
    up_ms: int

    def as_dict(self) -> dict[str, object]:
        return {
            "firmware": self.firmware,
            "protocol": self.protocol,
            "serial": self.serial,
            "boot_count": self.boot_count,
        }


@dataclass(frozen=True)
class Status(StatusFrame):
    """The device's state as it reported it (a status frame), with the fault put into words.

    deg and target_deg are None while not homed: the device never claims a position it does not
    know. error_text : the name of ``error_code`` from ``errors.csv``, "" when none.
    """

    error_text: str = ""

    @property
    def error(self) -> tuple[int, str] | None:
        """``(code, text)`` of the last fault, None when none."""
        return None if self.error_code == 0 else (self.error_code, self.error_text)

    def as_dict(self) -> dict[str, object]:
        err = None if self.error is None else {"code": self.error_code, "text": self.error_text}
        return {"deg": self.deg, "moving": self.moving, "homed": self.homed, "error": err}


@dataclass(frozen=True)
class MoveResult:
    """A finished move.

    target_deg : the angle asked for; reached_deg : the device's calibrated angle at the end.
    device_us : the move's duration on the device clock (first step to last), µs.
    elapsed_s : from sending ``MOVE`` to the ``DONE`` event, on the link's clock, seconds.
    distance_usteps : signed microsteps the move planned (0 when already there or a retry).
    device_ms : the device's clock when it sent ``DONE`` (its ``t=``, ms since reset), None when
        the line had none: a stamp the device made, so the same in a recording and its replay.
    """

    target_deg: float
    reached_deg: float
    device_us: int
    elapsed_s: float
    distance_usteps: int
    device_ms: int | None = None

    def as_dict(self) -> dict[str, object]:
        return {
            "target_deg": self.target_deg,
            "reached_deg": self.reached_deg,
            "elapsed_s": self.elapsed_s,
        }


class MoveHandle:
    """A move in progress; ``wait()`` returns its ``MoveResult`` or raises why it failed."""

    def __init__(self, target_deg: float, target_text: str, *, on_done: _DoneCallback | None):
        self.target_deg = target_deg
        self.target_text = target_text
        self.on_done = on_done
        self.distance_usteps = 0
        self.planned_us = 0
        self.started_s = 0.0
        self.result: MoveResult | None = None
        self.error: DriverError | None = None
        self._waiter: Callable[[MoveHandle, float], None] | None = None

    @property
    def done(self) -> bool:
        return self.result is not None or self.error is not None

    def wait(self, timeout_s: float | None = None) -> MoveResult:
        """Block until the move ends (``timeout_s`` on the link's clock; default planned + 1 s)."""
        if self._waiter is None:
            raise RuntimeError("move was never started")
        if timeout_s is None:
            timeout_s = self.planned_us * 1e-6 + _MOVE_MARGIN_S
        self._waiter(self, timeout_s)
        if self.error is not None:
            raise self.error
        assert self.result is not None
        return self.result


_DoneCallback = Callable[[MoveHandle], None]
