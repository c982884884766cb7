"""``sim render``: the simulated devices in virtual time, captured by the one capture sequence.

The simulator supplies devices only (``sim.bench.Devices``: the scene's camera, LiDAR and
polarizer controller; ``sim.vtime``: the bench clock; ``sim.virtual``: the camera and LiDAR as
sources on it; ``sim.controller.VirtualLink``: the controller's serial link on it). Everything a
capture does — connect, home, move, choose frames, average, record — is ``app.acquire``'s, the
same code that runs on the real bench; bench time is advanced by whoever waits, not by sleeping,
so a render runs faster than real time. The simulator's ground truth is added to the session at
the end (``truth.json``, ``truth.npz``), never read by the capture.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.acquire import (
    MAX_FRAMES_PER_ANGLE,
    NOMINAL_ANGLES_DEG,
    BenchDevices,
    CameraTiming,
    CaptureController,
    CaptureEvent,
    CaptureSettings,
)
from drivers.errors import LinkLost
from drivers.ml30s.calibration import AngleTable
from drivers.session import SessionWriter
from sim.bench import LIDAR_DST, LIDAR_PTP_EPOCH_S, LIDAR_SRC, Devices
from sim.camera import FIELD_S, FRAME_S
from sim.controller import VirtualLink
from sim.virtual import CAMERA_LATENCY_S, VirtualCamera, VirtualLidar
from sim.vtime import VirtualClock

log = logging.getLogger(__name__)

LUX_MAX = 1e5  # full daylight; above it every pixel is white and the photon count overflows
Fault = tuple[str, float, float]
"""(kind, angle_deg, delay_s): ``"unplug"`` or ``"reset"`` of the polarizer controller,
``delay_s`` of bench time after the move to ``angle_deg`` was reached."""


def check_render_args(*, lux: float | None, frames_per_angle: int) -> None:
    """Refuse out-of-range values before anything is built, naming the argument."""
    if lux is not None and not (0 < lux <= LUX_MAX and math.isfinite(lux)):
        raise ValueError(f"--lux: must be in (0, {LUX_MAX:g}] lx, got {lux!r}")
    if not 1 <= frames_per_angle <= MAX_FRAMES_PER_ANGLE:
        raise ValueError(f"--frames-per-angle: must be in 1..{MAX_FRAMES_PER_ANGLE}, "
                         f"got {frames_per_angle!r}")


class VirtualBench:
    """One scene's devices on one bench clock, opened the way a capture opens real ones.

    Parameters
    ----------
    dev : the scene's devices.
    truth_meta : the camera puts its true angles in each frame's ``meta`` (the capture must not
        need them: a test turns them off).
    """

    def __init__(self, dev: Devices, *, truth_meta: bool = True) -> None:
        self.dev = dev
        self.clock = VirtualClock()
        self.vc = dev.controller()
        self.clock.add(self.vc)
        self.truth_meta = truth_meta
        self.link: VirtualLink | None = None
        self.camera: VirtualCamera | None = None
        self.lidar: VirtualLidar | None = None
        self._replug_at_s = -1.0
        self.frame_truth: dict[int, dict[str, Any]] = {}

    def open_link(self) -> VirtualLink:
        if self.clock.now_s < self._replug_at_s:
            raise LinkLost("virtual controller: unplugged")
        self.link = VirtualLink(self.vc, clock=self.clock)
        return self.link

    def open_camera(self) -> VirtualCamera:
        self.camera = VirtualCamera(self.dev.camera, self.clock, self.vc.true_angle_deg,
                                    latency_s=CAMERA_LATENCY_S, truth_meta=self.truth_meta)
        self.camera.on_plan = self._note_truth
        return self.camera

    def _note_truth(self, seq: int, meta: dict[str, Any]) -> None:
        self.frame_truth[seq] = {"angle_start_deg": meta["angle_start_deg"],
                                 "angle_end_deg": meta["angle_end_deg"],
                                 "moving": bool(meta["moving"])}

    def open_lidar(self, record: Path, cal: AngleTable | None) -> VirtualLidar:
        self.lidar = VirtualLidar(self.dev.lidar, self.clock, cal=cal, record=record,
                                  src=LIDAR_SRC, dst=LIDAR_DST, ptp_epoch_s=LIDAR_PTP_EPOCH_S)
        return self.lidar

    def set_light(self, on: bool) -> None:
        assert self.camera is not None
        self.camera.set_light(on)

    def unplug(self, *, replug_after_s: float = 0.2) -> None:
        """Pull the controller's cable; a new link opens ``replug_after_s`` later."""
        log.info("simulated unplug at bench %.3f s", self.clock.now_s)
        self._replug_at_s = self.clock.now_s + replug_after_s
        if self.link is not None:
            self.link.unplug()

    def reset(self, *, replug_after_s: float = 0.2) -> None:
        """Reset the MCU; its USB link drops and comes back as after an unplug."""
        self.vc.reset()
        self.unplug(replug_after_s=replug_after_s)

    def devices(self) -> BenchDevices:
        cam = self.dev.camera
        return BenchDevices(
            clock=self.clock, polarizer_link=self.open_link, camera=self.open_camera,
            lidar=self.open_lidar, lidar_cal=self.dev.table.text, light=self.set_light,
            info={"polarizer": {"port": "virtual", "simulated": True},
                  "lidar": {"model": "ML30S-A1", "type_byte": 4, "simulated": True,
                            "src": list(LIDAR_SRC), "dst": list(LIDAR_DST)},
                  "camera": {"model": "WAT-902H2 + PAL capture card", "simulated": True,
                             "size": [cam.params.width, cam.params.height]}})

    def close(self) -> None:
        self.vc.close()


