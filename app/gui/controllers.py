"""Device controllers: plain Python on threads, no Qt (STYLE.md "For polarfuse" 17).

Each controller owns one device through the drivers' own classes and runs
``startup → execute → shutdown`` on its thread until ``stop()``; a link that fails is reported
(a red :class:`~app.gui.health.DeviceState` with the driver's message) and opened again every
``retry_s``, so a device that comes back turns green without the user doing anything. Everything a
controller learns goes out through ``emit(event)``, a callable that must not block (the GUI's
:class:`~app.gui.bridge.EventBridge` puts it on a queue). Commands (home, move, stop) run on
threads of their own and report a :class:`CommandDone`; nothing here ever runs on the GUI thread.
"""

from __future__ import annotations

import collections
import enum
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.gui import health
from app.gui.imaging import FrameAverager, colour_levels, fps_of, panorama, stretch_u8
from drivers.camera import open_camera
from drivers.errors import DeviceTimeout, DriverError, EndOfStream
from drivers.ml30s.calibration import AngleTable, load_calibration
from drivers.ml30s.source import open_source
from drivers.polarizer import Polarizer
from drivers.types import AngleReport, Frame, LidarFrame

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

Emit = Callable[[object], None]
STATE_PERIOD_S = 0.5  # how often a controller re-reports its light (rates, "no data for …")
STREAM_HZ = 20
RATE_WINDOW_S = 3.0  # polarizer status frames per second for the live dial
# A stretched image nobody takes (no bridge, or a GUI thread held that long) is made anew
# after this, so a consumer without ``CameraImage.taken`` still sees ~1 image a second.
IMAGE_WAIT_S = 1.0


class WorkerStatus(enum.Enum):
    IDLE = "idle"
    CONNECTING = "connecting"
    RUNNING = "running"
    LOST = "lost"
    STOPPED = "stopped"


@dataclass(frozen=True)
class CameraImage:
    """A camera frame and what the view draws of it.

    frame : as the source delivered it. mean_dn : (H, W) float32, the mean of the last
    ``n_averaged`` frames, DN. display : (H, W) uint8, ``mean_dn`` contrast-stretched.
    """

    frame: Frame
    mean_dn: np.ndarray
    display: np.ndarray
    n_averaged: int
    taken: Callable[[], None] | None = field(default=None, compare=False, repr=False)
    """What the bridge calls once it has taken the image off its queue (see CameraController)."""


LIDAR_CHANNELS = ("reflectivity", "range")


@dataclass(frozen=True)
class LidarScan:
    """One LiDAR frame, the angle table it was decoded with (None: xyz is NaN), and what the
    views draw of it, made on the controller's thread so the GUI thread only sets it.

    channel : what ``values`` and ``panorama`` hold, one of ``LIDAR_CHANNELS`` (reflectivity, or
    range in metres). xyz_m : (K, 3) float32, metres, LiDAR frame, the returned slots with a
    direction. values : (K,) float32, their channel. levels : (low, high) of ``values`` for the
    colour map. panorama : (H, W) float32 of ``imaging.panorama`` (None without a table), with
    ``panorama_levels``.
    """

    frame: LidarFrame
    cal: AngleTable | None
    channel: str = "reflectivity"
    xyz_m: np.ndarray | None = None
    values: np.ndarray | None = None
    levels: tuple[float, float] = (0.0, 1.0)
    panorama: np.ndarray | None = None
    panorama_levels: tuple[float, float] = (0.0, 1.0)


@dataclass(frozen=True)
class CommandDone:
    """A device command finished: ``ok`` False with the driver's message when it failed."""

    device: str
    command: str
    ok: bool
    message: str = ""


class RecentCount:
    """How much a running total grew over the last ``window_s`` seconds."""

    def __init__(self, window_s: float = health.WINDOW_S) -> None:
        self.window_s = window_s
        self._samples: collections.deque[tuple[float, int]] = collections.deque()

    def update(self, now_s: float, total: int) -> int:
        self._samples.append((now_s, total))
        while len(self._samples) > 1 and self._samples[1][0] <= now_s - self.window_s:
            self._samples.popleft()
        return total - self._samples[0][1]


