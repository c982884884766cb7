"""The simulated bench: one clock for the polarizer controller, the camera and the LiDAR.

Bench time is seconds from the bench's start. The polarizer controller (the firmware core's host
build with its simulated shaft, ``sim.controller``) keeps that clock; the camera exposes on a
fixed 25 Hz grid of it and reads the shaft's TRUE angle over each field; the LiDAR fires its
160 packets every 100 ms of it. Host timestamps are taken as for hardware: host wall-clock ns of
the bench's start plus the bench time of the event (plus the card's delivery latency for frames).

``render_session``: everything in virtual time, faster than real time, straight into a session
folder (``drivers.session``): the real polarizer driver moves the shaft to 0/45/90/135° over the
virtual link (every byte logged), the camera streams frames the whole time (frames exposed while
the polarizer moved are kept in the stream and marked in the index, and left out of the per-angle
means), the LiDAR's packets go to ``streams/lidar.pcap``.

The live bench (the same devices in real time on their wires) is ``sim.serve``.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.fileio import shared_data_dir
from drivers.pcap import PcapWriter
from drivers.polarizer import Polarizer
from drivers.polarizer_link import ByteLog
from drivers.session import SessionWriter
from sim.camera import FRAME_S, AngleAt, CameraSim
from sim.controller import VirtualController, VirtualLink
from sim.lidar import LidarSim
from sim.ml30s_wire import (
    FRAME_PERIOD_NS,
    PACKET_INTERVAL_NS,
    PACKETS_PER_FRAME,
    AngleTable,
    directions,
    encode_frame,
    read_angle_table,
)
from sim.scene import Scene, make_scene, scene_truth

log = logging.getLogger(__name__)

NOMINAL_ANGLES_DEG = (0.0, 45.0, 90.0, 135.0)
LIDAR_PTP_EPOCH_S = 36.0  # the A1 sample's unsynchronised PTP clock reads ~36 s (ml30s.md §2.5)
LIDAR_SRC = ("192.168.1.200", 2368)  # the sample device's address and port (ml30s.md §1)
LIDAR_DST = ("255.255.255.255", 2368)
POLARIZATION_CONVENTION = (
    "AoP and polarizer axis measured in the image plane from +u toward -v (counter-clockwise as "
    "displayed); S0=(I0+I45+I90+I135)/2, S1=I0-I90, S2=I45-I135; "
    "theta_axis = zero_offset_deg + handedness * theta_shaft"
)


def default_cal_path() -> Path:
    """The ML30S-A1 table in ``../shared/data/ml30s`` beside the repo (``$POLARFUSE_SHARED``)."""
    return shared_data_dir() / "ml30s" / "ML30S_A1_Default.cal"


@dataclass(frozen=True)
class BenchClock:
    """Bench seconds ↔ host wall-clock ns, and the wall − monotonic offset at the start."""

    wall_t0_ns: int
    mono_t0_ns: int

    @classmethod
    def start(cls) -> BenchClock:
        return cls(time.time_ns(), time.monotonic_ns())

    def host_ns(self, t_s: float) -> int:
        return self.wall_t0_ns + round(t_s * 1e9)

    def now_s(self) -> float:
        """Bench seconds by the monotonic clock (real-time benches)."""
        return (time.monotonic_ns() - self.mono_t0_ns) / 1e9

    @property
    def offset_ns(self) -> int:
        return self.wall_t0_ns - self.mono_t0_ns


@dataclass
class Devices:
    """The three simulated devices of one bench, built from one scene and one seed."""

    scene: Scene
    truth: dict[str, Any]
    table: AngleTable
    lidar: LidarSim
    camera: CameraSim
    zero_offset_deg: float
    handedness: int
    seed: int

    @classmethod
    def build(cls, scene_name: str, *, seed: int = 0, lux: float | None = None,
              pose: int | None = None, cal: str | os.PathLike[str] | None = None) -> Devices:
        if not 0 <= seed < 2**32:
            raise ValueError(f"seed: must be an integer in 0..{2**32 - 1}, got {seed}")
        scene, _ = make_scene(scene_name, seed=seed)
        if lux is not None:
            scene = scene.with_lux(lux)
        if pose is not None:
            scene = scene.with_pose(pose)
        table = read_angle_table(cal or default_cal_path())
        rng = np.random.default_rng([seed, 0])
        # Mount offset unknown until calibrated: drawn within ±2° (physics.md §5.2).
        zero = float(rng.uniform(-2.0, 2.0))
        return cls(scene, scene_truth(scene), table, LidarSim(scene, table, seed=seed),
                   CameraSim(scene, seed=seed), zero, 1, seed)

    def controller(self) -> VirtualController:
        return VirtualController(zero_offset_deg=self.zero_offset_deg,
                                 handedness=self.handedness, seed=self.seed)

    def truth_json(self) -> dict[str, Any]:
        cam = self.camera.params
        ku, D = cam.k_u, np.asarray(cam.pol_d)
        # Electron-weighted effective analyzer for the default spectrum (physics.md §2.2).
        w = np.asarray(cam.eta_band) / np.sum(cam.eta_band)
        ku_eff = float(np.sum(w * ku))
        d_eff = float(np.sum(w * ku * D) / ku_eff)
        return {
            **self.truth,
            "intrinsics": self.camera.intrinsics(),
            "polarization": {
                "convention": POLARIZATION_CONVENTION,
                "zero_offset_deg": self.zero_offset_deg, "handedness": self.handedness,
                "k_u_eff": ku_eff, "D_eff": d_eff,
                "bands": ["vis 380-700 nm", "nir1 700-850 nm", "nir2 850-1100 nm"],
                "k_u_band": ku.tolist(), "D_band": D.tolist(),
            },
            "camera": {"gain_dn_per_e": self.camera.gain_dn_per_e, "agc": cam.agc,
                       "agc_ceiling_db": cam.agc_db, "black_level_dn": cam.black_dn,
                       "read_noise_e": cam.read_e, "frame_s": FRAME_S},
            "object_names": self.camera.names,
            "seed": self.seed,
        }


class _LoggedLink:
    """A virtual link whose bytes both ways go to a ``ByteLog`` stamped with bench time.

    The driver's own byte log stamps with the wall clock, which in virtual time runs far slower
    than the bench; here each record carries the host time of its bench instant instead.
    """

    virtual_time = True

    def __init__(self, link: Any, byte_log: ByteLog, clock: BenchClock) -> None:
        self._link, self._log_to, self._clock = link, byte_log, clock
        self.port = link.port

    def _log(self, direction: str, data: bytes) -> None:
        self._log_to.record(direction, data, t_ns=self._clock.host_ns(self._link.monotonic_s()))

    def write(self, data: bytes) -> None:
        self._log("tx", data)
        self._link.write(data)

    def read(self, timeout_s: float) -> bytes:
        data = self._link.read(timeout_s)
        self._log("rx", data)
        return bytes(data)

    def sleep(self, dt_s: float) -> None:
        self._link.sleep(dt_s)

    def monotonic_s(self) -> float:
        return float(self._link.monotonic_s())

    def close(self) -> None:
        self._link.close()


@dataclass
class _Recorder:
    """Turns bench time into frames and packets on disk, in time order."""

    dev: Devices
    writer: SessionWriter
    clock: BenchClock
    angle_at: AngleAt
    t_start_s: float
    pcap: PcapWriter
    next_frame: int = 0
    next_lidar: int = 0
    frames: list[dict[str, Any]] = field(default_factory=list)
    images: dict[int, np.ndarray] = field(default_factory=dict)
    cloud_xyz: list[np.ndarray] = field(default_factory=list)
    cloud_i: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.writer.append_line("streams/camera/index.csv",
                                "seq,t_ns,angle_start_deg,angle_end_deg,moving,file")
        az, el = self.dev.table.slot_angles_deg()
        self._table_dirs = directions(az, el).astype(np.float32)

    def mech_deg(self, axis_deg: float) -> float:
        """The shaft's mechanical angle (controller terms) for a TRUE axis angle."""
        return ((axis_deg - self.dev.zero_offset_deg) * self.dev.handedness) % 360.0

    def until(self, now_s: float, *, keep: Callable[[dict[str, Any]], bool]) -> None:
        """Record every camera frame and LiDAR frame complete by bench time ``now_s``."""
        while self.t_start_s + (self.next_frame + 1) * FRAME_S <= now_s + 1e-9:
            t0 = self.t_start_s + self.next_frame * FRAME_S
            fr = self.dev.camera.make_frame(seq=self.next_frame, t0_s=t0, angle_at=self.angle_at,
                                            host_t0_ns=self.clock.wall_t0_ns)
            rel = f"streams/camera/{fr.seq:06d}.png"
            self.writer.write_image(rel, fr.image)
            row = {"seq": fr.seq, "t_ns": fr.t_ns, "t0_s": t0,
                   "angle_start_deg": self.mech_deg(fr.meta["angle_start_deg"]),
                   "angle_end_deg": self.mech_deg(fr.meta["angle_end_deg"]),
                   "moving": bool(fr.meta["moving"]), "file": rel}
            self.writer.append_line(
                "streams/camera/index.csv",
                f"{fr.seq},{fr.t_ns},{row['angle_start_deg']:.4f},"
                f"{row['angle_end_deg']:.4f},{int(fr.meta['moving'])},{Path(rel).name}")
            if keep(row):
                self.images[fr.seq] = fr.image
            self.frames.append(row)
            self.next_frame += 1
        period = FRAME_PERIOD_NS / 1e9
        last_packet = (PACKETS_PER_FRAME - 1) * PACKET_INTERVAL_NS / 1e9
        while self.t_start_s + self.next_lidar * period + last_packet <= now_s + 1e-9:
            self._lidar_frame(self.t_start_s + self.next_lidar * period)
            self.next_lidar += 1

    def _lidar_frame(self, t0_s: float) -> None:
        shot = self.dev.lidar.frame()
        dev_t0_ns = round((LIDAR_PTP_EPOCH_S + t0_s) * 1e9)
        pkts = encode_frame(shot.raw19, shot.flags13, t0_ns=dev_t0_ns)
        for seq in range(PACKETS_PER_FRAME):
            # Host arrival: the packet's bench time plus ~30 µs of stack latency.
            t_ns = self.clock.host_ns(t0_s + seq * PACKET_INTERVAL_NS / 1e9 + 30e-6)
            self.pcap.write_udp(pkts[seq].tobytes(), t_ns, src=LIDAR_SRC, dst=LIDAR_DST)
        self.pcap.flush()
        ok = shot.raw19 > 0
        self.cloud_xyz.append(self._table_dirs[ok] * shot.distance_m[ok, None].astype(np.float32))
        self.cloud_i.append(shot.reflectivity[ok])


