"""The capture sequence: one controller for the real bench, the live sim, a replay and virtual time.

Sequence (issue "Acquisition", DESIGN.md "Threads and time"): identify the polarizer controller →
home it if it is not homed → (optionally a dark capture) → for each angle 0/45/90/135° (the move
to 0° is sent even when already there): move, wait for the device's ``DONE`` → keep the frames
whose exposure starts at or after the move's end + settle → average N → next angle. Every frame
delivered from the first move on goes to ``streams/camera`` with its verdict; the LiDAR records
throughout, and the frames whose host time falls inside the sequence make ``capture/cloud.ply``.

**One clock.** The controller reads time only from the ``Clock`` of its :class:`BenchDevices`
(the system clock on hardware, the bench clock of ``sim.vtime`` in virtual time), and every
source stamps on that clock too, so "the move ended" and "this frame's exposure began" compare
directly.

**Frame selection** (:func:`frame_verdict`) is a pure function of recorded timestamps and the
settings: the frame's arrival time minus the camera timing model's delivery latency and exposure
gives its exposure start; the move's end is the device's own stamp in its ``DONE`` (``t=``)
mapped to host time through the clock offset measured at connect (``app.device_clock``; an
upper bound of the true end), not the time the host read the line, so the decision is the same
in a recording and in its replay however loaded the host is. Frames that arrive while the move
runs are held until its ``DONE`` is in, then judged. Nothing a real card cannot send (the sim's
true angles, its ``moving`` flag) is read. :func:`select_frames` replays the decision offline from
a session's index and moves.

**Faults.** A polarizer unplug or MCU reset mid-capture (``LinkLost``, ``DeviceReset``, a
timeout, ``not homed``) → reconnect, home again when the device says it is not homed, and resume
at the angle in progress (its frames are taken again). Camera sequence gaps are counted and made
up by later frames; LiDAR loss is counted. Free disk is checked against the expected size first.
An interrupt (Ctrl-C, ``stop()``) or a failure finalises the session as incomplete: every stream
closed and listed, the manifest saying what was interrupted.

Model (pymeasure style, STYLE.md): settings in :class:`CaptureSettings`, ``run()`` /
``should_stop()`` / ``stop()``, a :class:`Status`, and :class:`CaptureEvent`s to ``on_event``
(the CLI's progress bar; the GUI's Qt signals through one adapter). No Qt here.
"""

from __future__ import annotations

import contextlib
import enum
import hashlib
import logging
import shutil
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.device_clock import DeviceClock, measure
from drivers.clock import Clock
from drivers.errors import DeviceError, DeviceTimeout, DriverError, LinkLost
from drivers.fileio import atomic_write_bytes
from drivers.ml30s.calibration import AngleTable, load_calibration
from drivers.polarizer import MoveHandle, MoveResult, MoveStopped, Polarizer
from drivers.polarizer_link import ByteLog, PolarizerLink
from drivers.polarizer_protocol import DEG_PER_USTEP, NOMINAL_ANGLES_DEG, move_duration_s
from drivers.session import SessionWriter
from drivers.types import Frame, FrameSource, LidarFrame
from fusion.polarization import frame_mean

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

MAX_FRAMES_PER_ANGLE = 500  # 500 × 720 × 576 B = 207 MB of kept frames held for one mean
INDEX = "streams/camera/index.csv"
INDEX_HEADER = "seq,t_ns,angle_start_deg,angle_end_deg,moving,verdict,file"
_NOT_HOMED = 9  # firmware/errors.csv: "not homed"
_PNG_LEVEL = 0  # stored PNG, unfiltered: 0.6 ms a frame here (6.5 ms with the row filters that
# compress nothing at level 0; 21 ms at level 1), for 34 % more bytes than level 1
_CLOCK_SLACK_NS = 5_000_000_000  # a DONE's mapped stamp this far outside [sent, read]: not used
_LIST_EVERY_S = 0.5  # longest a written frame waits to be listed in the manifest


class CaptureError(DriverError):
    """A device failed and reconnecting did not cure it; ``device`` names which."""

    def __init__(self, device: str, message: str) -> None:
        self.device = device
        super().__init__(f"{device}: {message}")


class Stopped(Exception):
    """Raised inside the sequence when ``should_stop()`` turned true."""


class Status(enum.Enum):
    QUEUED = "queued"
    RUNNING = "running"
    FINISHED = "finished"
    ABORTED = "aborted"
    FAILED = "failed"


@dataclass(frozen=True)
class CameraTiming:
    """When a frame was exposed, from when it arrived (physics.md §1.7, §5.3).

    exposure_s : the frame's exposure, both fields (interlaced PAL: 2 × 20 ms).
    latency_s : delivery latency, from the end of the exposure to the frame's timestamp; a model
        longer than the truth only drops frames, one shorter could keep a frame exposed while
        the shaft still moved.
    field_order : "top-first" (even rows first, the PAL default) or "bottom-first".
    frame_period_s : time between frames.
    size_px : (width, height) of a frame, for the expected session size.
    """

    exposure_s: float = 0.040
    latency_s: float = 0.012
    field_order: str = "top-first"
    frame_period_s: float = 0.040
    size_px: tuple[int, int] = (720, 576)

    def __post_init__(self) -> None:
        if self.field_order not in ("top-first", "bottom-first"):
            raise ValueError(f"field_order: {self.field_order!r} is not one of "
                             "'top-first', 'bottom-first'")
        for name in ("exposure_s", "frame_period_s"):
            if not 0 < getattr(self, name) <= 10:
                raise ValueError(f"{name}: {getattr(self, name)!r} must be in (0, 10] s")
        if not 0 <= self.latency_s <= 10:
            raise ValueError(f"latency_s: {self.latency_s!r} must be in [0, 10] s")

    def exposure_start_ns(self, t_ns: int) -> int:
        """Host time the exposure of a frame stamped ``t_ns`` began, ns."""
        return int(t_ns) - round((self.latency_s + self.exposure_s) * 1e9)


