"""One reader thread feeding a bounded queue: how every live source takes items off its wire.

A device sends at its own pace whether or not the consumer keeps up, so each live source (the
LiDAR's UDP port, the camera's frame stream, the V4L2 card) runs one daemon thread that reads
the wire and puts finished items into a queue of ``max_items``. When the consumer lags, the
oldest item is dropped and counted, so what it reads next is fresh (``shared/specs/host-stack.md``
§3.4: a blocking read in a dedicated thread, batches handed over, never one wake-up per packet).

The thread runs the source's ``produce(put, stopping)``: it reads, calls ``put(item)`` per item
and returns when ``stopping()`` is true or its stream ended. Whatever it raises ends the stream and
is raised again by the consumer's :meth:`BoundedReader.get` once the items before it are read:
``DriverError`` and ``ValueError`` as they are, ``OSError`` as ``LinkLost`` naming the URL, any
other exception as ``LinkLost`` too (logged with its traceback: a reader must not die silently).
An error raised after ``stop()`` was asked for is the close itself and is dropped.

Waits are real time (``SYSTEM_CLOCK``) whatever clock the source stamps with: the thread reads
a real wire, which a virtual clock does not speed up, and a wait measured on a clock nobody
advances would never end.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import Generic, TypeVar

from drivers.clock import SYSTEM_CLOCK
from drivers.errors import DeviceTimeout, DriverError, EndOfStream, LinkLost

log = logging.getLogger(__name__)

T = TypeVar("T")

POLL_S = 0.2  # longest single wait, so a stop or a deadline is seen promptly

Produce = Callable[[Callable[[T], None], Callable[[], bool]], None]


class BoundedReader(Generic[T]):
    """Runs ``produce`` on a daemon thread and hands its items to ``get`` through a bounded queue.

    Parameters
    ----------
    produce : ``produce(put, stopping)``, see the module docstring.
    url : what is read, for messages and the thread's name.
    max_items : the queue's size (>= 1); the oldest item goes when it is full.
    timeout_message : ``f(timeout_s)`` -> the text of ``DeviceTimeout`` after the URL (default
        ``"no answer within {timeout_s} s"``), so a source can say what it was waiting for.

    Attributes
    ----------
    items : items put so far (int); dropped : of those, thrown away unread (int).
    """

    def __init__(
        self,
        produce: Produce[T],
        *,
        url: str,
        max_items: int = 16,
        timeout_message: Callable[[float], str] | None = None,
    ) -> None:
        if not isinstance(max_items, int) or max_items < 1:
            raise ValueError(f"max_items={max_items!r}: must be an integer >= 1")
        self.url = url
        self.clock = SYSTEM_CLOCK
        self.items = 0
        self.dropped = 0
        self._produce = produce
        self._timeout_message = timeout_message or (lambda s: f"no answer within {s:g} s")
        self._q: queue.Queue[T] = queue.Queue(maxsize=max_items)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._error: Exception | None = None
        self._thread = threading.Thread(target=self._run, name=f"reader {url}", daemon=True)

    def start(self) -> BoundedReader[T]:
        self._thread.start()
        return self

    @property
    def error(self) -> Exception | None:
        """What ended the stream (None while it runs, or when it ended by ``stop``)."""
        return self._error

    @property
    def done(self) -> bool:
        """True once the thread has ended (its items may still be queued)."""
        return self._done.is_set()

    def stopping(self) -> bool:
        return self._stop.is_set()

    # ------------------------------------------------------------------ thread side
    def put(self, item: T) -> None:
        """Queue ``item``; if the queue is full, drop the oldest first (counted in ``dropped``)."""
        with self._lock:
            self.items += 1
        while True:
            try:
                self._q.put_nowait(item)
                return
            except queue.Full:
                try:
                    self._q.get_nowait()
                except queue.Empty:
                    continue
                with self._lock:
                    self.dropped += 1

    def _run(self) -> None:
        try:
            self._produce(self.put, self._stop.is_set)
        except Exception as exc:
            if self._stop.is_set():
                log.debug("%s: reader ended on close: %s", self.url, exc)
            elif isinstance(exc, DriverError | ValueError):
                log.error("%s: %s", self.url, exc)
                self._error = exc
            elif isinstance(exc, OSError):
                self._error = LinkLost(f"{self.url}: {exc.strerror or exc}")
                log.error("%s", self._error)
            else:
                log.exception("%s: reader stopped", self.url)
                self._error = LinkLost(f"{self.url}: reader stopped: {exc}")
        finally:
            self._done.set()

    # ------------------------------------------------------------------ consumer side
    def get(self, timeout_s: float | None = None) -> T:
        """The next item, waiting up to ``timeout_s`` seconds (None: until one comes or the end).

        Raises
        ------
        DeviceTimeout : none within ``timeout_s`` (the message names the URL).
        EndOfStream : the reader was stopped and its queue is empty.
        Exception : what ended the stream (see the module docstring), once the queue is empty.
        """
        deadline = None if timeout_s is None else self.clock.monotonic_ns() + timeout_s * 1e9
        while True:
            if deadline is None:
                wait_s = POLL_S
            else:
                wait_s = min(POLL_S, (deadline - self.clock.monotonic_ns()) * 1e-9)
            try:
                return self._q.get(timeout=max(wait_s, 0.0))
            except queue.Empty:
                if self._done.is_set() and self._q.empty():
                    raise self._error or EndOfStream(f"{self.url}: source closed") from None
                if deadline is not None and self.clock.monotonic_ns() >= deadline:
                    assert timeout_s is not None
                    msg = f"{self.url}: {self._timeout_message(timeout_s)}"
                    raise DeviceTimeout(msg) from None

    def stop(self, *, join_timeout_s: float = 5 * POLL_S + 1) -> None:
        """Ask the thread to stop and wait for it (not from the thread itself)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=join_timeout_s)
        if not self._thread.is_alive():  # also a thread never started: nothing will come
            self._done.set()

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {"items": self.items, "dropped": self.dropped}