def sim_timing(dev: Devices) -> CameraTiming:
    """The sim camera's timing model: two 20 ms fields, delivered 12 ms after the second."""
    p = dev.camera.params
    return CameraTiming(exposure_s=2 * FIELD_S, latency_s=CAMERA_LATENCY_S,
                        field_order="top-first", frame_period_s=FRAME_S,
                        size_px=(p.width, p.height))


def _truth_writer(bench: VirtualBench) -> Callable[[SessionWriter, CaptureController], None]:
    def write(w: SessionWriter, ctl: CaptureController) -> None:
        dev, vc = bench.dev, bench.vc
        true_axis: dict[str, float] = {}
        for key, stamps in ctl.kept_t_ns.items():
            a = float(key)
            start_s = (np.asarray([ctl.settings.timing.exposure_start_ns(t) for t in stamps])
                       - bench.clock.wall_t0_ns) / 1e9
            axis = float(np.mean(vc.true_angle_deg(start_s + FRAME_S / 2)))
            # The axis is 180°-periodic: report the value nearest the nominal angle.
            true_axis[key] = a + (axis - a + 90.0) % 180.0 - 90.0
        truth = dev.truth_json()
        truth["polarization"]["true_axis_deg"] = true_axis
        truth["lidar"] = {"table": "streams/lidar.cal", "ptp_epoch_s": LIDAR_PTP_EPOCH_S,
                          "frames": ctl.counts["lidar_frames"]}
        truth["camera_frames"] = {str(k): v for k, v in sorted(bench.frame_truth.items())}
        w.write_json("truth.json", truth)
        arrays = dev.camera.truth_arrays()
        arrays["lidar_true_azimuth_deg"] = dev.lidar.true_azimuth_deg.astype(np.float32)
        arrays["lidar_true_elevation_deg"] = dev.lidar.true_elevation_deg.astype(np.float32)
        hits = dev.lidar.hits_for_truth()
        arrays["lidar_range_m"] = np.where(hits.hit, hits.t_m, np.nan).astype(np.float32)
        arrays["lidar_object_id"] = hits.obj.astype(np.int16)
        w.write_npz("truth.npz", **arrays)
    return write


