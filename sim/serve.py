"""The live simulated bench (``polarfuse sim serve``): the devices in real time on their wires.

The controller (the firmware core's host build with its simulated shaft) on a pty, the LiDAR on
UDP to a loopback port with the device's pacing and its angle table on a TCP port (the device's
3000, spec §4.2), the camera on a local TCP frame stream. The devices, their clock and their
constants are ``sim.bench``'s, shared with ``render_session``.

Each device can be unplugged and plugged back on its own, so capture and the GUI can be tried
against one device going away (``Bench.stop_device`` / ``start_device`` / ``reset_polarizer``):

- ``camera``: the frame stream closes (a client's ``read`` raises ``LinkLost``) and new
  connections are refused; plugged back, the same port serves again, sequence numbers from 0 as
  a capture card that re-enumerates.
- ``lidar``: no data packets, no heartbeat, the table port closed; plugged back, it fires again
  from the next 100 ms frame boundary.
- ``polarizer``: the pty closes and its link vanishes (the driver raises ``LinkLost``), the MCU
  runs on; plugged back, a new pty behind the same link. ``reset`` restarts the MCU (it comes
  back unhomed, its link drops and returns after 0.2 s).

The command line takes the same requests as JSON lines on stdin (``Bench.control``), e.g.
``{"cmd": "stop", "device": "camera"}``, ``{"cmd": "start", "device": "camera"}``,
``{"cmd": "reset", "device": "polarizer"}``, ``{"cmd": "status"}``, and answers each with one
JSON line on stdout: ``{"ok": true, ..., "devices": {"camera": "stopped", ...}}`` or
``{"ok": false, "error": "..."}``; the status answer carries ``stats`` (``Bench.stats``: frames
planned, rendered, skipped behind, dropped for slow clients, LiDAR packets sent).

The camera renders in a process of its own (its numpy work would otherwise share one interpreter
lock with the pty server and the LiDAR's pacing); that process dies with its parent, ``kill -9``
included (``PR_SET_PDEATHSIG``), and never holds the parent's stdin or stdout.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import logging
import math
import multiprocessing
import os
import signal
import socket
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from sim.bench import LIDAR_PTP_EPOCH_S, LIDAR_SRC, BenchClock, Devices, default_cal_path
from sim.camera import FRAME_S, CameraSim, plan_frame
from sim.controller import PtyController
from sim.ml30s_calserver import CalServer
from sim.ml30s_wire import (
    FRAME_PERIOD_NS,
    HEARTBEAT_PORT,
    PACKET_INTERVAL_NS,
    PACKETS_PER_FRAME,
    encode_frame,
    encode_heartbeat,
)
from sim.wires import Busy, FrameServer, UdpPacer, check_wires, listen_tcp

log = logging.getLogger(__name__)

__all__ = ["DEVICES", "Bench", "check_wires", "die_with_parent"]

LIDAR_SERIAL = "Z1AS0000SIM0000000"  # the ML30S serial scheme (ml30s.md §1.1), marked simulated
DEVICES = ("camera", "lidar", "polarizer")
# Frames the camera process may fall behind by before it drops one: a V4L2 card's ring of
# buffers (4 to 32 on capture cards; 8 is 320 ms at 25 fps). With 1, a render held ~80 ms by a
# loaded core dropped a frame; with 4, 18 frames in 60 s still went at a load of 4.4.
BACKLOG_FRAMES = 8
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent_pid: int) -> None:
    """In a forked child: be killed when the parent dies (even by SIGKILL), and leave the
    parent's stdin/stdout alone, so nobody waits on a pipe that a dead bench's child holds."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)
    # The parent's handlers came along with the fork; this process is stopped by its parent.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    null = os.open(os.devnull, os.O_RDWR)
    os.dup2(null, 0)
    os.dup2(null, 1)
    os.close(null)


