"""Long work off the GUI thread: a :class:`Job` runs one call on a thread of its own and reports
a :class:`JobDone` through ``emit`` (the bridge), success or failure. No Qt here."""

from __future__ import annotations

import enum
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

EXPECTED_ERRORS = (ValueError, OSError, RuntimeError)  # bad input, I/O, DriverError
# The start-up job that loads (on a machine's first run, compiles) the numba kernels; what must
# not compile while it runs (a capture) waits for its JobDone.
WARM = "compile the numba kernels"


class JobStatus(enum.Enum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


@dataclass(frozen=True)
class JobDone:
    """``name`` finished: ``result`` when ``error`` is "", else the error in one line."""

    name: str
    result: Any = None
    error: str = ""

    @property
    def ok(self) -> bool:
        return not self.error


class Job:
    """``fn(*args)`` on a daemon thread; ``emit(JobDone)`` when it returns or raises."""

    def __init__(self, name: str, fn: Callable[..., Any], *args: Any,
                 emit: Callable[[object], None]) -> None:
        self.name = name
        self.status = JobStatus.QUEUED
        self._fn, self._args, self._emit = fn, args, emit
        self._thread = threading.Thread(target=self._run, name=f"job {name}", daemon=True)

    def start(self) -> Job:
        self._thread.start()
        return self

    def join(self, timeout_s: float | None = None) -> None:
        self._thread.join(timeout_s)

    def _run(self) -> None:
        self.status = JobStatus.RUNNING
        self.status = run_reporting(self.name, self._fn, *self._args, emit=self._emit)


def run_reporting(name: str, fn: Callable[..., Any], *args: Any,
                  emit: Callable[[object], None]) -> JobStatus:
    """``fn(*args)`` here, on the caller's thread; ``emit(JobDone)`` when it returns or raises
    (what a :class:`Job` runs, for a thread of the caller's own)."""
    try:
        result = fn(*args)
    except EXPECTED_ERRORS as exc:
        log.warning("%s: %s", name, exc)
        emit(JobDone(name, error=str(exc)))
        return JobStatus.FAILED
    except Exception as exc:  # a job must always report, never vanish
        log.exception("%s failed", name)
        emit(JobDone(name, error=f"{type(exc).__name__}: {exc}"))
        return JobStatus.FAILED
    emit(JobDone(name, result=result))
    return JobStatus.DONE