def make_render(
    out: str | os.PathLike[str], *, scene: str = "glass-cart", seed: int = 0,
    lux: float | None = None, frames_per_angle: int = 4, pose: int | None = None,
    cal: str | os.PathLike[str] | None = None, settle_s: float = 0.06,
    angles_deg: tuple[float, ...] = NOMINAL_ANGLES_DEG, dark_frames: int = 0,
    overwrite: bool = False, faults: Sequence[Fault] = (), truth_meta: bool = True,
    on_event: Callable[[CaptureEvent], None] | None = None,
) -> tuple[CaptureController, VirtualBench]:
    """The capture of a simulated session, ready to ``run()`` (see :func:`render_session`)."""
    check_render_args(lux=lux, frames_per_angle=frames_per_angle)
    dev = Devices.build(scene, seed=seed, lux=lux, pose=pose, cal=cal)
    bench = VirtualBench(dev, truth_meta=truth_meta)
    settings = CaptureSettings(angles_deg=angles_deg, frames_per_angle=frames_per_angle,
                               settle_s=settle_s, dark_frames=dark_frames, timing=sim_timing(dev))
    pending = list(faults)

    def events(ev: CaptureEvent) -> None:
        if ev.kind == "angle_reached":
            for f in [f for f in pending if f[1] == ev.angle_deg]:
                pending.remove(f)
                action = bench.unplug if f[0] == "unplug" else bench.reset
                bench.clock.at(bench.clock.now_s + f[2], action)
        if on_event is not None:
            on_event(ev)

    ctl = CaptureController(
        Path(out), bench.devices(), settings=settings, on_event=events, overwrite=overwrite,
        extra_manifest={"scene": dev.scene.name, "seed": seed, "lux": dev.scene.lux,
                        "settle_s": settle_s, "pose": pose, "virtual_time": True},
        black_level_dn=dev.camera.params.black_dn, finalize=_truth_writer(bench))
    return ctl, bench


def render_session(out: str | os.PathLike[str], **options: Any) -> dict[str, Any]:
    """Write a simulated session folder (DESIGN.md layout) in virtual time; return a summary.

    Parameters
    ----------
    out : the session folder to create.
    scene : a built-in scene name or a ``.json`` scene file.
    seed : seeds the scene, every device and every noise draw.
    lux : scene illuminance override, lx, in (0, 1e5].
    frames_per_angle : still frames averaged into each ``capture/Innn.tiff``.
    pose : calibration-board pose index (``calib-board``).
    cal : the ML30S angle table (default: the shared A1 table).
    settle_s : frames exposed within this long after a move ends are not kept (physics.md §5.4).
    angles_deg : the polarizer angles, in order.
    dark_frames : frames of a dark capture (the light off) stored as ``capture/dark.tiff``.
    overwrite : replace a session in ``out``.
    faults : polarizer faults to inject (:data:`Fault`).
    truth_meta : whether the sim camera's frames carry their true angles in ``meta``.
    on_event : progress events of the capture.
    """
    t_wall = time.perf_counter()
    ctl, bench = make_render(out, **options)
    try:
        summary = ctl.run()
    finally:
        bench.close()
    return _with_scene(summary, bench, t_wall)


def _with_scene(summary: dict[str, Any], bench: VirtualBench, t_wall: float) -> dict[str, Any]:
    dev = bench.dev
    return {**summary, "scene": dev.scene.name, "seed": dev.seed, "lux": dev.scene.lux,
            "wall_s": round(time.perf_counter() - t_wall, 3)}


def cmd_render(args: argparse.Namespace) -> int:
    """``polarfuse sim render``: the arguments checked before anything is written."""
    from app.cmd_capture import check_session_out, run_controller

    check_render_args(lux=args.lux, frames_per_angle=args.frames_per_angle)
    check_session_out(args.out, overwrite=args.overwrite)
    t_wall = time.perf_counter()
    ctl, bench = make_render(args.out, scene=args.scene, seed=args.seed, lux=args.lux,
                             frames_per_angle=args.frames_per_angle, pose=args.pose,
                             cal=args.cal, overwrite=args.overwrite,
                             dark_frames=getattr(args, "dark", 0) or 0)

    def describe(summary: dict[str, Any]) -> tuple[dict[str, Any], str]:
        s = _with_scene(summary, bench, t_wall)
        return s, (f"{s['session']}: {s['scene']} at {s['lux']:g} lx, {s['camera_frames']} "
                   f"camera frames, {s['lidar_frames']} LiDAR frames, {s['wall_s']:.1f} s")

    try:
        return run_controller(args, ctl, describe)
    finally:
        bench.close()