@dataclass(frozen=True)
class CaptureSettings:
    """What a capture does; every field is recorded in the manifest's ``settings.capture``.

    angles_deg : polarizer angles, in order, degrees in [0, 360).
    frames_per_angle : still frames averaged into each ``capture/Innn.tiff``.
    settle_s : frames exposed within this long after a move ends are not kept (physics.md §5.4).
    lidar_frames : at most this many LiDAR frames from inside the sequence go into the cloud
        (None: all of them).
    dark_frames : frames of a dark capture (lens capped, or the sim's light off) before the
        sequence; 0: none.
    timing : the camera's timing model.
    frame_timeout_s : longest wait for a camera frame before the camera counts as lost.
    move_margin_s : allowed beyond a move's planned duration before it is a timeout.
    home_timeout_s : longest homing.
    reconnect_timeout_s : how long one reconnect keeps trying to reopen a link.
    max_recoveries : reconnects allowed in one capture before it fails.
    poll_s : how often the sequence looks at the polarizer and the sources while a move runs.
    """

    angles_deg: tuple[float, ...] = NOMINAL_ANGLES_DEG
    frames_per_angle: int = 8
    settle_s: float = 0.060
    lidar_frames: int | None = None
    dark_frames: int = 0
    timing: CameraTiming = field(default_factory=CameraTiming)
    frame_timeout_s: float = 2.0
    move_margin_s: float = 2.0
    home_timeout_s: float = 40.0
    reconnect_timeout_s: float = 5.0
    max_recoveries: int = 3
    poll_s: float = 0.005

    def __post_init__(self) -> None:
        if not self.angles_deg:
            raise ValueError("angles_deg: at least one angle")
        for a in self.angles_deg:
            if not 0 <= a < 360:
                raise ValueError(f"angles_deg: {a!r} is not in [0, 360)")
        if not 1 <= self.frames_per_angle <= MAX_FRAMES_PER_ANGLE:
            raise ValueError(f"frames_per_angle: must be in 1..{MAX_FRAMES_PER_ANGLE}, "
                             f"got {self.frames_per_angle!r}")
        if not 0 <= self.dark_frames <= MAX_FRAMES_PER_ANGLE:
            raise ValueError(f"dark_frames: must be in 0..{MAX_FRAMES_PER_ANGLE}, "
                             f"got {self.dark_frames!r}")
        if not 0 <= self.settle_s <= 10:
            raise ValueError(f"settle_s: {self.settle_s!r} must be in [0, 10] s")
        if self.lidar_frames is not None and self.lidar_frames < 0:
            raise ValueError(f"lidar_frames: {self.lidar_frames!r} must be >= 0")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class CaptureEvent:
    """One thing the capture did, for a progress bar or a GUI signal.

    kind : "identified", "homing", "homed", "dark", "angle_reached", "frame", "lidar_frame",
        "fault", "recovered", "done", "failed" or "aborted".
    t_ns : host time on the capture's clock, ns.
    angle_deg : the angle in progress (None before the first move).
    seq : the camera frame's sequence number (kind "frame"), or the LiDAR frame's id.
    verdict : kind "frame": "kept", "moving" (exposed while the shaft turned), "settling"
        (within settle of the move's end), "surplus" (enough kept already), "dark".
    kept, needed : frames kept so far for this angle, and how many are wanted.
    progress : fraction of the whole capture done, 0..1.
    message : words for a person (the fault, the summary).
    """

    kind: str
    t_ns: int
    angle_deg: float | None = None
    seq: int | None = None
    verdict: str | None = None
    kept: int = 0
    needed: int = 0
    progress: float = 0.0
    message: str = ""


@dataclass
class BenchDevices:
    """The devices one capture uses, and the clock they all stamp with.

    clock : the one clock (``drivers.clock.SYSTEM_CLOCK`` on hardware, the sim's bench clock).
    polarizer_link : opens the controller's link; called again to reconnect.
    camera : opens the frame source (called again when the camera is lost).
    lidar : opens the LiDAR source recording every datagram to the path it is given, with the
        angle table given; None: no LiDAR.
    lidar_cal : the angle table's text, stored as ``streams/lidar.cal``.
    light : turns the scene light off/on for a dark capture (the sim), or asks the operator to
        cap and uncap the lens; None: no dark capture possible.
    info : the devices' descriptions for the manifest (``devices``).
    control : requests to a simulated bench (``sim serve``'s unplug, replug, reset), for tests
        and the GUI; never used by the sequence.
    polarizer_clock : the polarizer's clock mappings a replay reports (the recording's, one per
        connection in order, as ``DeviceClock.as_dict``, re-based onto the replay's timeline);
        None: measured at each connect.
    """

    clock: Clock
    polarizer_link: Callable[[], PolarizerLink]
    camera: Callable[[], FrameSource]
    lidar: Callable[[Path, AngleTable | None], Any] | None = None
    lidar_cal: bytes | None = None
    light: Callable[[bool], None] | None = None
    info: dict[str, Any] = field(default_factory=dict)
    control: Callable[[dict[str, Any]], None] | None = None
    polarizer_clock: Callable[[], list[dict[str, Any]]] | None = None