class DeviceController:
    """The thread, its status and the reconnect loop; subclasses fill startup/execute/shutdown.

    Parameters
    ----------
    endpoint : what the device is opened by (port, URL, UDP source).
    emit : where events go; called from this controller's threads.
    retry_s : wait between attempts to open a failed device, seconds.
    """

    device = "device"

    def __init__(self, endpoint: str, *, emit: Emit, retry_s: float = 1.0) -> None:
        self.endpoint = endpoint
        self.emit = emit
        self.retry_s = retry_s
        self.status = WorkerStatus.IDLE
        self.last_error = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # start() and stop() come from different threads (a capture's end connects again while
        # the window closes): a thread made but not yet started must never be seen by stop().
        self._starting = threading.Lock()
        self._ended = False  # end() was called: the app is closing, nothing opens the device

    def start(self) -> None:
        """Start the thread (at once; after a ``stop`` still in progress, once that ends);
        refused, with a log line, once :meth:`end` was called."""
        with self._starting:
            if self._ended:
                log.info("%s: not connected again, the app is closing", self.device)
                return
            old = self._thread
            if old is not None and old.is_alive():
                if not self._stop.is_set():
                    return
                # Connect right after disconnect: the old thread must close the device first,
                # and the caller (the GUI thread) must not wait for that.
                threading.Thread(target=self._restart, args=(old,), daemon=True).start()
                return
            self._stop.clear()
            thread = threading.Thread(target=self._run, name=f"gui {self.device}", daemon=True)
            thread.start()
            self._thread = thread

    def _restart(self, old: threading.Thread) -> None:
        old.join()
        self.start()

    def stop(self, timeout_s: float | None = 5.0) -> None:
        """Ask the thread to end and wait up to ``timeout_s`` for it (None: do not wait, as
        the GUI thread calls it). The device is closed, not reset."""
        self._stop.set()
        with self._starting:
            thread = self._thread
        if timeout_s is not None and thread is not None and \
                thread is not threading.current_thread():
            thread.join(timeout_s)

    def end(self, timeout_s: float | None = 5.0) -> None:
        """Stop for good (the app is closing): every later ``start``, a pending restart's
        included, is refused, so no job ending afterwards opens the device again."""
        with self._starting:
            self._ended = True
        self.stop(timeout_s)

    def should_stop(self) -> bool:
        return self._stop.is_set()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        while not self.should_stop():
            self.status = WorkerStatus.CONNECTING
            try:
                self.startup()
                self.status = WorkerStatus.RUNNING
                self.last_error = ""
                self.execute()
            except (DriverError, OSError, ValueError) as exc:
                self._lost(str(exc))
            except Exception as exc:  # a controller must say why it stopped, never die silent
                log.exception("%s controller failed", self.device)
                self._lost(f"{type(exc).__name__}: {exc}")
            finally:
                try:
                    self.shutdown()
                except Exception:
                    log.exception("%s: closing failed", self.device)
            self._stop.wait(self.retry_s)
        self.status = WorkerStatus.STOPPED
        self.emit(health.off(self.device, f"{self.endpoint}: disconnected"))

    def _lost(self, message: str) -> None:
        self.status = WorkerStatus.LOST
        if message != self.last_error:  # one log line per new failure, not one per retry
            log.warning("%s: %s", self.device, message)
        self.last_error = message
        self.emit(health.failed(self.device, message))

    def startup(self) -> None:
        raise NotImplementedError

    def execute(self) -> None:
        raise NotImplementedError

    def shutdown(self) -> None:
        raise NotImplementedError


class StreamController(DeviceController):
    """A device read as a stream of items (camera frames, LiDAR frames) from a source with
    ``read(timeout_s)`` and ``close()``: one read loop for both."""

    def __init__(self, endpoint: str, *, emit: Emit, retry_s: float = 1.0) -> None:
        super().__init__(endpoint, emit=emit, retry_s=retry_s)
        self._src: Any = None

    def execute(self) -> None:
        """Read until stopped: each item to ``_take``, a quiet spell to ``_report`` (the light
        says how long since the last item); a recording played to its end is reported and
        the thread waits for the stop, keeping the last item on screen."""
        while not self.should_stop():
            try:
                item = self._src.read(STATE_PERIOD_S)
            except DeviceTimeout:
                self._report(time.monotonic())
                continue
            except EndOfStream:
                self._lost(f"{self.endpoint}: end of recording")
                self._stop.wait()
                return
            self._take(item)

    def shutdown(self) -> None:
        src, self._src = self._src, None
        if src is not None:
            src.close()

    def counters(self) -> dict[str, Any]:
        """The open source's own counters (``{}`` while none is open)."""
        src = self._src
        return {} if src is None else dict(src.counters())

    def _take(self, item: Any) -> None:
        raise NotImplementedError

    def _report(self, now: float) -> None:
        raise NotImplementedError


