"""Files the project writes: one atomic writer, one policy for existing outputs, one locator.

Every output of every command goes through :func:`atomic_write`: the bytes go to a temporary file
in the destination folder, are flushed to disk, and only then renamed over the final name, so a
reader (or a crash, a full disk, Ctrl-C) never leaves half a file under that name. On any failure
the temporary file is removed. The file gets the mode the process umask gives a new file (0666 &
~umask), like a plain ``open(path, "w")``, not mkstemp's 0600.

A stream that grows while a device runs (a byte log, a session's ``*.jsonl``) cannot be written
atomically: an unplug or a crash must leave every record already received on disk. It goes through
:class:`AppendStream`, the one appender: append mode, each record flushed to the kernel as it is
written, the same umask mode, and the same :class:`OutputError` for a full disk.

Errors a user can mend (the disk is full, the folder is read-only, the output exists) are raised as
:class:`OutputError`, a ``ValueError`` that names the final path, so the command line reports them
as bad input (exit 2) in one line.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO

__all__ = ["AppendStream", "OutputError", "atomic_write", "atomic_write_bytes",
           "atomic_write_text", "check_output", "shared_data_dir", "umask_mode"]

_USER_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EEXIST, errno.EROFS, errno.EACCES, errno.EPERM,
                errno.EFBIG, errno.ENOTDIR, errno.EISDIR, errno.ENAMETOOLONG}


class OutputError(ValueError):
    """An output that cannot be written: it exists (and overwriting was not asked for), its folder
    is not writable, or the disk is full. The message names the final path, never a temporary."""


def umask_mode() -> int:
    """The mode a new regular file gets from the process umask (0o666 & ~umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def check_output(path: str | os.PathLike[str], *, overwrite: bool) -> Path:
    """Refuse ``path`` when it exists and ``overwrite`` is false; return it as a :class:`Path`.

    A folder where a file is wanted is refused whatever ``overwrite`` says.
    """
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{p}: is a folder, not a file")
    if p.exists() and not overwrite:
        raise OutputError(f"{p}: already exists (pass --overwrite to replace it)")
    return p


def _user_error(path: Path, exc: OSError) -> OutputError | None:
    if exc.errno in _USER_ERRNOS:
        return OutputError(f"{path}: cannot write: {os.strerror(exc.errno or 0)}")
    return None


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], object]) -> None:
    """Write ``path`` through ``write(file)`` into a temporary file, then rename it into place.

    Raises
    ------
    OutputError : the folder cannot be made or written, the disk filled up, or the path is
        something other than a regular file (a device, a fifo); nothing is left behind, and an
        older file of that name is untouched.
    """
    p = Path(path)
    if p.exists() and not p.is_file():
        # A rename would put a file in the place of a device, a fifo or a socket (/dev/full).
        raise OutputError(f"{p}: is not a regular file; not replaced")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    except OSError as exc:
        # Any failure to create the temporary is the final path's (a folder under /proc refuses
        # new files with ENOENT): the message names that path, never the temporary.
        raise OutputError(f"{p}: cannot write: {exc.strerror or exc}") from exc
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, umask_mode())
        os.replace(tmp, p)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise (_user_error(p, exc) or exc) from exc
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """:func:`atomic_write` of one bytes object."""
    atomic_write_parts(path, (data,))


def atomic_write_parts(path: str | os.PathLike[str],
                       parts: Iterable[bytes | memoryview]) -> None:
    """:func:`atomic_write` of buffers one after the other (each one ``write``, no copy)."""
    atomic_write(path, lambda f: f.writelines(parts))


def atomic_write_text(path: str | os.PathLike[str], text: str, *, encoding: str = "utf-8") -> None:
    """:func:`atomic_write` of one string."""
    atomic_write_bytes(path, text.encode(encoding))


class AppendStream:
    """A file that grows by whole records, each flushed to the kernel before ``write`` returns.

    Opening creates the folder and the file (mode from the umask) or appends to it. ``write`` of a
    record is one ``write`` call on an unbuffered file, so a record is on disk whole or, on a
    full disk, the error is raised naming the file (``OutputError``) and the file is cut back to
    the records before it.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f: IO[bytes] | None = open(self.path, "ab", buffering=0)  # noqa: SIM115
        except OSError as exc:
            raise (_user_error(self.path, exc) or exc) from exc
        self.bytes = self._f.tell()

    def write(self, record: bytes) -> None:
        if self._f is None:
            raise ValueError(f"{self.path}: stream already closed")
        try:
            n = self._f.write(record)
            if n != len(record):  # a short write on a full disk: the rest is never written
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        except OSError as exc:
            with contextlib.suppress(OSError):  # a device (not a file) cannot be cut back
                self._f.truncate(self.bytes)
            raise (_user_error(self.path, exc) or exc) from exc
        self.bytes += len(record)

    def sync(self) -> None:
        """Force what was written to the disk (fsync)."""
        if self._f is not None:
            os.fsync(self._f.fileno())

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def shared_data_dir() -> Path:
    """``../shared/data`` beside the repository, or ``$POLARFUSE_SHARED/data``.

    The real recordings from outside the project live there (DESIGN.md, "Data from outside the
    project"); they are never copied into it.
    """
    root = os.environ.get("POLARFUSE_SHARED")
    base = Path(root) if root else Path(__file__).resolve().parent.parent.parent / "shared"
    return base / "data"
