"""The polarizer's request/reply engine: tags, retries, the reader thread, link loss.

This is the transport-facing half of the driver, as Klipper's ``serialhdl`` stands apart from the
commands it carries: it knows lines, tags and replies, never what a command means. The device
verbs (``drivers.polarizer.Polarizer``) sit on top and get every non-reply line (status frames,
events, banners) through one handler.

Every command goes out as ``@TAG COMMAND``; the reply carrying that tag completes it, and a late
reply to a tag no longer waited for is dropped. A command whose reply does not come within
``timeout_s`` is sent again with the same tag, ``retries`` times; protocol 1 makes every command
absolute and idempotent (``firmware/PROTOCOL.md`` §4), so a repeat is safe.

Over a real port a reader thread takes the device's lines as they come. Over a link in virtual time
(``link.virtual_time``) there is no thread: whoever waits pumps the link, which advances bench time.
Time is the link's clock (:func:`drivers.polarizer_link.link_clock`): deadlines on its monotonic
clock, stamps on its wall clock.
"""

from __future__ import annotations

import itertools
import logging
import threading
from collections.abc import Callable

from drivers.clock import Clock
from drivers.errors import DeviceError, DeviceTimeout, LinkLost
from drivers.polarizer_link import ByteLog, PolarizerLink, link_clock
from drivers.polarizer_protocol import (
    ErrorCode,
    LineSplitter,
    Message,
    Reply,
    format_command,
    parse_line,
)

log = logging.getLogger(__name__)

PUMP_S = 0.05  # longest single read while waiting, so link loss and deadlines are seen promptly

# The handler of a non-reply line; it runs under the engine's lock and returns the callbacks to
# run once the lock is released (a callback may send a command).
MessageHandler = Callable[[Message], list[Callable[[], None]]]


