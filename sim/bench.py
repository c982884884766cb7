"""The simulated bench: one clock for the polarizer controller, the camera and the LiDAR.

Bench time is seconds from the bench's start. The polarizer controller (the firmware core's host
build with its simulated shaft, ``sim.controller``) keeps that clock; the camera exposes on a
fixed 25 Hz grid of it and reads the shaft's TRUE angle over each field; the LiDAR fires its
160 packets every 100 ms of it. Host timestamps are taken as for hardware: host wall-clock ns of
the bench's start plus the bench time of the event (plus the card's delivery latency for frames).

``Devices``: the scene's three devices, built from one scene and one seed. In virtual time they
run on ``sim.vtime``'s bench clock as ``sim.virtual``'s sources and ``sim.controller``'s link, and
``polarfuse sim render`` captures them with the one capture sequence (``app.simrender``); the
simulator itself keeps no capture logic.

The live bench (the same devices in real time on their wires) is ``sim.serve``.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.fileio import shared_data_dir
from sim.camera import FRAME_S, CameraSim
from sim.controller import VirtualController
from sim.lidar import LidarSim
from sim.ml30s_wire import (
    AngleTable,
    read_angle_table,
)
from sim.scene import Scene, make_scene, scene_truth

log = logging.getLogger(__name__)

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