def render_session(
    out: str | os.PathLike[str], *, scene: str = "glass-cart", seed: int = 0,
    lux: float | None = None, frames_per_angle: int = 4, pose: int | None = None,
    cal: str | os.PathLike[str] | None = None, settle_s: float = 0.06,
    angles_deg: tuple[float, ...] = NOMINAL_ANGLES_DEG, overwrite: bool = False,
) -> dict[str, Any]:
    """Write a simulated session folder (DESIGN.md layout) and return a summary.

    Parameters
    ----------
    out : the session folder to create.
    scene : a built-in scene name or a ``.json`` scene file.
    seed : seeds the scene, every device and every noise draw.
    lux : scene illuminance override, lx.
    frames_per_angle : still frames averaged into each ``capture/Innn.tiff``.
    pose : calibration-board pose index (``calib-board``).
    settle_s : frames exposed within this long after a move ends are not kept (physics.md §5.4).
    """
    if frames_per_angle < 1:
        raise ValueError(f"--frames-per-angle: must be >= 1, got {frames_per_angle}")
    t_wall = time.perf_counter()
    dev = Devices.build(scene, seed=seed, lux=lux, pose=pose, cal=cal)
    writer = SessionWriter(out, overwrite=overwrite)
    clock = BenchClock.start()
    writer.write_bytes("streams/lidar.cal", dev.table.text)
    vc = dev.controller()
    byte_log = ByteLog(writer.path("streams/polarizer.jsonl"))
    writer.add_file("streams/polarizer.jsonl")  # listed at once, brought up to date at the end
    pol = Polarizer.from_transport(_LoggedLink(VirtualLink(vc), byte_log, clock))
    pol.home()
    # The camera and the LiDAR stream from the first frame boundary after homing.
    t_start = math.ceil(vc.now_s / FRAME_S) * FRAME_S
    pol.poll(max(0.0, t_start - vc.now_s))
    settled_from = [t_start]

    def keep(row: dict[str, Any]) -> bool:
        return not row["moving"] and row["t0_s"] >= settled_from[0]

    pcap_path = writer.path("streams/lidar.pcap")
    reached: dict[str, float] = {}
    true_axis: dict[str, float] = {}
    per_angle_frames: dict[str, list[int]] = {}
    with PcapWriter(pcap_path) as pcap:
        writer.add_file("streams/lidar.pcap")  # listed at once, as the byte log is
        rec = _Recorder(dev, writer, clock, vc.true_angle_deg, t_start, pcap)
        for a in angles_deg:
            handle = pol.start_move(a)
            while not handle.done:
                pol.poll(FRAME_S)
                rec.until(vc.now_s, keep=lambda _r: False)
            res = handle.wait()
            settled_from[0] = vc.now_s + settle_s
            n_before = len(rec.frames)
            while True:
                kept = [r for r in rec.frames[n_before:] if keep(r)]
                if len(kept) >= frames_per_angle:
                    break
                pol.poll(FRAME_S)
                rec.until(vc.now_s, keep=keep)
            kept = kept[:frames_per_angle]
            key = f"{a:g}"
            reached[key] = res.reached_deg
            per_angle_frames[key] = [r["seq"] for r in kept]
            t_mid = [r["t0_s"] + FRAME_S / 2 for r in kept]
            axis = float(np.mean(vc.true_angle_deg(np.asarray(t_mid))))
            # The axis is 180°-periodic: report the value nearest the nominal angle.
            true_axis[key] = a + (axis - a + 90.0) % 180.0 - 90.0
            stack = np.stack([rec.images[r["seq"]] for r in kept]).astype(np.float64)
            writer.write_image(f"capture/I{round(a):03d}.tiff",
                               stack.mean(axis=0).astype(np.float32))
    writer.add_file("streams/lidar.pcap")
    xyz = np.concatenate(rec.cloud_xyz) if rec.cloud_xyz else np.zeros((0, 3), np.float32)
    inten = np.concatenate(rec.cloud_i) if rec.cloud_i else np.zeros(0, np.uint8)
    writer.write_ply("capture/cloud.ply", xyz, inten)
    ident = pol.identity.as_dict() if pol.identity is not None else {}
    pol.close()
    vc.close()
    byte_log.close()
    writer.add_file("streams/polarizer.jsonl")
    truth = dev.truth_json()
    truth["polarization"]["true_axis_deg"] = true_axis
    truth["lidar"] = {"table": "streams/lidar.cal", "ptp_epoch_s": LIDAR_PTP_EPOCH_S,
                      "frames": rec.next_lidar}
    writer.write_json("truth.json", truth)
    arrays = dev.camera.truth_arrays()
    arrays["lidar_true_azimuth_deg"] = dev.lidar.true_azimuth_deg.astype(np.float32)
    arrays["lidar_true_elevation_deg"] = dev.lidar.true_elevation_deg.astype(np.float32)
    hits = dev.lidar.hits_for_truth()
    arrays["lidar_range_m"] = np.where(hits.hit, hits.t_m, np.nan).astype(np.float32)
    arrays["lidar_object_id"] = hits.obj.astype(np.int16)
    writer.write_npz("truth.npz", **arrays)
    writer.update(
        devices={"polarizer": {**ident, "port": "virtual", "simulated": True},
                 "lidar": {"model": "ML30S-A1", "type_byte": 4, "simulated": True,
                           "src": list(LIDAR_SRC), "dst": list(LIDAR_DST)},
                 "camera": {"model": "WAT-902H2 + PAL capture card", "simulated": True,
                            "size": [dev.camera.params.width, dev.camera.params.height]}},
        settings={"scene": dev.scene.name, "seed": seed, "lux": dev.scene.lux,
                  "settle_s": settle_s, "pose": pose},
        angles_reached_deg=reached, frames_per_angle=frames_per_angle,
        frames_kept=per_angle_frames, black_level_dn=dev.camera.params.black_dn,
        clock={"wall_minus_monotonic_ns": clock.offset_ns, "bench_t0_wall_ns": clock.wall_t0_ns},
    )
    writer.close()
    return {"session": str(out), "scene": dev.scene.name, "seed": seed, "lux": dev.scene.lux,
            "camera_frames": rec.next_frame, "lidar_frames": rec.next_lidar,
            "angles_reached_deg": reached, "wall_s": round(time.perf_counter() - t_wall, 3)}
