"""The simulated camera and LiDAR as sources in virtual time (``sim.vtime``).

Each satisfies the drivers' source interface (iteration, ``read(timeout_s)``, ``is_live``,
``counters()``, ``close()``, a context manager), so the capture sequence reads them exactly as it
reads the capture card and the UDP socket. A ``read`` that finds nothing queued advances the bench
clock to the next delivery (or its timeout) instead of waiting.

- :class:`VirtualCamera`: frames on the 25 Hz grid of bench time from the first boundary after it
  is opened, each exposed over the shaft's TRUE angle and delivered ``latency_s`` after its second
  field ends. Only the plan (field angles, times) is made as time passes; the image is rendered
  when the frame is read, so frames nobody reads cost nothing. A bounded queue drops the oldest
  plan when the reader lags, as a card's buffer ring does (a gap in ``seq``).
- :class:`VirtualLidar`: the LiDAR's 160 packets per 100 ms encoded byte for byte, each written
  to the recording as the socket would have received it, and decoded by the drivers' own frame
  assembler.
"""

from __future__ import annotations

import collections
import copy
import logging
import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.clock import Clock
from drivers.errors import DeviceTimeout, LinkLost
from drivers.ml30s.calibration import AngleTable
from drivers.ml30s.frames import FrameAssembler
from drivers.pcap import PcapWriter
from drivers.types import Frame, LidarFrame, SourceBase
from sim.camera import FRAME_S, AngleAt, CameraSim, FramePlan, plan_frame
from sim.lidar import LidarSim
from sim.ml30s_wire import FRAME_PERIOD_NS, PACKET_INTERVAL_NS, PACKETS_PER_FRAME, encode_frame
from sim.vtime import VirtualClock

log = logging.getLogger(__name__)

CAMERA_LATENCY_S = 0.012  # the card's delivery latency after the second field (physics.md §1.7)
LIDAR_STACK_LATENCY_S = 30e-6  # a packet's host arrival after its fire time


def _next_item(src: Any, timeout_s: float | None) -> Any:
    """Pop ``src``'s next queued item, advancing the bench clock to the next delivery while
    there is none; ``DeviceTimeout`` after ``timeout_s`` bench seconds (None: ten)."""
    if src.closed:
        raise LinkLost(f"{src.url}: source closed")
    clock: VirtualClock = src._vclock
    wait_us = 10_000_000 if timeout_s is None else max(0, math.ceil(timeout_s * 1e6))
    deadline = clock.now_us + wait_us
    while not src._q and clock.now_us < deadline:
        clock.advance_us(min(deadline, src._due_us(src._next)))
    if not src._q:
        raise DeviceTimeout(f"{src.url}: no frame within {timeout_s} s")
    return src._q.popleft()


class VirtualCamera(SourceBase):
    """The simulated camera as a frame source on the bench clock.

    Parameters
    ----------
    camera : the camera model (its noise generator advances with every frame rendered).
    clock : the bench clock; the camera registers itself on it.
    angle_at : the polarizer's TRUE axis angle at bench times (the controller's shaft).
    latency_s : delivery latency after the exposure ends, seconds.
    max_frames : frames the queue holds before the oldest is dropped.
    truth_meta : put the exposure's true angles and ``moving`` in ``Frame.meta`` (what a real
        card cannot send; the capture must not need it).
    """

    is_live = False

    def __init__(self, camera: CameraSim, clock: VirtualClock, angle_at: AngleAt, *,
                 latency_s: float = CAMERA_LATENCY_S, max_frames: int = 64,
                 truth_meta: bool = True) -> None:
        if max_frames < 1:
            raise ValueError(f"max_frames: {max_frames!r} must be >= 1")
        self.url = "virtual:camera"
        self.camera = camera
        self._dark: CameraSim | None = None
        self.light_on = True
        self.clock: Clock = clock
        self._vclock = clock
        self.angle_at = angle_at
        self.latency_s = latency_s
        self.truth_meta = truth_meta
        self._q: collections.deque[tuple[FramePlan, bool]] = collections.deque(maxlen=max_frames)
        self._t_first_s = math.ceil(clock.now_s / FRAME_S - 1e-9) * FRAME_S
        self._next = 0
        self.delivered = 0
        self.dropped = 0
        self.closed = False
        self.on_plan: Callable[[int, dict[str, Any]], None] | None = None  # truth, as planned
        clock.add(self)

    def _due_us(self, k: int) -> int:
        return round((self._t_first_s + (k + 1) * FRAME_S + self.latency_s) * 1e6)

    def advance_us(self, t_us: int) -> None:
        while self._due_us(self._next) <= t_us:
            t0 = self._t_first_s + self._next * FRAME_S
            plan = plan_frame(seq=self._next, t0_s=t0, angle_at=self.angle_at,
                              host_t0_ns=self._vclock.wall_t0_ns, latency_s=self.latency_s)
            if len(self._q) == self._q.maxlen:
                self.dropped += 1
            self._q.append((plan, self.light_on))
            if self.on_plan is not None:
                self.on_plan(plan.seq, plan.meta)
            self._next += 1

    def set_light(self, on: bool) -> None:
        """Switch the scene's light (a dark capture: the lens capped) for frames from now on."""
        self.light_on = bool(on)

    def _dark_camera(self) -> CameraSim:
        # The same chain (gain, fixed pattern, noise generator) with no photons arriving.
        if self._dark is None:
            dark = copy.copy(self.camera)
            dark.A = np.zeros_like(self.camera.A)
            self._dark = dark
        return self._dark

    def read(self, timeout_s: float | None = None) -> Frame:
        """The next frame; ``DeviceTimeout`` when none is due within ``timeout_s`` bench seconds."""
        plan, lit = _next_item(self, timeout_s)
        cam = self.camera if lit else self._dark_camera()
        frame = cam.render_plan(plan)
        self.delivered += 1
        meta = dict(frame.meta) if self.truth_meta else {}
        return Frame(frame.image, frame.t_ns, frame.seq, meta)

    def counters(self) -> dict[str, Any]:
        return {"frames": self.delivered, "dropped": self.dropped}

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._vclock.remove(self)

    def __enter__(self) -> VirtualCamera:
        return self



