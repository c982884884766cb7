"""The polarizer controller driver: connect, identify, home, move, stream, calibrate, reconnect.

The device keeps all state (position, target, homed, faults); this driver asks for it and never
trusts its own memory of it across a reconnect. This module holds the device verbs and what the
device's pushed lines mean (status frames, events, banners); tags, retries, the reader thread and
link loss are the engine's (``drivers.polarizer_engine.RequestEngine``), which every verb sends
through. A command whose reply is lost is sent again with the same tag, which is safe because
every command of protocol 1 is absolute and idempotent (``firmware/PROTOCOL.md`` §4: a repeated
``MOVE`` to the running target is accepted with ``dup=1`` and changes nothing).

Over a real port (``SerialLink``) a reader thread takes the device's lines as they come, so the
angle stream and move callbacks run without the caller waiting. Over a link in virtual time
(``sim.controller.VirtualLink``) there is no thread: whoever waits pumps the link, which advances
the bench clock, and ``poll()`` lets bench time pass for streams and callbacks. Angle reports are
stamped on the link's clock (``drivers.polarizer_link.link_clock``).

Example
-------
>>> pol = Polarizer.open("/tmp/ttyPOL", log_path="session/streams/polarizer.jsonl")
>>> pol.home()
>>> reached_deg = pol.move_to(45.0)
"""

from __future__ import annotations

import collections
import itertools
import logging
from collections.abc import Callable, Mapping
from pathlib import Path

from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.errors import DeviceError, DeviceTimeout, DriverError, LinkLost
from drivers.polarizer_engine import RequestEngine
from drivers.polarizer_link import ByteLog, PolarizerLink, SerialLink, find_ports
from drivers.polarizer_protocol import (
    ERRORS_CSV,
    MAX_CAL_ENTRIES,
    PROTOCOL_VERSION,
    USB_PID,
    USB_VID,
    USTEPS_PER_REV,
    Banner,
    Event,
    Message,
    StatusFrame,
    format_angle,
    load_errors,
    move_duration_s,
)
from drivers.polarizer_records import (
    DeviceReset,
    Identity,
    MoveHandle,
    MoveResult,
    MoveStopped,
    Status,
    _DoneCallback,
)
from drivers.types import AngleReport

log = logging.getLogger(__name__)

__all__ = ["DeviceReset", "Identity", "MoveHandle", "MoveResult", "MoveStopped", "Polarizer",
           "Status", "discover"]