@dataclass
class MoveRecord:
    """One move of the sequence as the host saw it (manifest ``moves``), host ns.

    sent_ns : when ``MOVE`` was sent. done_ns : the move's end, from the device's stamp of its
    ``DONE`` (``device_ms``) through the connection's clock mapping; the host's read time of the
    line (``done_read_ns``) only when the device gave no stamp. device_us : the move's duration
    on the device clock.
    """

    angle_deg: float
    sent_ns: int
    done_ns: int | None = None
    reached_deg: float | None = None
    device_us: int = 0
    device_ms: int | None = None
    done_read_ns: int | None = None

    def started_ns(self) -> int:
        """Host time no earlier than the shaft's first step: the device's end less its own
        duration (a device stamp, as ``done_ns``); the send time when there is no stamp."""
        if self.done_ns is None or self.device_ms is None:
            return self.sent_ns
        return self.done_ns - self.device_us * 1000


def frame_verdict(t_ns: int, *, timing: CameraTiming, move: MoveRecord, settle_s: float) -> str:
    """Whether a frame stamped ``t_ns`` was exposed while the shaft stood still after ``move``.

    Returns "before" (exposed wholly before the move began), "moving" (its exposure overlaps
    the move, or the move's end is not known yet), "settling" (it began within ``settle_s`` of
    the end) or "still".
    """
    start = timing.exposure_start_ns(t_ns)
    end = start + round(timing.exposure_s * 1e9)
    if end <= move.started_ns():
        return "before"
    if move.done_ns is None or start < move.done_ns:
        return "moving"
    if start < move.done_ns + round(settle_s * 1e9):
        return "settling"
    return "still"


def select_frames(frames: Sequence[tuple[int, int]], moves: Sequence[MoveRecord], *,
                  settings: CaptureSettings) -> dict[str, list[int]]:
    """The frames a capture keeps, from recorded (seq, t_ns) and moves alone.

    Per move, the first ``frames_per_angle`` frames (in arrival order) that are "still" after it
    and were stamped before the next move began. A move retried after a fault replaces the one
    before it at that angle.
    """
    kept: dict[str, list[int]] = {}
    for i, mv in enumerate(moves):
        next_sent = moves[i + 1].started_ns() if i + 1 < len(moves) else None
        chosen = []
        for seq, t_ns in frames:
            if next_sent is not None and t_ns > next_sent:
                break
            if frame_verdict(t_ns, timing=settings.timing, move=mv,
                             settle_s=settings.settle_s) == "still":
                chosen.append(seq)
                if len(chosen) == settings.frames_per_angle:
                    break
        if len(chosen) == settings.frames_per_angle:
            kept[f"{mv.angle_deg:g}"] = chosen
    return kept


def physical_floor_s(settings: CaptureSettings, *, vmax: float, amax: float,
                     start_deg: float = 0.0) -> float:
    """The shortest a capture can take: Σ over angles of (the move's time by the motion profile
    + settle + N frame periods), from ``start_deg`` (0 after homing), seconds.

    vmax, amax : the controller's cruise speed (µsteps/s) and acceleration (µsteps/s²).
    """
    total, at = 0.0, start_deg
    for a in settings.angles_deg:
        turn = abs((a - at + 180.0) % 360.0 - 180.0)  # the device takes the shorter way
        total += move_duration_s(round(turn / DEG_PER_USTEP), vmax=vmax, amax=amax)
        total += settings.settle_s + settings.frames_per_angle * settings.timing.frame_period_s
        at = a
    return total


def expected_bytes(settings: CaptureSettings, *, lidar: bool) -> int:
    """A generous estimate of the session's size on disk, bytes."""
    w, h = settings.timing.size_px
    per_angle_s = 1.0 + settings.settle_s + 2 * settings.frames_per_angle * (
        settings.timing.frame_period_s)
    duration_s = len(settings.angles_deg) * per_angle_s + 2.0
    frames = duration_s / settings.timing.frame_period_s + settings.dark_frames
    png = frames * w * h  # PNG of a noisy night frame: about one byte a pixel, at worst
    tiffs = (len(settings.angles_deg) + 1) * w * h * 4
    pcap = duration_s * 1600 * 1360 if lidar else 0  # 1600 datagrams/s of 1304 B + headers
    cloud = duration_s * 10 * 51_200 * 13 if lidar else 0
    return int(1.5 * (png + tiffs + pcap + cloud)) + (1 << 20)