class CameraController(StreamController):
    """Reads every frame (the display may skip some; the capture must not), reports the
    source's own counters (sequence gaps and queue drops are dropped frames), averages the last
    ``average`` frames and stretches the mean."""

    device = "camera"

    def __init__(self, url: str, *, emit: Emit, average: int = 1, retry_s: float = 1.0,
                 stretch: dict[str, Any] | None = None) -> None:
        super().__init__(url, emit=emit, retry_s=retry_s)
        self.averager = FrameAverager(average)
        self.stretch = dict(stretch or {})
        self.frames = 0
        self.dropped = 0
        self._times: collections.deque[int] = collections.deque(maxlen=26)
        self._recent = RecentCount()
        self._last_rx = time.monotonic()
        self._last_state = 0.0
        self._dropped_before = 0  # by sources closed earlier (counters restart per source)
        self._waiting = threading.Event()  # a stretched image is still in the bridge's queue
        self._waiting_since = 0.0

    def set_average(self, n: int) -> None:
        """Frames in the displayed mean (1..256); takes effect at the next frame."""
        self.averager.set_n(n)

    def startup(self) -> None:
        self._src = open_camera(self.endpoint, timeout_s=health.STALE_S / 3)
        self._times.clear()
        self._last_rx = time.monotonic()
        log.info("camera %s connected", self.endpoint)

    def _take(self, frame: Frame) -> None:
        now = time.monotonic()
        self._last_rx = now
        c = self._src.counters()
        self.dropped = self._dropped_before + int(c.get("seq_gaps", 0)) + int(c.get("dropped", 0))
        self.frames += 1
        self._times.append(frame.t_ns)
        mean = self.averager.push(frame.image)
        # The display shows <= DISPLAY_HZ images and the bridge keeps only the newest: the
        # stretch of a frame is skipped while the last one still waits (every frame is still
        # read, counted and averaged).
        if not self._waiting.is_set() or now - self._waiting_since > IMAGE_WAIT_S:
            self._waiting.set()
            self._waiting_since = now
            self.emit(CameraImage(frame, mean, stretch_u8(mean, **self.stretch),
                                  self.averager.count, taken=self._waiting.clear))
        self._report(now)

    def _report(self, now: float) -> None:
        if now - self._last_state < STATE_PERIOD_S:
            return
        self._last_state = now
        self.emit(health.camera_state(
            url=self.endpoint, fps=fps_of(list(self._times)),
            dropped_recent=self._recent.update(now, self.dropped), dropped_total=self.dropped,
            frames=self.frames, since_last_s=now - self._last_rx, none_yet=not self._times))

    def shutdown(self) -> None:
        self._dropped_before = self.dropped
        super().shutdown()