class VirtualLidar(SourceBase):
    """The simulated ML-30S as a LiDAR source on the bench clock.

    Parameters
    ----------
    lidar : the LiDAR model (one ``frame()`` per 100 ms of bench time).
    clock : the bench clock; the source registers itself on it.
    cal : the angle table the drivers' assembler computes xyz with.
    record : the pcap every packet is written to, as a socket recording would.
    src, dst : the packets' addresses in the recording.
    ptp_epoch_s : the device's (unsynchronised) clock at bench time 0, seconds.
    max_frames : frames the queue holds before the oldest is dropped.
    """

    is_live = False

    def __init__(self, lidar: LidarSim, clock: VirtualClock, *, cal: AngleTable | None,
                 record: str | os.PathLike[str] | None, src: tuple[str, int],
                 dst: tuple[str, int], ptp_epoch_s: float, max_frames: int = 16) -> None:
        self.url = "virtual:lidar"
        self.lidar = lidar
        self.clock: Clock = clock
        self._vclock = clock
        self.assembler = FrameAssembler(cal)
        self._writer = PcapWriter(record) if record is not None else None
        self.src, self.dst, self.ptp_epoch_s = src, dst, ptp_epoch_s
        self._period_s = FRAME_PERIOD_NS / 1e9
        self._last_packet_s = (PACKETS_PER_FRAME - 1) * PACKET_INTERVAL_NS / 1e9
        self._t_first_s = math.ceil(clock.now_s / self._period_s - 1e-9) * self._period_s
        self._next = 0
        self._q: collections.deque[LidarFrame] = collections.deque(maxlen=max_frames)
        self.frames_dropped = 0
        self.datagrams = 0
        self.closed = False
        clock.add(self)

    def _due_us(self, k: int) -> int:
        return round((self._t_first_s + k * self._period_s + self._last_packet_s) * 1e6)

    def advance_us(self, t_us: int) -> None:
        while self._due_us(self._next) <= t_us:
            self._fire(self._t_first_s + self._next * self._period_s)
            self._next += 1

    def _fire(self, t0_s: float) -> None:
        shot = self.lidar.frame()
        pkts = encode_frame(shot.raw19, shot.flags13,
                            t0_ns=round((self.ptp_epoch_s + t0_s) * 1e9))
        for seq in range(PACKETS_PER_FRAME):
            t_ns = self._vclock.host_ns(t0_s + seq * PACKET_INTERVAL_NS / 1e9
                                      + LIDAR_STACK_LATENCY_S)
            payload = pkts[seq].tobytes()
            if self._writer is not None:
                self._writer.write_udp(payload, t_ns, src=self.src, dst=self.dst)
            self.datagrams += 1
            for frame in self.assembler.push(payload, t_ns):
                if len(self._q) == self._q.maxlen:
                    self.frames_dropped += 1
                self._q.append(frame)

    def read(self, timeout_s: float | None = None) -> LidarFrame:
        """The next frame; ``DeviceTimeout`` when none is complete within ``timeout_s``."""
        return _next_item(self, timeout_s)

    def counters(self) -> dict[str, Any]:
        a = self.assembler
        return {"datagrams": self.datagrams, "frames": a.frames_delivered,
                "complete_frames": a.complete_frames, "frames_lost": a.frames_lost,
                "frames_dropped": self.frames_dropped, "packets": a.totals.as_dict()}

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._vclock.remove(self)
        for frame in self.assembler.finish():
            self._q.append(frame)
        if self._writer is not None:
            self._writer.close()

    def __enter__(self) -> VirtualLidar:
        return self