class Polarizer:
    """A connected polarizer controller.

    Parameters
    ----------
    link : the transport (``SerialLink``, or the sim's ``VirtualLink``).
    byte_log : where every byte both ways is recorded (``streams/polarizer.jsonl``); None for none.
    reopen : makes a new link to the same device, for ``reconnect()``; None: reconnect needs one.
    timeout_s : how long a command waits for its reply before it is sent again, seconds.
    retries : how many times an unanswered command is sent again (same tag) before
        ``DeviceTimeout``.
    errors_csv : the error table that puts ``err:N`` into words.

    Use ``Polarizer.open(port)`` for hardware or ``Polarizer.from_transport(link)``; both connect.
    """

    def __init__(
        self,
        link: PolarizerLink,
        *,
        byte_log: ByteLog | None = None,
        reopen: Callable[[], PolarizerLink] | None = None,
        timeout_s: float = 0.5,
        retries: int = 2,
        errors_csv: str | Path = ERRORS_CSV,
    ) -> None:
        self._engine = RequestEngine(
            link, on_message=self._on_message, on_lost=self._on_lost,
            errors=load_errors(errors_csv), byte_log=byte_log, timeout_s=timeout_s,
            retries=retries,
        )  # fmt: skip
        self._cv = self._engine.cv
        self._reopen = reopen
        self._move: MoveHandle | None = None
        self._homing: list[Event | DriverError] | None = None
        self._banners: list[Banner] = []
        self.identity: Identity | None = None
        self.last_status: Status | None = None
        self.last_settings: dict[str, float] = {}
        self.reset_seen = False
        self._reports: collections.deque[AngleReport] = collections.deque(maxlen=1024)
        self._angle_callbacks: list[Callable[[AngleReport], None]] = []
        self._connecting = False
        self._stream_hz = 0

    @property
    def link(self) -> PolarizerLink:
        """The transport (it can be swapped between sessions, e.g. by ``reconnect``)."""
        return self._engine.link

    @link.setter
    def link(self, link: PolarizerLink) -> None:
        self._engine.link = link

    @property
    def clock(self) -> Clock:
        """The link's clock: what reports are stamped on and waits measured on."""
        return self._engine.clock

    @property
    def byte_log(self) -> ByteLog | None:
        return self._engine.byte_log

    @property
    def _tags(self) -> itertools.count[int]:
        return self._engine.tags

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_transport(cls, link: PolarizerLink, **kwargs: object) -> Polarizer:
        """Connect over an open transport (the same keyword options as the constructor)."""
        pol = cls(link, **kwargs)  # type: ignore[arg-type]
        pol.connect()
        return pol

    @classmethod
    def open(
        cls,
        port: str | None = None,
        *,
        serial_number: str | None = None,
        log_path: str | Path | None = None,
        timeout_s: float = 0.5,
        retries: int = 2,
        clock: Clock = SYSTEM_CLOCK,
    ) -> Polarizer:
        """Open the controller at ``port``, or find it by USB VID:PID (and serial number).

        ``clock`` is the link's (and the byte log's) clock.

        Raises ``DriverError`` naming the USB ids when no port is given and none is found, and
        ``LinkLost``/``DeviceTimeout`` naming the port when it does not open or answer.
        """
        path = port or discover(serial_number=serial_number)
        byte_log = ByteLog(log_path, clock=clock) if log_path is not None else None

        def reopen() -> PolarizerLink:
            # A given path is stable (a /dev/serial/by-id name, the sim's --link); a
            # discovered one can come back under another name, so look it up again.
            again = port or discover(serial_number=serial_number or _serial_of(pol))
            return SerialLink(again, clock=clock)

        pol = cls(SerialLink(path, clock=clock), byte_log=byte_log, reopen=reopen,
                  timeout_s=timeout_s, retries=retries)
        try:
            pol.connect()
        except DriverError:
            pol.close()
            raise
        return pol

    @property
    def port(self) -> str:
        return self.link.port

    # ------------------------------------------------------------------ connection
    def connect(self) -> Identity:
        """The connect routine (PROTOCOL.md §7): end any partial line, HELLO, then STATUS.

        Sets ``identity`` and ``last_status`` from the device, and ``reset_seen`` when the banner
        shows the device reset since the last identity this object saw.
        """
        previous = self.identity
        with self._cv:
            self._banners.clear()
        self._engine.begin()
        self._connecting = True
        try:
            self._engine.send_raw(b"\n")
            self._engine.command("HELLO")
        finally:
            self._connecting = False
        with self._cv:
            if not self._banners:
                raise DeviceTimeout(f"{self.port}: HELLO answered without a banner")
            banner = self._banners[-1]
        if banner.protocol != PROTOCOL_VERSION:
            raise DriverError(
                f"{self.port}: device speaks protocol {banner.protocol}, "
                f"this driver {PROTOCOL_VERSION}"
            )
        self.identity = Identity(
            banner.firmware, banner.protocol, banner.serial, banner.boot_count, banner.up_ms
        )
        self.reset_seen = previous is not None and _was_reset(previous, banner)
        if self.reset_seen:
            log.warning("%s: device reset since last seen (boot %d -> %d)", self.port,
                        previous.boot_count if previous else -1, banner.boot_count)
        self.status()
        self.last_settings = self.settings()
        return self.identity

    def reconnect(self, link: PolarizerLink | None = None, *, timeout_s: float = 5.0) -> Identity:
        """Close the link, open it again (``link`` or the ``reopen`` factory, retried for
        ``timeout_s``) and read the device's state back from the device: ``identity``,
        ``last_status`` and ``reset_seen`` (the device reset since it was last seen). A stream
        asked for before is asked for again.
        """
        old = self.link
        self._engine.stop_reader()
        old.close()
        if link is None:
            if self._reopen is None:
                raise LinkLost(f"{old.port}: cannot reconnect: no way to reopen the link")
            link = self._open_again(timeout_s)
        self.link = link
        ident = self.connect()
        if self._stream_hz:  # HELLO starts every session quiet; the stream is the host's wish
            self.stream(self._stream_hz)
        return ident

    def _open_again(self, timeout_s: float) -> PolarizerLink:
        assert self._reopen is not None
        clock = self.clock
        deadline = clock.monotonic_ns() * 1e-9 + timeout_s
        delay_s = 0.05
        while True:
            try:
                return self._reopen()
            except DriverError:
                if clock.monotonic_ns() * 1e-9 + delay_s > deadline:
                    raise
                clock.sleep(delay_s)
                delay_s = min(2 * delay_s, 0.5)

    def close(self) -> None:
        """Close the link and the byte log. The device keeps running whatever it was doing."""
        self._engine.closing = True
        self._engine.stop_reader()
        self.link.close()
        if self.byte_log is not None:
            self.byte_log.close()

    def __enter__(self) -> Polarizer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ commands
    def identify(self) -> Identity:
        """``VERSION``: the firmware, protocol, USB serial and boot count."""
        reply = self._engine.command("VERSION")
        f = reply.fields
        up = self.identity.up_ms if self.identity else 0
        self.identity = Identity(f["fw"], int(f["proto"]), f["serial"], int(f["boot"]), up)
        return self.identity

    def status(self) -> Status:
        """``STATUS``: the device's state now (also kept as ``last_status``)."""
        reply = self._engine.command("STATUS")
        if reply.frame is None:
            raise DriverError(f"{self.port}: STATUS reply without a status frame")
        with self._cv:
            self.last_status = self._status_from(reply.frame)
            return self.last_status

    def home(self, *, timeout_s: float = 40.0) -> Status:
        """``HOME`` and wait for ``[EV:HOMED]`` (two revolutions at 45°/s take 16 s).

        Raises ``DeviceError`` on a homing fault and ``MoveStopped`` when it was stopped.
        """
        with self._cv:
            self._homing = []
        try:
            self._engine.command("HOME")
            homing = self._homing
            self._engine.wait(lambda: bool(homing), timeout_s, "homing")
            outcome = homing[0]
        finally:
            with self._cv:
                self._homing = None
        if isinstance(outcome, DriverError):
            raise outcome
        return self.status()

    def start_move(self, deg: float, *, on_done: _DoneCallback | None = None) -> MoveHandle:
        """``MOVE deg`` and return at once; ``on_done(handle)`` runs when it ends.

        On a real port ``on_done`` runs on the reader thread; over a virtual-time link it runs
        inside whichever later call pumps the link (``poll()``, a wait). Either way it may send
        commands, e.g. start the next move.
        """
        text = format_angle(deg, name="deg")
        handle = MoveHandle(float(text), text, on_done=on_done)
        handle._waiter = self._wait_move
        with self._cv:
            previous = self._move
            self._move = handle
        handle.started_s = self._engine.monotonic_s()
        try:
            reply = self._engine.command(f"MOVE {text}")
        except DriverError:
            with self._cv:
                self._move = previous if previous is not None and not previous.done else None
            raise
        if reply.fields.get("dup") == "1":
            if previous is not None and not previous.done:
                with self._cv:  # the device kept the running move: so does the driver
                    self._move = previous
                return previous
            # The first reply was lost and this is its retry: the move's length is unknown
            # here, but none is longer than half a turn (the device takes the shorter way).
            handle.planned_us = round(self._move_duration_s(USTEPS_PER_REV // 2) * 1e6)
            return handle
        handle.distance_usteps = int(reply.fields.get("steps", "0"))
        handle.planned_us = int(reply.fields.get("us", "0"))
        log.info("%s: moving to %s (%d µsteps, %.3f s planned)", self.port, text,
                 handle.distance_usteps, handle.planned_us * 1e-6)  # fmt: skip
        return handle

    def _move_duration_s(self, distance_usteps: int) -> float:
        s = self.last_settings or self.settings()
        return move_duration_s(distance_usteps, vmax=s["vmax"], amax=s["amax"])

    def move_to(self, deg: float, *, timeout_s: float | None = None) -> float:
        """Move to ``deg`` in [0, 360) and return the angle reached (the device's calibrated
        angle, degrees). Waits the planned duration + 1 s unless ``timeout_s`` is given."""
        return self.start_move(deg).wait(timeout_s).reached_deg

    def stop(self) -> None:
        """``STOP``: decelerate now; a running move ends with ``MoveStopped``."""
        self._engine.command("STOP")

    def stream(self, hz: int) -> int:
        """``STREAM hz`` (0–50, 0 = off): status frames become ``AngleReport``s; returns N."""
        if not isinstance(hz, int) or not 0 <= hz <= 50:
            raise ValueError(f"hz: {hz!r} is not an integer in 0..50")
        self._stream_hz = int(self._engine.command(f"STREAM {hz}").fields["hz"])
        return self._stream_hz

    def on_angle(self, callback: Callable[[AngleReport], None]) -> None:
        """Call ``callback(report)`` for every status frame that arrives (``deg`` is NaN while
        the device is not homed; on a real port the call comes from the reader thread)."""
        with self._cv:
            self._angle_callbacks.append(callback)

    def reports(self) -> list[AngleReport]:
        """The ``AngleReport``s received since the last call (at most the last 1024)."""
        with self._cv:
            out = list(self._reports)
            self._reports.clear()
            return out

    def poll(self, duration_s: float) -> None:
        """Let ``duration_s`` pass on the link's clock while taking the device's lines."""
        self._engine.poll(duration_s)

    def settings(self) -> dict[str, float]:
        """``GET``: vmax (µsteps/s), amax (µsteps/s²), vhome (µsteps/s), zero (deg), ncal."""
        return {k: float(v) for k, v in self._engine.command("GET").fields.items()}

    def set_setting(self, key: str, value: float) -> float:
        """``SET key value``: returns the value now in force."""
        if key not in ("vmax", "amax", "vhome", "zero"):
            raise ValueError(f"key: {key!r} is not one of vmax, amax, vhome, zero")
        text = f"{value:.3f}" if key == "zero" else str(int(value))
        now = float(self._engine.command(f"SET {key} {text}").fields[key])
        self.last_settings[key] = now
        return now

    def calibration(self) -> dict[float, float]:
        """``GET CAL``: the correction table, target degrees → correction degrees."""
        reply = self._engine.command("GET CAL")
        table = {}
        for word in reply.words:
            if ":" in word:
                target, corr = word.split(":", 1)
                table[float(target)] = float(corr)
        return table

    def set_calibration(self, table: Mapping[float, float], *, save: bool = False) -> None:
        """Replace the correction table (``CLEAR CAL``, then ``SET CAL T C`` per entry).

        Raises ``ValueError`` (before anything is sent) for more than 8 entries or a correction
        outside −5…5°.
        """
        entries = [(format_angle(t, name="target"), float(c)) for t, c in table.items()]
        if len(entries) > MAX_CAL_ENTRIES:
            # Checked before CLEAR CAL: the device would take the first 8 and refuse the rest,
            # leaving a table that is neither the old one nor the new.
            raise ValueError(f"table: {len(entries)} entries, the device holds {MAX_CAL_ENTRIES}")
        for _, corr in entries:
            if not -5.0 <= corr <= 5.0:
                raise ValueError(f"correction: {corr!r} is not in -5..5 degrees")
        self._engine.command("CLEAR CAL")
        for target, corr in entries:
            self._engine.command(f"SET CAL {target} {corr:.3f}")
        if save:
            self.save()

    def save(self) -> None:
        """``SAVE``: settings and the correction table into flash."""
        self._engine.command("SAVE", timeout_s=2.0)

    def clear_error(self) -> None:
        self._engine.command("CLEAR ERR")

    # ------------------------------------------------------------------ what the device says
    def _wait_move(self, move: MoveHandle, timeout_s: float) -> None:
        try:
            self._engine.wait(lambda: move.done, timeout_s, f"move to {move.target_text}")
        except DeviceTimeout as exc:
            raise DeviceTimeout(self._unfinished(move, timeout_s)) from exc

    def _unfinished(self, move: MoveHandle, timeout_s: float) -> str:
        """What the device said about a move that outlasted its wait: it accepted it, and where
        it is now (asked again; the last report if it does not answer)."""
        planned = (f" ({move.distance_usteps} µsteps, {move.planned_us * 1e-6:.2f} s planned)"
                   if move.planned_us else "")  # fmt: skip
        try:
            st: Status | None = self.status()
        except DriverError:
            st = self.last_status
        if st is None:
            now = "then said nothing more"
        else:
            where = "an unknown angle" if st.deg is None else f"{st.deg:.3f} deg"
            now = (f"reports {'moving' if st.moving else 'stopped'} at {where}"
                   + ("; it keeps moving ('polarizer stop' stops it)" if st.moving else ""))
        return (f"{self.port}: move to {move.target_text} not done in {timeout_s:g} s: the device "
                f"accepted it{planned} and {now}")

    def _on_message(self, msg: Message) -> list[Callable[[], None]]:
        if isinstance(msg, StatusFrame):
            return self._on_frame(msg)
        if isinstance(msg, Event):
            return self._on_event(msg)
        if isinstance(msg, Banner):
            return self._on_banner(msg)
        return []

    def _on_frame(self, frame: StatusFrame) -> list[Callable[[], None]]:
        self.last_status = self._status_from(frame)
        report = AngleReport(
            deg=float("nan") if frame.deg is None else frame.deg,
            moving=frame.moving,
            t_ns=self.clock.time_ns(),
            device_ms=frame.device_ms,
        )
        self._reports.append(report)
        return [lambda cb=cb: cb(report) for cb in self._angle_callbacks]  # type: ignore[misc]

    def _on_event(self, ev: Event) -> list[Callable[[], None]]:
        move = self._move
        if ev.kind == "HOMED" and self._homing is not None:
            self._homing.append(ev)
        elif ev.kind in ("STOPPED", "FAULT") and self._homing is not None:
            self._homing.append(self._event_error(ev, "homing"))
        if move is None or move.done:
            return []
        if ev.kind == "DONE" and ev.fields.get("tgt") == move.target_text:
            reached = ev.angle("deg")
            move.result = MoveResult(
                target_deg=move.target_deg,
                reached_deg=float("nan") if reached is None else reached,
                device_us=int(ev.fields.get("us", "0")),
                elapsed_s=self._engine.monotonic_s() - move.started_s,
                distance_usteps=move.distance_usteps,
                device_ms=ev.device_ms,
            )
        elif ev.kind in ("STOPPED", "FAULT"):
            move.error = self._event_error(ev, f"move to {move.target_text}")
        else:
            return []
        done_cb = move.on_done
        return [lambda: done_cb(move)] if done_cb is not None else []

    def _event_error(self, ev: Event, what: str) -> DriverError:
        if ev.kind == "FAULT":
            code = int(ev.fields.get("code", "0"))
            return DeviceError(code, self._engine.error_text(code), where=f"{self.port}: {what}")
        return MoveStopped(f"{self.port}: {what} stopped at {ev.fields.get('deg', '?')} deg")

    def _on_banner(self, banner: Banner) -> list[Callable[[], None]]:
        self._banners.append(banner)
        known = self.identity
        # During connect() the banner answers HELLO; any other one means the MCU restarted.
        if not self._connecting and known is not None and _was_reset(known, banner):
            self.reset_seen = True
            exc = DeviceReset(
                f"{self.port}: device reset (boot {known.boot_count} -> {banner.boot_count}); "
                "position lost, HOME again"
            )
            self._on_lost(exc)
            self._engine.fail(exc)
        return []

    def _fail_move(self, exc: DriverError) -> None:
        move = self._move
        if move is not None and not move.done:
            move.error = exc

    def _status_from(self, frame: StatusFrame) -> Status:
        text = self._engine.error_text(frame.error_code) if frame.error_code else ""
        return Status(**vars(frame), error_text=text)

    def _on_lost(self, exc: LinkLost) -> None:
        """The link is gone (or the device reset): what waits on the device fails with ``exc``."""
        self._fail_move(exc)
        if self._homing is not None:
            self._homing.append(exc)


def _was_reset(known: Identity, banner: Banner) -> bool:
    return banner.boot_count != known.boot_count or banner.up_ms < known.up_ms


def _serial_of(pol: Polarizer) -> str | None:
    return pol.identity.serial if pol.identity else None


def discover(*, serial_number: str | None = None) -> str:
    """The tty of the controller (USB 1209:0001, and ``serial_number`` if given).

    Raises ``DriverError`` when none or more than one is found.
    """
    ports = find_ports(vid=USB_VID, pid=USB_PID, serial_number=serial_number)
    ids = f"USB {USB_VID:04X}:{USB_PID:04X}" + (f" serial {serial_number}" if serial_number else "")
    if not ports:
        raise DriverError(f"no polarizer controller found ({ids}); give --port")
    if len(ports) > 1:
        raise DriverError(f"several polarizer controllers ({ids}): {', '.join(ports)}; give --port")
    return ports[0]