class RequestEngine:
    """Tagged commands and their replies over one :class:`PolarizerLink`.

    Parameters
    ----------
    link : the transport.
    on_message : the handler for status frames, events and banners (see ``MessageHandler``).
    on_lost : called under the lock with each ``LinkLost`` the link raises, so the verbs can fail
        what is waiting on the device.
    errors : the device's error table (``errors.csv``), to put ``err:N`` into words.
    byte_log : where every byte both ways is recorded, stamped on the link's clock.
    timeout_s : how long a command waits for its reply before it is sent again, seconds.
    retries : how many times an unanswered command is sent again (same tag).
    """

    def __init__(
        self,
        link: PolarizerLink,
        *,
        on_message: MessageHandler,
        on_lost: Callable[[LinkLost], None],
        errors: dict[int, ErrorCode],
        byte_log: ByteLog | None = None,
        timeout_s: float = 0.5,
        retries: int = 2,
    ) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s: {timeout_s!r} must be > 0")
        if retries < 0:
            raise ValueError(f"retries: {retries!r} must be >= 0")
        self.link = link
        self.byte_log = byte_log
        self.timeout_s = timeout_s
        self.retries = retries
        self.errors = errors
        self.cv = threading.Condition(threading.RLock())
        self.tags = itertools.count(1)
        self._on_message = on_message
        self._on_lost = on_lost
        self._splitter = LineSplitter()
        self._replies: dict[int, Reply | None] = {}
        self._lost: LinkLost | None = None
        self._thread: threading.Thread | None = None
        self.closing = False

    @property
    def link(self) -> PolarizerLink:
        return self._link

    @link.setter
    def link(self, link: PolarizerLink) -> None:
        self._link = link
        self.clock: Clock = link_clock(link)

    @property
    def port(self) -> str:
        return self._link.port

    def monotonic_s(self) -> float:
        """The link's monotonic clock, seconds."""
        return self.clock.monotonic_ns() * 1e-9

    # ------------------------------------------------------------------ session
    def begin(self) -> None:
        """Start a session on the current link: forget loss and partial lines, start reading."""
        with self.cv:
            self._lost = None
            self._splitter.reset()
        if not self._link.virtual_time and self._thread is None:
            self._thread = threading.Thread(
                target=self._reader, name=f"polarizer {self.port}", daemon=True
            )
            self._thread.start()

    def stop_reader(self) -> None:
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2 * PUMP_S + 1.0)

    def fail(self, exc: LinkLost) -> None:
        """Mark the link lost (a reset seen in a banner counts): every wait raises ``exc``."""
        with self.cv:
            self._lost = exc

    # ------------------------------------------------------------------ sending
    def send_raw(self, data: bytes) -> None:
        self.raise_if_lost()
        if self.byte_log is not None:
            self.byte_log.record("tx", data, t_ns=self.clock.time_ns())
        try:
            self._link.write(data)
        except LinkLost as exc:
            self._set_lost(exc)
            raise

    def command(self, command: str, *, timeout_s: float | None = None) -> Reply:
        """Send one tagged line and wait for its reply, resending it (same tag) on silence.

        Raises
        ------
        DeviceTimeout : no reply after every send (the message counts them).
        DeviceError : the device answered ``err:N`` (the message has its words from errors.csv).
        LinkLost : the link went away meanwhile.
        """
        tag = next(self.tags) % 1_000_000_000
        line = format_command(command, tag=tag)
        wait_s = timeout_s or self.timeout_s
        with self.cv:
            self._replies[tag] = None
        try:
            for attempt in range(self.retries + 1):
                if attempt:
                    log.info("%s: no reply to %r, sending it again", self.port, command)
                self.send_raw(line)
                try:
                    self.wait(lambda: self._replies.get(tag) is not None, wait_s, command)
                    break
                except DeviceTimeout as exc:
                    if attempt == self.retries:
                        raise DeviceTimeout(
                            f"{self.port}: no answer to {command} "
                            f"(sent {attempt + 1} times, {wait_s:g} s each)"
                        ) from exc
            with self.cv:
                reply = self._replies[tag]
        finally:
            with self.cv:
                self._replies.pop(tag, None)
        assert reply is not None
        if not reply.ok:
            raise DeviceError(reply.code, self.error_text(reply.code, reply.text),
                              where=f"{self.port}: {command}")  # fmt: skip
        return reply

    def error_text(self, code: int, fallback: str = "") -> str:
        entry = self.errors.get(code)
        return entry.text if entry else (fallback or "unknown error")

    # ------------------------------------------------------------------ waiting
    def wait(
        self,
        done: Callable[[], bool],
        timeout_s: float,
        what: str,
        *,
        timeout_text: Callable[[], str] | None = None,
    ) -> None:
        """Take the device's lines until ``done()`` or ``timeout_s`` on the link's clock.

        Raises ``DeviceTimeout`` ("no answer to WHAT in S s", or ``timeout_text()`` when given,
        so a caller can say what the device did say) and ``LinkLost``.
        """
        deadline = self.monotonic_s() + timeout_s
        with self.cv:
            while not done():
                self.raise_if_lost()
                remaining = deadline - self.monotonic_s()
                if remaining <= 0:
                    text = timeout_text() if timeout_text else f"no answer to {what}"
                    raise DeviceTimeout(f"{self.port}: {text} in {timeout_s:g} s")
                if self.reads_here():
                    self._pump(min(remaining, PUMP_S))
                else:
                    self.cv.wait(min(remaining, PUMP_S))

    def poll(self, duration_s: float) -> None:
        """Let ``duration_s`` pass on the link's clock while taking the device's lines."""
        deadline = self.monotonic_s() + duration_s
        while (remaining := deadline - self.monotonic_s()) > 0:
            if self.reads_here():
                self._pump(min(remaining, PUMP_S))
            else:
                self.clock.sleep(min(remaining, PUMP_S))
            self.raise_if_lost()

    def reads_here(self) -> bool:
        """Whether the calling thread must read the link itself: there is no reader thread, or
        it is the reader thread (a callback sending a command), which waiting would deadlock."""
        return self._thread is None or self._thread is threading.current_thread()

    # ------------------------------------------------------------------ receiving
    def _pump(self, timeout_s: float) -> None:
        try:
            data = self._link.read(timeout_s)
        except LinkLost as exc:
            self._set_lost(exc)
            raise
        self._take(data)

    def _reader(self) -> None:
        link = self._link
        while self._thread is threading.current_thread():
            try:
                data = link.read(PUMP_S)
            except LinkLost as exc:
                if self._thread is threading.current_thread() and not self.closing:
                    self._set_lost(exc)
                return
            self._take(data)

    def _take(self, data: bytes) -> None:
        if not data:
            return
        if self.byte_log is not None:
            self.byte_log.record("rx", data, t_ns=self.clock.time_ns())
        callbacks: list[Callable[[], None]] = []
        with self.cv:
            for line in self._splitter.feed(data):
                try:
                    msg = parse_line(line)
                except ValueError:
                    log.warning("%s: ignoring device line %r", self.port, line)
                    continue
                if isinstance(msg, Reply):
                    self._on_reply(msg)
                else:
                    callbacks.extend(self._on_message(msg))
            self.cv.notify_all()
        for cb in callbacks:  # outside the lock: a callback may call back into the driver
            try:
                cb()
            except Exception:
                # A caller's callback that raises must not take the reader thread with it: every
                # later reply would go unread and each command time out, the cause unseen.
                log.exception("%s: an angle or move callback raised; ignored", self.port)

    def _on_reply(self, msg: Reply) -> None:
        if msg.tag is not None and msg.tag in self._replies:
            if self._replies[msg.tag] is None:  # a second reply to a resent line is dropped
                self._replies[msg.tag] = msg
        else:
            log.debug("%s: dropping reply to no pending request: %r", self.port, msg)

    def _set_lost(self, exc: LinkLost) -> None:
        with self.cv:
            if self._lost is None:
                self._lost = exc
            self._on_lost(exc)
            self.cv.notify_all()

    def raise_if_lost(self) -> None:
        lost = self._lost
        if lost is not None:
            raise lost