class _CameraWorker:
    """The camera process: renders each planned frame and serves it while plugged in.

    Requests on the pipe: ``("plan", FramePlan)`` (no answer), ``("unplug",)``, ``("replug",)``,
    ``("stats",)`` (each answered), ``None`` to quit.
    """

    def __init__(self, camera: CameraSim, srv: socket.socket, conn: Connection) -> None:
        self.camera, self.conn = camera, conn
        self.host, self.port = srv.getsockname()[:2]
        self.frames: FrameServer | None = FrameServer(sock=srv)
        self.render_s: list[float] = []
        self.render_cpu_s = 0.0
        self.skipped = 0

    def run(self) -> None:
        pending: collections.deque[tuple[Any, ...]] = collections.deque()
        try:
            while True:
                try:
                    msgs = [] if pending else [self.conn.recv()]
                    while self.conn.poll(0):
                        msgs.append(self.conn.recv())
                except EOFError:
                    break
                if None in msgs:
                    break
                for m in msgs:
                    if m[0] == "plan":
                        pending.append(m)
                    else:
                        self._handle(m)
                # Behind (a loaded machine took the core a while): the plans wait, as exposed
                # frames wait in a card's ring of buffers, and are rendered in turn; only past
                # BACKLOG_FRAMES does the oldest go, a dropped frame, so the stream's latency
                # stays bounded.
                while len(pending) > BACKLOG_FRAMES:
                    pending.popleft()
                    self.skipped += 1
                if pending:
                    self._handle(pending.popleft())
        finally:
            if self.frames is not None:
                self.frames.close()

    def _handle(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "plan":
            if self.frames is None:
                return
            t0, c0 = time.perf_counter(), time.process_time()
            frame = self.camera.render_plan(msg[1])
            self.render_s.append(time.perf_counter() - t0)
            self.render_cpu_s += time.process_time() - c0
            self.frames.publish(frame)
        elif kind == "unplug":
            if self.frames is not None:
                self.frames.close()
                self.frames = None
            self.conn.send(("ok",))
        elif kind == "replug":
            try:
                if self.frames is None:
                    srv = listen_tcp(self.host, self.port, what="camera port")
                    self.frames = FrameServer(sock=srv)
                self.conn.send(("ok",))
            except Busy as exc:
                self.conn.send(("error", str(exc)))
        elif kind == "stats":
            self.conn.send(("ok", self.stats()))

    def stats(self) -> dict[str, float]:
        r = np.asarray(self.render_s) * 1e3
        if r.size == 0:
            return {"frames_rendered": 0}
        return {"frames_rendered": int(r.size), "render_ms_mean": float(r.mean()),
                "render_ms_p95": float(np.percentile(r, 95)), "render_ms_max": float(r.max()),
                "render_cpu_ms_mean": self.render_cpu_s * 1e3 / r.size,
                "frames_skipped_behind": self.skipped,
                "frames_dropped_for_slow_clients": (self.frames.dropped
                                                    if self.frames is not None else 0)}


def _camera_main(camera: CameraSim, srv: socket.socket, conn: Connection,
                 parent_pid: int) -> None:
    die_with_parent(parent_pid)
    _CameraWorker(camera, srv, conn).run()


class Bench:
    """The three devices served in real time on their wires (``polarfuse sim serve``).

    Parameters
    ----------
    devices : the scene's devices.
    lidar_dest : (host, port) the LiDAR sends its UDP packets to.
    camera_port : TCP port of the frame stream (0: any free port).
    pty_link : a stable symlink for the controller's pty; None: the pty's own name.
    heartbeat_port : UDP port on the LiDAR's destination host for its 1 Hz heartbeat.
    cal_port : TCP port on 127.0.0.1 serving the LiDAR's angle table (0: any free port; None:
        not served).
    cal : the ``.cal`` file behind ``devices.table`` (default: the shared A1 table).

    ``sim.wires.Busy`` when the camera port, the table port or the link is another process's
    (nothing is left running then). Build it in the thread that keeps it: its camera process
    is tied to that thread's life.
    """

    def __init__(self, devices: Devices, *, lidar_dest: tuple[str, int],
                 camera_port: int = 0, pty_link: str | None = None,
                 heartbeat_port: int = HEARTBEAT_PORT, cal_port: int | None = None,
                 cal: str | os.PathLike[str] | None = None) -> None:
        self.dev = devices
        self.lidar_dest = lidar_dest
        self.heartbeat_port = heartbeat_port
        self.vc = devices.controller()
        self.pty = PtyController(self.vc, pty_link)  # a held link fails here, before any fork
        self._cal_path = Path(cal) if cal is not None else default_cal_path()
        self._cal_port = cal_port
        self.calserver: CalServer | None = None
        self._pipe_lock = threading.Lock()
        try:
            srv = listen_tcp("127.0.0.1", camera_port, what="camera port")
        except BaseException:
            self.pty.stop()
            raise
        self.camera_url = "tcp://{}:{}".format(*srv.getsockname()[:2])
        # Forked before any thread or socket of the bench's own exists (the child would hold
        # the table port open after an unplug), so the child holds no lock another thread had.
        ctx = multiprocessing.get_context("fork")
        self._plans, child_end = ctx.Pipe()
        self._camera_proc = ctx.Process(target=_camera_main,
                                        args=(devices.camera, srv, child_end, os.getpid()),
                                        name="sim camera", daemon=True)
        self._camera_proc.start()
        child_end.close()
        srv.close()
        self.udp = UdpPacer(lidar_dest)
        self._stop = threading.Event()
        self._plugged = {name: threading.Event() for name in DEVICES}
        for ev in self._plugged.values():
            ev.set()
        self._threads: list[threading.Thread] = []
        self.camera_frames = 0
        self.lidar_frames = 0
        self.camera_late = 0
        self._camera_stats: dict[str, Any] = {}
        try:
            self._start_calserver()
        except BaseException:
            self.stop()
            raise

    def _start_calserver(self) -> None:
        if self._cal_port is None:
            return
        try:
            self.calserver = CalServer(self._cal_path, port=self._cal_port)
        except OSError as exc:
            why = os.strerror(exc.errno or 0)
            raise Busy(f"LiDAR table port 127.0.0.1:{self._cal_port}: {why} (another process "
                       "has it; give another port, or 0 for a free one)") from exc
        self._cal_port = self.calserver.address[1]  # a replug serves on the same port

    def start(self) -> dict[str, Any]:
        """Start every device; returns the line ``{"polarizer", "lidar", "camera"}`` to print."""
        self.pty_path = self.pty.start()
        # One clock: bench seconds are the controller's, which the pty server runs in real time.
        self.clock = BenchClock.start()
        self._t0_bench = self.vc.now_s
        for target, name in ((self._camera_loop, "sim camera"), (self._lidar_loop, "sim lidar")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self.endpoints()

    def endpoints(self) -> dict[str, Any]:
        """Where each device is: ``{"polarizer": PTY, "lidar": {"host", "port"[, "tcp_port"]},
        "camera": URL}`` (``tcp_port``: the angle table's, when served)."""
        lidar: dict[str, Any] = {"host": self.lidar_dest[0], "port": self.lidar_dest[1]}
        if self.calserver is not None or self._cal_port is not None:
            lidar["tcp_port"] = self._cal_port
        return {"polarizer": self.pty_path, "lidar": lidar, "camera": self.camera_url}

    # -- one device at a time ------------------------------------------------------------------
    def device_states(self) -> dict[str, str]:
        """``"running"`` or ``"stopped"`` per device."""
        return {n: "running" if ev.is_set() else "stopped" for n, ev in self._plugged.items()}

    def stop_device(self, name: str) -> None:
        """Unplug ``name`` (one of ``DEVICES``); its clients see it go as on hardware."""
        ev = self._device(name)
        if not ev.is_set():
            return
        ev.clear()
        if name == "camera":
            self._camera_request(("unplug",))
        elif name == "lidar":
            if self.calserver is not None:
                self.calserver.close()
                self.calserver = None
        else:
            self.pty.unplug(replug_after_s=None)
        log.info("sim %s unplugged", name)

    def start_device(self, name: str) -> None:
        """Plug ``name`` back in on the same port, link or URL (``Busy`` if another took it)."""
        ev = self._device(name)
        if ev.is_set():
            return
        if name == "camera":
            self._camera_request(("replug",))
        elif name == "lidar":
            self._start_calserver()
        else:
            self.pty_path = self.pty.replug()
        ev.set()
        log.info("sim %s plugged back", name)

    def reset_polarizer(self) -> None:
        """Restart the MCU: unhomed after, its link drops and is back 0.2 s later."""
        if not self._plugged["polarizer"].is_set():
            raise ValueError("polarizer: unplugged; start it before resetting it")
        self.pty.reset()

    def control(self, request: dict[str, Any]) -> dict[str, Any]:
        """One control request (module docstring) → its answer; never raises for a bad one."""
        try:
            cmd = request.get("cmd") if isinstance(request, dict) else None
            device = request.get("device") if isinstance(request, dict) else None
            if cmd in ("stop", "start"):
                (self.stop_device if cmd == "stop" else self.start_device)(str(device))
            elif cmd == "reset":
                if device != "polarizer":
                    raise ValueError(f"reset: only the polarizer resets, not {device!r}")
                self.reset_polarizer()
            elif cmd != "status":
                raise ValueError(f"cmd: {cmd!r} is not one of stop, start, reset, status")
        except (ValueError, Busy) as exc:
            return {"ok": False, "error": str(exc), "devices": self.device_states()}
        answer: dict[str, Any] = {"ok": True, "cmd": cmd, "devices": self.device_states(),
                                  "endpoints": self.endpoints()}
        if cmd == "status":  # the sender's own frame accounting, beside what a receiver counts
            answer["stats"] = self.stats()
        if device is not None:
            answer["device"] = device
        return answer

    def _device(self, name: str) -> threading.Event:
        if name not in self._plugged:
            raise ValueError(f"device: {name!r} is not one of {', '.join(DEVICES)}")
        return self._plugged[name]

    def _camera_request(self, msg: tuple[Any, ...]) -> tuple[Any, ...]:
        with self._pipe_lock:
            self._plans.send(msg)
            if not self._plans.poll(5.0):
                raise Busy("sim camera process: no answer within 5 s")
            reply: tuple[Any, ...] = self._plans.recv()
        if reply[0] == "error":
            raise Busy(reply[1])
        return reply

    # -- the devices' own loops ----------------------------------------------------------------
    def now_s(self) -> float:
        return self._t0_bench + self.clock.now_s()

    def _angle_at(self, t_s: np.ndarray) -> np.ndarray:
        # The pty thread advances the controller; ask only about times it has reached.
        with self.pty.lock:
            return self.vc.true_angle_deg(np.minimum(t_s, self.vc.now_s))

    def _sleep_until(self, t_s: float) -> bool:
        wait = t_s - self.now_s()
        return not (wait > 0 and self._stop.wait(wait))

    def _wait_plugged(self, name: str) -> bool:
        """Block while ``name`` is unplugged; False once the bench stops."""
        ev = self._plugged[name]
        while not ev.wait(0.05):
            if self._stop.is_set():
                return False
        return not self._stop.is_set()

    def _camera_loop(self) -> None:
        seq = 0
        t_first = math.ceil(self.now_s() / FRAME_S) * FRAME_S
        host_t0_ns = self.clock.wall_t0_ns - round(self._t0_bench * 1e9)
        while not self._stop.is_set():
            if not self._plugged["camera"].is_set():
                if not self._wait_plugged("camera"):
                    break
                # Back on the grid, numbering from 0 as a re-enumerated card does.
                seq, t_first = 0, math.ceil(self.now_s() / FRAME_S) * FRAME_S
            t0 = t_first + seq * FRAME_S
            if not self._sleep_until(t0 + FRAME_S):
                break
            if self.now_s() > t0 + 2 * FRAME_S:
                self.camera_late += 1
            plan = plan_frame(seq=seq, t0_s=t0, angle_at=self._angle_at, host_t0_ns=host_t0_ns)
            try:
                with self._pipe_lock:
                    if self._plugged["camera"].is_set():
                        self._plans.send(("plan", plan))
            except (BrokenPipeError, OSError):
                log.warning("sim camera process is gone")
                break
            self.camera_frames += 1
            seq += 1

    def _lidar_loop(self) -> None:
        period = FRAME_PERIOD_NS / 1e9
        t_first = math.ceil(self.now_s() / period) * period
        k = 0
        offsets = np.arange(PACKETS_PER_FRAME) * PACKET_INTERVAL_NS / 1e9
        beat = encode_heartbeat(serial=LIDAR_SERIAL, lidar_ip=LIDAR_SRC[0],
                                dest_ip=self.lidar_dest[0], dest_port=self.lidar_dest[1])
        while not self._stop.is_set():
            if not self._plugged["lidar"].is_set():
                if not self._wait_plugged("lidar"):
                    break
                k = math.ceil((self.now_s() - t_first) / period)  # the next frame boundary
            t0 = t_first + k * period
            if k % 10 == 0:  # about once a second, to the heartbeat port on the same host
                self.udp.send_to(beat, (self.lidar_dest[0], self.heartbeat_port))
            shot = self.dev.lidar.frame()
            pkts = encode_frame(shot.raw19, shot.flags13,
                                t0_ns=round((LIDAR_PTP_EPOCH_S + t0) * 1e9))
            if not self._sleep_until(t0):
                break
            plugged = self._plugged["lidar"]
            self.udp.send_at(pkts, t0 + offsets, self.now_s, keep_going=plugged.is_set)
            self.lidar_frames += 1
            k += 1

    def stats(self) -> dict[str, Any]:
        """Counts so far, and the camera process's render times (ms) while it runs."""
        if self._camera_proc.is_alive():
            with contextlib.suppress(Busy, OSError, EOFError):
                self._camera_stats = self._camera_request(("stats",))[1]
        return {"camera_frames": self.camera_frames, "lidar_frames": self.lidar_frames,
                "lidar_packets": self.udp.sent, "lidar_late_packets": self.udp.late,
                "camera_late_frames": self.camera_late, **self._camera_stats}

    def stop(self) -> None:
        if self._stop.is_set():
            return
        with contextlib.suppress(Exception):
            self.stats()  # the camera process's last figures, before it goes
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        with contextlib.suppress(BrokenPipeError, OSError), self._pipe_lock:
            self._plans.send(None)
        self._camera_proc.join(timeout=2.0)
        if self._camera_proc.is_alive():
            self._camera_proc.terminate()
            self._camera_proc.join(timeout=1.0)
        self._plans.close()
        self.udp.close()
        if self.calserver is not None:
            self.calserver.close()
        self.pty.stop()
        self.vc.close()

    def __enter__(self) -> Bench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
