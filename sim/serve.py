"""The live simulated bench (``polarfuse sim serve``): the devices in real time on their wires.

The controller (the firmware core's host build with its simulated shaft) on a pty, the LiDAR on
UDP to a loopback port with the device's pacing, the camera on a local TCP frame stream. The
devices, their clock and their constants are ``sim.bench``'s, shared with ``render_session``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import socket
import threading
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from sim.bench import LIDAR_PTP_EPOCH_S, LIDAR_SRC, BenchClock, Devices
from sim.camera import FRAME_S, CameraSim, plan_frame
from sim.controller import PtyController
from sim.ml30s_wire import (
    FRAME_PERIOD_NS,
    HEARTBEAT_PORT,
    PACKET_INTERVAL_NS,
    PACKETS_PER_FRAME,
    encode_frame,
    encode_heartbeat,
)
from sim.wires import FrameServer, UdpPacer

log = logging.getLogger(__name__)

LIDAR_SERIAL = "Z1AS0000SIM0000000"  # the ML30S serial scheme (ml30s.md §1.1), marked simulated


def _camera_worker(camera: CameraSim, srv: socket.socket, plans: Connection) -> None:
    """The camera process: render each planned frame and serve it on ``srv``."""
    frames = FrameServer(sock=srv)
    try:
        while True:
            try:
                plan = plans.recv()
            except EOFError:
                break
            if plan is None:
                break
            frames.publish(camera.render_plan(plan))
    finally:
        frames.close()


class Bench:
    """The three devices served in real time on their wires (``polarfuse sim serve``).

    Parameters
    ----------
    devices : the scene's devices.
    lidar_dest : (host, port) the LiDAR sends its UDP packets to.
    camera_port : TCP port of the frame stream (0: any free port).
    pty_link : a stable symlink for the controller's pty; None: the pty's own name.
    heartbeat_port : UDP port on the LiDAR's destination host for its 1 Hz heartbeat.
    """

    def __init__(self, devices: Devices, *, lidar_dest: tuple[str, int],
                 camera_port: int = 0, pty_link: str | None = None,
                 heartbeat_port: int = HEARTBEAT_PORT) -> None:
        self.dev = devices
        # The camera renders in a process of its own, forked before any thread starts here:
        # its numpy work would otherwise contend for one interpreter lock with the pty server
        # and the LiDAR's packet pacing. It gets each frame's plan (field angles, times) here.
        srv = socket.create_server(("127.0.0.1", camera_port))
        self.camera_url = "tcp://{}:{}".format(*srv.getsockname()[:2])
        ctx = multiprocessing.get_context("fork")
        self._plans, child_end = ctx.Pipe()
        self._camera_proc = ctx.Process(target=_camera_worker, args=(devices.camera, srv,
                                                                    child_end),
                                        name="sim camera", daemon=True)
        self._camera_proc.start()
        child_end.close()
        srv.close()
        self.vc = devices.controller()
        self.pty = PtyController(self.vc, pty_link)
        self.udp = UdpPacer(lidar_dest)
        self.lidar_dest = lidar_dest
        self.heartbeat_port = heartbeat_port
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.camera_frames = 0
        self.lidar_frames = 0
        self.camera_late = 0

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
        return {"polarizer": self.pty_path,
                "lidar": {"host": self.lidar_dest[0], "port": self.lidar_dest[1]},
                "camera": self.camera_url}

    def now_s(self) -> float:
        return self._t0_bench + self.clock.now_s()

    def _angle_at(self, t_s: np.ndarray) -> np.ndarray:
        # The pty thread advances the controller; ask only about times it has reached.
        with self.pty.lock:
            return self.vc.true_angle_deg(np.minimum(t_s, self.vc.now_s))

    def _sleep_until(self, t_s: float) -> bool:
        wait = t_s - self.now_s()
        return not (wait > 0 and self._stop.wait(wait))

    def _camera_loop(self) -> None:
        seq = 0
        t_first = math.ceil(self.now_s() / FRAME_S) * FRAME_S
        while not self._stop.is_set():
            t0 = t_first + seq * FRAME_S
            if not self._sleep_until(t0 + FRAME_S):
                break
            if self.now_s() > t0 + 2 * FRAME_S:
                self.camera_late += 1
            plan = plan_frame(seq=seq, t0_s=t0, angle_at=self._angle_at,
                              host_t0_ns=self.clock.wall_t0_ns - round(self._t0_bench * 1e9))
            try:
                self._plans.send(plan)
            except (BrokenPipeError, OSError):
                log.warning("sim camera process is gone")
                break
            self.camera_frames += 1
            seq += 1

    def _lidar_loop(self) -> None:
        period = FRAME_PERIOD_NS / 1e9
        k = 0
        t_first = math.ceil(self.now_s() / period) * period
        offsets = np.arange(PACKETS_PER_FRAME) * PACKET_INTERVAL_NS / 1e9
        beat = encode_heartbeat(serial=LIDAR_SERIAL, lidar_ip=LIDAR_SRC[0],
                                dest_ip=self.lidar_dest[0], dest_port=self.lidar_dest[1])
        while not self._stop.is_set():
            t0 = t_first + k * period
            if k % 10 == 0:  # about once a second, to the heartbeat port on the same host
                self.udp.send_to(beat, (self.lidar_dest[0], self.heartbeat_port))
            shot = self.dev.lidar.frame()
            pkts = encode_frame(shot.raw19, shot.flags13,
                                t0_ns=round((LIDAR_PTP_EPOCH_S + t0) * 1e9))
            if not self._sleep_until(t0):
                break
            self.udp.send_at(pkts, t0 + offsets, self.now_s)
            self.lidar_frames += 1
            k += 1

    def stats(self) -> dict[str, Any]:
        return {"camera_frames": self.camera_frames, "lidar_frames": self.lidar_frames,
                "lidar_packets": self.udp.sent, "lidar_late_packets": self.udp.late,
                "camera_late_frames": self.camera_late}

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        with contextlib.suppress(BrokenPipeError, OSError):
            self._plans.send(None)
        self._camera_proc.join(timeout=2.0)
        if self._camera_proc.is_alive():
            self._camera_proc.terminate()
            self._camera_proc.join(timeout=1.0)
        self._plans.close()
        self.udp.close()
        self.pty.stop()
        self.vc.close()

    def __enter__(self) -> Bench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
