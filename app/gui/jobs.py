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
        try:
            result = self._fn(*self._args)
        except EXPECTED_ERRORS as exc:
            self.status = JobStatus.FAILED
            log.warning("%s: %s", self.name, exc)
            self._emit(JobDone(self.name, error=str(exc)))
            return
        except Exception as exc:  # a job must always report, never vanish
            self.status = JobStatus.FAILED
            log.exception("%s failed", self.name)
            self._emit(JobDone(self.name, error=f"{type(exc).__name__}: {exc}"))
            return
        self.status = JobStatus.DONE
        self._emit(JobDone(self.name, result=result))