class CaptureController:
    """Runs one capture into a session folder.

    Parameters
    ----------
    out : the session folder (refused if a session is there, unless ``overwrite``).
    devices : the bench.
    settings : what to capture.
    on_event : called with every :class:`CaptureEvent` (from the thread running ``run``).
    overwrite : replace a session already in ``out``.
    extra_manifest : more ``settings`` for the manifest (the sim's scene and seed).
    black_level_dn : the camera's nominal black level, recorded when no dark capture is made.
    finalize : called with the writer just before the session is closed, on every exit (the
        sim adds its truth files there).
    """

    def __init__(self, out: str | Path, devices: BenchDevices, *, settings: CaptureSettings,
                 on_event: Callable[[CaptureEvent], None] | None = None,
                 overwrite: bool = False, extra_manifest: dict[str, Any] | None = None,
                 black_level_dn: float | None = None,
                 finalize: Callable[[SessionWriter, CaptureController], None] | None = None,
                 ) -> None:
        self.out = Path(out)
        self.devices = devices
        self.settings = settings
        self.clock = devices.clock
        self.on_event = on_event
        self.overwrite = overwrite
        self.extra_manifest = extra_manifest or {}
        self.black_level_dn = black_level_dn
        self.finalize = finalize
        self.kept_t_ns: dict[str, list[int]] = {}
        self.status = Status.QUEUED
        self._stop = threading.Event()
        self.pol: Polarizer | None = None
        self.camera: FrameSource | None = None
        self.lidar: Any = None
        self.writer: SessionWriter | None = None
        self.moves: list[MoveRecord] = []
        self.kept: dict[str, list[int]] = {}
        self.reached: dict[str, float] = {}
        self.faults: list[dict[str, Any]] = []
        self.counts: dict[str, Any] = {"camera_frames": 0, "camera_gaps": 0, "lidar_frames": 0,
                       "lidar_frames_kept": 0}
        self.summary: dict[str, Any] = {}
        self.in_progress = ""
        self._last_seq: int | None = None
        self._angle: float | None = None
        self._t_seq0_ns: int | None = None
        self._t_last_kept_ns: int | None = None
        self._cloud: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._disk: ThreadPoolExecutor | None = None
        self._pending: list[Future[Any]] = []
        self._done_frames = 0
        self._listed_ns = 0
        self._cal: AngleTable | None = None
        self.device_clocks: list[DeviceClock] = []
        self._held: list[tuple[Frame, MoveRecord]] = []

    # ------------------------------------------------------------------ model interface
    def stop(self) -> None:
        """Ask the capture to stop at the next frame (from any thread)."""
        self._stop.set()

    def should_stop(self) -> bool:
        return self._stop.is_set()

    def _emit(self, kind: str, **kw: Any) -> None:
        total = len(self.settings.angles_deg) * self.settings.frames_per_angle
        ev = CaptureEvent(kind, self.clock.time_ns(), angle_deg=self._angle,
                          progress=min(1.0, self._done_frames / total), **kw)
        if self.on_event is not None:
            self.on_event(ev)

    def run(self) -> dict[str, Any]:
        """startup → execute → shutdown; returns the summary (also in ``summary``).

        Raises what stopped it: ``KeyboardInterrupt``/``Stopped`` (status ABORTED),
        ``CaptureError``/``DriverError`` (FAILED), ``OutputError`` (FAILED, the disk).
        The session is finalised either way.
        """
        self.status = Status.RUNNING
        self._startup()
        try:
            self._execute()
        except (KeyboardInterrupt, Stopped) as exc:
            self.status = Status.ABORTED
            self._shutdown(complete=False, why=f"interrupted ({type(exc).__name__})")
            self._emit("aborted", message=self.in_progress)
            raise
        except BaseException as exc:
            self.status = Status.FAILED
            log.debug("capture failed", exc_info=True)
            self._shutdown(complete=False, why=f"failed: {exc}")
            self._emit("failed", message=str(exc))
            raise
        self.status = Status.FINISHED
        self._shutdown(complete=True, why="")
        cycle = self.summary.get("cycle_s")
        n = len(self.settings.angles_deg)
        self._emit("done", message="" if cycle is None else f"{n} angles in {cycle:.2f} s")
        return self.summary

    # ------------------------------------------------------------------ startup
    def _startup(self) -> None:
        s = self.settings
        need = expected_bytes(s, lidar=self.devices.lidar is not None)
        probe = self.out if self.out.exists() else self.out.parent
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        free = shutil.disk_usage(probe).free
        if free < need:
            raise ValueError(f"{self.out}: {free / 1e6:.0f} MB free, the capture needs about "
                             f"{need / 1e6:.0f} MB")
        self._lock_folder()
        try:
            self.writer = SessionWriter(self.out, overwrite=self.overwrite)
        except BaseException:
            self._unlock_folder()
            raise
        self.writer.update(settings={"capture": s.as_dict(), **self.extra_manifest},
                           frames_per_angle=s.frames_per_angle, complete=False,
                           status="running", devices=self.devices.info)
        self._disk = ThreadPoolExecutor(max_workers=1, thread_name_prefix="session writer")

    def _lock_folder(self) -> None:
        """Hold an exclusive lock on the session folder for the whole capture, so a second
        capture into it (started at the same moment, or with --overwrite) is refused instead of
        interleaving its files with this one's. The kernel drops it when this process dies."""
        import fcntl
        import os

        made = not self.out.exists()
        self.out.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.out, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            if made:
                with contextlib.suppress(OSError):
                    self.out.rmdir()
            raise ValueError(f"{self.out}: another capture is writing this session now") from None
        self._folder_fd: int | None = fd

    def _unlock_folder(self) -> None:
        import os

        fd, self._folder_fd = getattr(self, "_folder_fd", None), None
        if fd is not None:
            os.close(fd)  # closing the only descriptor releases the flock

    def _write(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue one session write; the writer thread keeps their order (a frame's PNG and
        its index line stay off the sequence's critical path)."""
        assert self._disk is not None
        still = []
        for f in self._pending:
            if not f.done():
                still.append(f)
            elif f.exception() is not None:
                raise f.exception()  # type: ignore[misc]
        self._pending = still
        self._pending.append(self._disk.submit(fn, *args))

    def _store_frame(self, rel: str, image: np.ndarray, index_line: str) -> None:
        """On the writer thread: one delivered frame as PNG, then its index line.

        The frame is written atomically at once, but listed in the manifest in batches (at
        most ``_LIST_EVERY_S`` late): rewriting a manifest of a thousand entries for every frame
        made the writer, not the camera, set the pace. A crash leaves the last frames on disk and
        in the index, whole, if not yet listed.
        """
        import cv2

        assert self.writer is not None
        w = self.writer
        ok, enc = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, _PNG_LEVEL,
                                               cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE])
        if not ok:
            raise ValueError(f"{rel}: could not encode the frame")
        data = enc.tobytes()
        atomic_write_bytes(w.path(rel), data)
        w.manifest["files"][rel] = {"sha256": hashlib.sha256(data).hexdigest(),
                                    "bytes": len(data)}
        w.append_line(INDEX, index_line)
        now_ns = self.clock.monotonic_ns()
        if now_ns - self._listed_ns > _LIST_EVERY_S * 1e9:
            self._listed_ns = now_ns
            w.flush()

    # ------------------------------------------------------------------ execute
    def _execute(self) -> None:
        """The sequence; its steps are methods below."""
        assert self.writer is not None
        w = self.writer
        self.in_progress = "connecting to the polarizer"
        log_path = w.path("streams/polarizer.jsonl")
        byte_log = ByteLog(log_path, clock=self.clock)
        log_path.touch()
        w.add_file("streams/polarizer.jsonl")  # listed at once, brought up to date at the end
        link_factory = self.devices.polarizer_link
        try:
            self.pol = Polarizer(link_factory(), byte_log=byte_log, reopen=link_factory)
            self.pol.connect()
            ident = self.pol.identify()
        except DriverError as exc:
            raise CaptureError("polarizer", str(exc)) from exc
        self._connect_clock()
        self._emit("identified", message=f"{ident.firmware} serial {ident.serial}")
        self._prepare()
        self._home_if_needed()
        self._open_sources()
        if self.settings.dark_frames:
            self._dark_capture()
        self._sequence()
        self._finish_lidar()

    def _connect_clock(self) -> None:
        """The device's clock on the host's for this connection (``app.device_clock``): as a
        replay reports the recording's, else measured. Measured either way, so a replay is sent
        the same commands as the recording holds."""
        assert self.pol is not None and self.pol.identity is not None
        boot = self.pol.identity.boot_count
        dc = measure(self.pol, self.clock, boot=boot)
        if self.devices.polarizer_clock is not None:
            reported = self.devices.polarizer_clock()
            i = len(self.device_clocks)
            if i < len(reported) and int(reported[i].get("boot", -1)) == boot:
                given = DeviceClock.from_dict(reported[i], measured=False)
                log.info("polarizer clock: the bench's offset %+.3f ms from the measured one",
                         (given.host_ns(dc.ref_ms) - dc.host_ns(dc.ref_ms)) / 1e6)
                dc = given
        self.device_clocks.append(dc)

    def _home_if_needed(self) -> None:
        assert self.pol is not None
        st = self.pol.status()
        if st.homed and not self.pol.reset_seen:
            return
        self.in_progress = "homing"
        self._emit("homing")
        self.pol.home(timeout_s=self.settings.home_timeout_s)
        self._emit("homed")

    def _prepare(self) -> None:
        """What takes time before the sequence, done before homing: the index's header and the
        angle table. After homing only sockets are opened, so the first move follows the
        device's HOMED at once, as it did in the recording a replay plays back."""
        assert self.writer is not None
        self.writer.append_line(INDEX, INDEX_HEADER)
        if self.devices.lidar is not None and self.devices.lidar_cal is not None:
            cal_path = self.writer.write_bytes("streams/lidar.cal", self.devices.lidar_cal)
            self._cal = load_calibration(cal_path)

    def _open_sources(self) -> None:
        """The LiDAR (recording every datagram from now on), then the camera."""
        assert self.writer is not None
        if self.devices.lidar is not None:
            self.in_progress = "opening the LiDAR"
            pcap = self.writer.path("streams/lidar.pcap")
            try:
                self.lidar = self.devices.lidar(pcap, self._cal)
            except DriverError as exc:
                raise CaptureError("lidar", str(exc)) from exc
            self.writer.add_file("streams/lidar.pcap")  # listed from its first byte
        self.in_progress = "opening the camera"
        try:
            self.camera = self.devices.camera()
        except DriverError as exc:
            raise CaptureError("camera", str(exc)) from exc

    def _sequence(self) -> None:
        """Each angle: move, wait for DONE, keep N still frames; a fault resumes the angle.

        The mean of an angle is computed and written after the next move was sent, while the
        shaft turns, so the sequence waits on the devices only.
        """
        angles = self.settings.angles_deg
        i = 0
        finished: tuple[float, MoveRecord, list[Frame]] | None = None
        recoveries = 0
        while i < len(angles):
            angle = angles[i]
            self._angle = angle
            try:
                handle, mv = self._start_move(angle)
                if finished is not None:
                    self._finish_angle(*finished)
                    finished = None
                res = self._wait_move(handle, mv)
                self.reached[f"{angle:g}"] = res.reached_deg
                self._emit("angle_reached", message=f"reached {res.reached_deg:.3f} deg")
                kept = self._collect(mv)
                self._check_device()
            except (LinkLost, DeviceTimeout, DeviceError) as exc:
                if isinstance(exc, DeviceError) and exc.code != _NOT_HOMED:
                    raise CaptureError("polarizer", str(exc)) from exc
                recoveries += 1
                if recoveries > self.settings.max_recoveries:
                    raise CaptureError("polarizer", f"{exc} (after {recoveries - 1} "
                                       "reconnects)") from exc
                self._recover(exc)
                continue
            finished = (angle, mv, kept)
            i += 1
        if finished is not None:
            self._finish_angle(*finished)

    def _start_move(self, angle: float) -> tuple[MoveHandle, MoveRecord]:
        assert self.pol is not None
        self.in_progress = f"moving to {angle:g} deg"
        mv = MoveRecord(angle, self.clock.time_ns())
        if self._t_seq0_ns is None:
            self._t_seq0_ns = mv.sent_ns

        def on_done(h: MoveHandle) -> None:
            if mv.done_ns is None:
                self._stamp_done(mv, h.result)

        handle = self.pol.start_move(angle, on_done=on_done)
        self.moves.append(mv)
        return handle, mv

    def _wait_move(self, handle: MoveHandle, mv: MoveRecord) -> MoveResult:
        assert self.pol is not None
        limit_ns = self.clock.monotonic_ns() + round(
            (handle.planned_us * 1e-6 + self.settings.move_margin_s) * 1e9)
        while not handle.done:
            if self.clock.monotonic_ns() > limit_ns:
                raise DeviceTimeout(f"{self.pol.port}: no DONE for the move to "
                                    f"{mv.angle_deg:g} deg")
            self.pol.poll(self.settings.poll_s)
            self._drain(mv)
            if self.should_stop():
                raise Stopped()
        try:
            res = handle.wait(0.0)
        except MoveStopped as exc:
            raise CaptureError("polarizer", str(exc)) from exc
        if mv.done_ns is None:
            self._stamp_done(mv, res)
        mv.reached_deg, mv.device_us = res.reached_deg, res.device_us
        return res

    def _stamp_done(self, mv: MoveRecord, res: MoveResult | None) -> None:
        """The move's end on the one clock: the DONE's device stamp through this connection's
        mapping; the host's read time only when there is no stamp, or the mapping does not agree
        with the move (a device clock that restarted unseen)."""
        read_ns = self.clock.time_ns()
        mv.done_read_ns = read_ns
        dc = self.device_clocks[-1] if self.device_clocks else None
        if res is None or res.device_ms is None or dc is None:
            mv.done_ns = read_ns
            return
        mapped = dc.host_ns(res.device_ms)
        # Wide: a replay's host may send a move seconds later than the recording did (its
        # stamps stay on the recorded timeline); a restarted device clock is hours off.
        if not mv.sent_ns - _CLOCK_SLACK_NS <= mapped <= read_ns + _CLOCK_SLACK_NS:
            log.warning("polarizer clock: DONE t=%d maps to %+.1f ms from its read time; "
                        "using the read time", res.device_ms, (mapped - read_ns) / 1e6)
            mv.done_ns = read_ns
            return
        mv.device_ms, mv.device_us = res.device_ms, res.device_us
        mv.done_ns = mapped

    def _drain(self, mv: MoveRecord) -> None:
        """Take every frame already delivered (the move is running), and LiDAR frames.

        The frames are held, not judged: a loaded host may read a frame before the DONE that
        came first, and only the DONE's stamp says whether the frame was still.
        """
        assert self.camera is not None
        while True:
            try:
                frame = self.camera.read(timeout_s=0.0)
            except DeviceTimeout:
                break
            self._held.append((frame, mv))
        self._drain_lidar()

    def _flush_held(self) -> None:
        """Record the held frames against their move's end, if it came (never kept)."""
        held, self._held = self._held, []
        for frame, mv in held:
            self._record(frame, mv, kept_so_far=self.settings.frames_per_angle)

    def _read_frame(self) -> Frame:
        assert self.camera is not None
        try:
            return self.camera.read(timeout_s=self.settings.frame_timeout_s)
        except (DeviceTimeout, LinkLost) as exc:
            # Once, reopen the camera (a replugged card, a restarted stream); then it failed.
            log.warning("camera lost (%s); reopening it", exc)
            self.faults.append({"device": "camera", "t_ns": self.clock.time_ns(),
                                "what": str(exc)})
            self._emit("fault", message=f"camera: {exc}")
            try:
                self.camera.close()
                self.camera = self.devices.camera()
                frame = self.camera.read(timeout_s=self.settings.frame_timeout_s)
            except DriverError as again:
                raise CaptureError("camera", str(again)) from again
            self._emit("recovered", message="camera reopened")
            return frame

    def _collect(self, mv: MoveRecord) -> list[Frame]:
        """Frames until N are still after ``mv``; the others are recorded with their verdict."""
        n = self.settings.frames_per_angle
        kept: list[Frame] = []
        self.in_progress = f"taking frames at {mv.angle_deg:g} deg"
        held = [f for f, m in self._held if m is mv]
        self._held = [(f, m) for f, m in self._held if m is not mv]
        self._flush_held()  # frames of an earlier attempt that a fault cut short
        while len(kept) < n:
            if self.should_stop():
                raise Stopped()
            frame = held.pop(0) if held else self._read_frame()
            if self._record(frame, mv, kept_so_far=len(kept)) == "kept":
                kept.append(frame)
                self._done_frames += 1
            self._drain_lidar()
        self._t_last_kept_ns = kept[-1].t_ns
        return kept

    def _record(self, frame: Frame, mv: MoveRecord, *, kept_so_far: int,
                verdict: str | None = None) -> str:
        """Index and store one delivered frame; returns its verdict."""
        if verdict is None:
            v = frame_verdict(frame.t_ns, timing=self.settings.timing, move=mv,
                              settle_s=self.settings.settle_s)
            n = self.settings.frames_per_angle
            verdict = {"still": "kept" if kept_so_far < n else "surplus",
                       "before": "surplus"}.get(v, v)
        if self._last_seq is not None and frame.seq > self._last_seq + 1:
            gap = frame.seq - self._last_seq - 1
            self.counts["camera_gaps"] += gap
            log.info("camera: %d frame(s) missing before seq %d", gap, frame.seq)
        self._last_seq = frame.seq
        self.counts["camera_frames"] += 1
        # The host's belief of the angle: the reached angle once still, unknown while moving.
        angle = mv.reached_deg if verdict in ("kept", "settling", "surplus") else None
        a_text = "nan" if angle is None else f"{angle:.4f}"
        name = f"{frame.seq:06d}.png"
        assert self.writer is not None
        self._write(self._store_frame, f"streams/camera/{name}", frame.image,
                    f"{frame.seq},{frame.t_ns},{a_text},{a_text},"
                    f"{int(verdict == 'moving')},{verdict},{name}")
        self._emit("frame", seq=frame.seq, verdict=verdict,
                   kept=kept_so_far + (verdict == "kept"), needed=self.settings.frames_per_angle)
        return verdict

    def _check_device(self) -> None:
        """After an angle: the device still homed and not reset, else the angle is taken again."""
        assert self.pol is not None
        st = self.pol.status()
        if not st.homed:
            raise DeviceError(_NOT_HOMED, "not homed (the device reset)",
                              where=self.pol.port)

    def _recover(self, exc: DriverError) -> None:
        assert self.pol is not None
        what = self.in_progress
        self.faults.append({"device": "polarizer", "t_ns": self.clock.time_ns(),
                            "what": str(exc), "during": what})
        log.warning("polarizer: %s during %s; reconnecting", exc, what)
        self._emit("fault", message=f"polarizer: {exc}")
        self.in_progress = "reconnecting to the polarizer"
        try:
            self.pol.reconnect(timeout_s=self.settings.reconnect_timeout_s)
            self._connect_clock()
            self._home_if_needed()
        except DriverError as again:
            raise CaptureError("polarizer", f"{exc}; reconnecting failed: {again}") from again
        self._emit("recovered", message=f"resuming at {self._angle:g} deg")

    def _finish_angle(self, angle: float, mv: MoveRecord, kept: list[Frame]) -> None:
        key = f"{angle:g}"
        self.kept[key] = [f.seq for f in kept]
        self.kept_t_ns[key] = [f.t_ns for f in kept]
        mean = frame_mean([f.image for f in kept])
        assert self.writer is not None
        self._write(self.writer.write_image, f"capture/I{round(angle):03d}.tiff", mean)

    # ------------------------------------------------------------------ dark frames
    def _dark_capture(self) -> None:
        """Frames with no light (lens capped; the sim's light off): the per-pixel black level."""
        light = self.devices.light
        if light is None:
            raise ValueError("dark frames: this bench cannot switch its light or cap the lens")
        self.in_progress = "dark capture"
        light(False)
        t_off = self.clock.time_ns()
        dark: list[Frame] = []
        mv = MoveRecord(float("nan"), t_off, t_off)
        while len(dark) < self.settings.dark_frames:
            if self.should_stop():
                raise Stopped()
            frame = self._read_frame()
            if self.settings.timing.exposure_start_ns(frame.t_ns) >= t_off:
                dark.append(frame)
                self._record(frame, mv, kept_so_far=0, verdict="dark")
                self._emit("dark", seq=frame.seq, kept=len(dark),
                           needed=self.settings.dark_frames)
        light(True)
        mean = frame_mean([f.image for f in dark])
        assert self.writer is not None
        self._write(self.writer.write_image, "capture/dark.tiff", mean)
        self.summary["black_level_dn"] = float(mean.mean())

    # ------------------------------------------------------------------ LiDAR
    def _drain_lidar(self, timeout_s: float = 0.0) -> LidarFrame | None:
        if self.lidar is None:
            return None
        last = None
        while True:
            try:
                lf = self.lidar.read(timeout_s=timeout_s)
            except DeviceTimeout:
                return last
            except LinkLost as exc:
                log.warning("LiDAR lost: %s; the capture goes on without it", exc)
                self.faults.append({"device": "lidar", "t_ns": self.clock.time_ns(),
                                    "what": str(exc)})
                self._emit("fault", message=f"lidar: {exc}")
                self._close_lidar()
                return last
            self.counts["lidar_frames"] += 1
            t_ns = int(lf.meta.get("host_t_ns", 0))
            if self._t_seq0_ns is not None and t_ns >= self._t_seq0_ns:
                ok = lf.valid
                self._cloud.append((t_ns, lf.xyz[ok].astype(np.float32),
                                    lf.reflectivity[ok].copy()))
            self._emit("lidar_frame", seq=lf.frame_id)
            last = lf
            if timeout_s:
                return last

    def _finish_lidar(self) -> None:
        """Read on until a LiDAR frame starts after the last frame kept (its frame is whole)."""
        if self.lidar is None or self._t_last_kept_ns is None:
            return
        self.in_progress = "finishing the LiDAR frames"
        for _ in range(5):
            lf = self._drain_lidar(timeout_s=0.3)
            if lf is None or int(lf.meta.get("host_t_ns", 0)) > self._t_last_kept_ns:
                break

    def _close_lidar(self) -> None:
        if self.lidar is not None:
            try:
                self.lidar.close()
            except Exception:
                log.debug("closing the LiDAR", exc_info=True)
            self.lidar_counters = self.lidar.counters()
            # Every frame in the recording, the last one delivered at the close included.
            self.counts["lidar_frames"] = int(self.lidar_counters.get(
                "frames", self.counts["lidar_frames"]))
            self.lidar = None

    # ------------------------------------------------------------------ shutdown
    def _lidar_summary(self) -> dict[str, Any]:
        counters = getattr(self, "lidar_counters", None) or {}
        return {"frames_lost": counters.get("frames_lost", 0),
                "frames_dropped": counters.get("frames_dropped", 0),
                "packets": counters.get("packets", {})}

    def _shutdown(self, *, complete: bool, why: str) -> None:
        """Close every device and stream and leave the manifest saying what the session holds.

        Runs on every exit, Ctrl-C included; a second Ctrl-C here is not honoured until the
        streams are closed, so the session is never left half-listed.
        """
        w = self.writer
        try:
            with contextlib.suppress(Exception):
                self._flush_held()  # delivered, so indexed, even when the capture stops
            self._close_lidar()
            if self.camera is not None:
                with contextlib.suppress(Exception):
                    # The source's own view: frames it dropped because this side lagged.
                    self.counts["camera_source"] = dict(self.camera.counters())
            for closer in (self.camera, self.pol):
                if closer is not None:
                    try:
                        closer.close()
                    except Exception:
                        log.debug("closing a device", exc_info=True)
            if self._disk is not None:
                self._disk.shutdown(wait=True)
                errors = [f.exception() for f in self._pending if f.exception() is not None]
                if errors and complete:
                    raise errors[0]  # type: ignore[misc]
            if w is None:
                return
            for rel in ("streams/polarizer.jsonl", "streams/lidar.pcap"):
                if w.path(rel).is_file() and rel in w.manifest["files"]:
                    w.add_file(rel)  # closed now: its final size and sha256
            self._write_cloud(w)
            t0, t1 = self._t_seq0_ns, self._t_last_kept_ns
            cycle = None if (t0 is None or t1 is None or not complete) else (t1 - t0) / 1e9
            missing = [f"capture/I{round(a):03d}.tiff" for a in self.settings.angles_deg
                       if f"{a:g}" not in self.kept]
            black = self.summary.get("black_level_dn", self.black_level_dn)
            info = dict(self.devices.info)
            if self.pol is not None and self.pol.identity is not None:
                info["polarizer"] = {**info.get("polarizer", {}),
                                     **self.pol.identity.as_dict()}
            self.summary.update(
                session=str(self.out), complete=complete, cycle_s=cycle,
                angles_reached_deg=self.reached, frames_kept=self.kept,
                faults=len(self.faults), **self.counts, lidar=self._lidar_summary())
            w.update(complete=complete, status=self.status.value, devices=info,
                     interrupted=None if complete else {"why": why, "during": self.in_progress,
                                                        "missing": missing},
                     angles_reached_deg=self.reached, frames_kept=self.kept,
                     moves=[asdict(m) for m in self.moves], faults=self.faults,
                     counts=self.counts, lidar_stats=self._lidar_summary(), cycle_s=cycle,
                     polarizer_clock=[dc.as_dict() for dc in self.device_clocks],
                     black_level_dn=black,
                     black_level_file="capture/dark.tiff" if "black_level_dn" in self.summary
                     else None,
                     clock={"wall_minus_monotonic_ns":
                            self.clock.time_ns() - self.clock.monotonic_ns()})
            if self.finalize is not None:
                self.finalize(w, self)
        finally:
            if w is not None:
                w.close()
            self._unlock_folder()

    def _write_cloud(self, w: SessionWriter) -> None:
        t0, t1 = self._t_seq0_ns, self._t_last_kept_ns
        inside = [(x, i) for t, x, i in self._cloud
                  if t0 is not None and t1 is not None and t0 <= t <= t1]
        if self.settings.lidar_frames is not None:
            inside = inside[: self.settings.lidar_frames]
        self.counts["lidar_frames_kept"] = len(inside)
        if not inside and self.devices.lidar is None:
            return
        xyz = np.concatenate([x for x, _ in inside]) if inside else np.zeros((0, 3), np.float32)
        inten = np.concatenate([i for _, i in inside]) if inside else np.zeros(0, np.uint8)
        w.write_ply("capture/cloud.ply", xyz, inten)
