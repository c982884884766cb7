"""The drivers' exception tree. Every message names the port, URL, file or packet that failed."""

from __future__ import annotations


class DriverError(RuntimeError):
    """Raised when a device or its link fails; the command line maps it to exit code 3."""


class DeviceTimeout(DriverError):
    """Raised when a device does not answer within the time allowed."""


class LinkLost(DriverError):
    """Raised when the link to a device goes away (unplug, closed pty, socket error, reset)."""


class DeviceError(DriverError):
    """Raised when a device answers with an error of its own (a numbered code and its text)."""

    def __init__(self, code: int, text: str, *, where: str = "") -> None:
        self.code = code
        self.text = text
        prefix = f"{where}: " if where else ""
        super().__init__(f"{prefix}error {code}: {text}")


class EndOfStream(LinkLost):
    """Raised by a source's ``read`` when nothing more will come: a recording has ended, or the
    source was closed. Iterating a source ends quietly on it; every other error propagates. It is
    a ``LinkLost`` so a caller that waits on a live device handles both alike."""