class LidarController(StreamController):
    """Listens on the LiDAR's UDP port (or replays a pcap at its pace) through
    ``drivers.ml30s.open_source`` and hands on each frame with the packet accounting."""

    device = "lidar"

    def __init__(self, source: str, *, emit: Emit, cal: str | AngleTable | None = None,
                 retry_s: float = 1.0) -> None:
        super().__init__(source, emit=emit, retry_s=retry_s)
        self.cal = load_calibration(cal) if isinstance(cal, str) else cal
        self.frames = 0
        self._recent = RecentCount()
        self._last_state = 0.0
        # (time, packets received) over the last RATE_WINDOW_S: packets come in bursts of a
        # frame's 160, so a rate over one half-second report would swing by a frame.
        self._counts: collections.deque[tuple[float, int]] = collections.deque()
        self._last_rx = time.monotonic()
        self.channel = LIDAR_CHANNELS[0]
        self._extent: tuple[float, float, float, float] | None = None

    def startup(self) -> None:
        live = self.endpoint.startswith("udp://") or self.endpoint.isdigit()
        self._src = (open_source(self.endpoint, cal=self.cal) if live else
                     open_source(self.endpoint, cal=self.cal, realtime=True))
        self._last_rx = time.monotonic()
        self._counts.clear()
        log.info("lidar %s listening", self.endpoint)

    def set_channel(self, channel: str) -> None:
        """What the views colour by from the next frame on: one of ``LIDAR_CHANNELS``."""
        if channel not in LIDAR_CHANNELS:
            raise ValueError(f"channel: {channel!r}; one of {', '.join(LIDAR_CHANNELS)}")
        self.channel = channel

    def _take(self, frame: LidarFrame) -> None:
        self.frames += 1
        self.emit(self._scan(frame))
        self._report(time.monotonic())

    def _scan(self, frame: LidarFrame) -> LidarScan:
        """The frame's cloud, panorama and levels (here, not on the GUI thread)."""
        chan = self.channel
        values = (frame.reflectivity.astype(np.float32) if chan == "reflectivity"
                  else np.asarray(frame.distance, np.float32))
        pano, pano_levels = None, (0.0, 1.0)
        if self.cal is not None and "layout" in frame.meta:
            az, el = self.cal.angles_rad(frame.meta["layout"])
            if self._extent is None:  # one table, one extent: the panorama does not jump
                self._extent = (float(np.degrees(az.min())), float(np.degrees(az.max())),
                                float(np.degrees(el.min())), float(np.degrees(el.max())))
            pano = panorama(az, el, values, frame.valid, extent_deg=self._extent)
            pano_levels = colour_levels(pano)
        keep = frame.valid & np.isfinite(frame.xyz[:, 0])
        kept = values[keep]
        return LidarScan(frame, self.cal, chan, np.ascontiguousarray(frame.xyz[keep], np.float32),
                         kept, colour_levels(kept), pano, pano_levels)

    def _report(self, now: float) -> None:
        if now - self._last_state < STATE_PERIOD_S:
            return
        self._last_state = now
        c = self.counters()
        received = int(c.get("packets", {}).get("received", 0))
        if not self._counts or received > self._counts[-1][1]:
            self._last_rx = now
        self._counts.append((now, received))
        while len(self._counts) > 2 and self._counts[1][0] <= now - RATE_WINDOW_S:
            self._counts.popleft()
        t0, n0 = self._counts[0]
        pps = (received - n0) / (now - t0) if now > t0 else 0.0
        pk = c.get("packets", {})
        lost = int(pk.get("missing", 0)) + int(pk.get("malformed", 0))
        self.emit(health.lidar_state(url=self.endpoint, packets_per_s=pps, counters=c,
                                     lost_recent=self._recent.update(now, lost),
                                     since_last_s=now - self._last_rx))


class PolarizerController(DeviceController):
    """The controller over its serial port (a pty on the sim): live angle from its status
    stream, a STATUS every ``STATE_PERIOD_S`` as the heartbeat that notices a lost link, and
    home / move / stop as commands on their own threads."""

    device = "polarizer"

    def __init__(self, port: str, *, emit: Emit, retry_s: float = 1.0) -> None:
        super().__init__(port, emit=emit, retry_s=retry_s)
        self.pol: Polarizer | None = None
        self.target_deg: float | None = None
        self.last_report: AngleReport | None = None

    def startup(self) -> None:
        pol = Polarizer.open(self.endpoint)
        try:
            pol.on_angle(self._on_angle)
            pol.stream(STREAM_HZ)
        except DriverError:
            pol.close()
            raise
        self.pol = pol
        log.info("polarizer %s: %s", self.endpoint,
                 pol.identity.as_dict() if pol.identity else "?")
        self._report()

    def execute(self) -> None:
        while not self._stop.wait(STATE_PERIOD_S):
            assert self.pol is not None
            self.pol.status()  # raises LinkLost / DeviceTimeout when the device is gone
            self._report()

    def shutdown(self) -> None:
        pol, self.pol = self.pol, None
        if pol is not None:
            pol.close()

    def _on_angle(self, report: AngleReport) -> None:
        self.last_report = report
        self._report()

    def _report(self) -> None:
        pol = self.pol
        st = pol.last_status if pol is not None else None
        if st is None:
            return
        self.emit(health.polarizer_state(port=self.endpoint, deg=st.deg, moving=st.moving,
                                         homed=st.homed, error=st.error,
                                         target_deg=self.target_deg))

    # ------------------------------------------------------------------ commands
    def home(self) -> None:
        self._command("home", lambda p: p.home())

    def move(self, deg: float) -> None:
        self.target_deg = float(deg) % 360.0
        self._command(f"move {deg:g}", lambda p: p.move_to(deg))

    def stop_motion(self) -> None:
        self._command("stop", lambda p: p.stop())

    def _command(self, name: str, fn: Callable[[Polarizer], object]) -> None:
        def run() -> None:
            pol = self.pol
            if pol is None:
                self.emit(CommandDone("polarizer", name, False, "polarizer not connected"))
                return
            try:
                fn(pol)
            except (DriverError, ValueError) as exc:
                log.warning("polarizer %s: %s", name, exc)
                self.emit(CommandDone("polarizer", name, False, str(exc)))
                return
            self._report()
            self.emit(CommandDone("polarizer", name, True))

        threading.Thread(target=run, name=f"gui polarizer {name}", daemon=True).start()


