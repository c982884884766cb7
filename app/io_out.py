"""The output policy of the fusion commands, worded for the option that named the file: an
existing output refused unless ``--overwrite`` (:func:`drivers.fileio.check_output`), and any
failure to write (full disk, read-only folder, a file where a folder must be) one usage error
naming the option and the final path, never a temporary file or a traceback."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from app.common import UsageError
from drivers.fileio import OutputError, check_output


def refuse_existing(option: str, paths: Iterable[Path], *, overwrite: bool) -> None:
    """Raise a :class:`UsageError` naming ``option`` when any of ``paths`` exists (or is a
    folder) and ``overwrite`` is false."""
    for path in paths:
        try:
            check_output(path, overwrite=overwrite)
        except OutputError as exc:
            raise UsageError(f"{option} {exc}") from None


@contextmanager
def writing(option: str, path: Path) -> Iterator[None]:
    """Turn a failure to write ``path`` inside the block into a usage error naming ``option``."""
    try:
        yield
    except OutputError as exc:
        raise UsageError(f"{option} {exc}") from None
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot write ({exc.strerror or exc})") from None