class DeviceSet:
    """The three controllers of one bench, made from its endpoints; absent ones are None.

    Parameters
    ----------
    endpoints : where the devices are (``app.gui.simbench.Endpoints``).
    emit : where every controller's events go.
    cal : the LiDAR's angle table (path or loaded); None: xyz is NaN.
    """

    NAMES = ("polarizer", "camera", "lidar")

    def __init__(self, endpoints: Any, *, emit: Emit, cal: str | AngleTable | None = None,
                 retry_s: float = 1.0) -> None:
        self.emit = emit
        self.retry_s = retry_s
        # connect/retarget (job threads: a capture's end, a replay) against end (the window
        # closing, GUI thread): once ended, no controller is made or started again.
        self._lock = threading.RLock()
        self.ended = False
        self._make(endpoints, cal)

    def retarget(self, endpoints: Any, *, cal: str | AngleTable | None = None,
                 leave: dict[str, str] | None = None) -> None:
        """Close every controller and make new ones for ``endpoints`` (a replay, other
        devices), connected but those in ``leave`` ({device: why}, shown as its light's
        reason); the pages keep this object, so they follow."""
        self.close()
        with self._lock:
            if self.ended:
                return
            self._make(endpoints, cal)
            self.connect_all(leave=leave)

    def _make(self, endpoints: Any, cal: str | AngleTable | None) -> None:
        retry_s, emit = self.retry_s, self.emit
        self.endpoints = endpoints
        self.cal = cal
        self.polarizer = (PolarizerController(endpoints.polarizer, emit=emit, retry_s=retry_s)
                          if endpoints.polarizer else None)
        self.camera = (CameraController(endpoints.camera, emit=emit, retry_s=retry_s)
                       if endpoints.camera else None)
        self.lidar = (LidarController(endpoints.lidar, emit=emit, cal=cal, retry_s=retry_s)
                      if endpoints.lidar else None)

    def get(self, name: str) -> DeviceController | None:
        if name not in self.NAMES:
            raise ValueError(f"device: {name!r}; one of {', '.join(self.NAMES)}")
        ctl: DeviceController | None = getattr(self, name)
        return ctl

    def connect(self, name: str) -> None:
        """Start ``name``'s controller; nothing once :meth:`end` was called."""
        with self._lock:
            if self.ended:
                log.info("%s: not connected, the app is closing", name)
                return
            ctl = self.get(name)
            if ctl is None:
                self.emit(health.off(name, f"no {name} given"))
                return
            ctl.start()

    def disconnect(self, name: str) -> None:
        ctl = self.get(name)
        if ctl is not None:
            ctl.stop(timeout_s=None)

    def connect_all(self, *, leave: dict[str, str] | None = None) -> None:
        """Connect every device but those in ``leave`` ({device: why}: its light's reason)."""
        for name in self.NAMES:
            if leave and name in leave:
                self.emit(health.off(name, leave[name]))
            else:
                self.connect(name)

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop every controller and wait for each (a capture borrowing the devices; the
        set can be connected again)."""
        self._stop_all(self._controllers(), timeout_s)

    def end(self, timeout_s: float = 5.0) -> None:
        """Stop every controller for good and wait for each (at exit): a ``connect`` or
        ``retarget`` after this, from a capture or replay ending late, does nothing."""
        with self._lock:
            self.ended = True
            ctls = self._controllers()
            for c in ctls:
                c.end(timeout_s=None)
        self._stop_all(ctls, timeout_s)

    def _controllers(self) -> list[DeviceController]:
        return [c for c in (self.polarizer, self.camera, self.lidar) if c is not None]

    @staticmethod
    def _stop_all(ctls: list[DeviceController], timeout_s: float) -> None:
        for c in ctls:
            c.stop(timeout_s=None)
        for c in ctls:
            c.stop(timeout_s=timeout_s)
