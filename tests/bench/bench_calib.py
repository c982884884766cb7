"""Figures of board calibration: the solver on 200 board pairs, and a seed sweep of the whole
chain (render 10 board poses, find the board in both sensors, calibrate, leave one pose out)
against the simulator's truth. The sweep's seeds: ``POLARFUSE_BENCH_BOARD_SEEDS`` (default
"0,1"; each seed renders ten sessions, minutes)."""

from __future__ import annotations

import functools
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from tests.bench.run import Case, Measurement, time_ms

ON_ONE_CORE = "1 core, single-threaded BLAS"
POSES = 10


def _board_pairs(n_poses: int = 4, seed: int = 0, *, k_free: bool = False) -> tuple[Any, Any]:
    """200 pairs of a 0.8 x 0.56 m board at 1.6–2.8 m: 50 points per pose, pixels with
    0.3 px of noise, LiDAR points with 2 mm, 5 % outliers, σ 0.4 px. ``k_free``: data the
    solver without K can describe — no lens distortion (its model has none) and each pair's
    σ its true pixel noise (the 2 mm are 0.6–1.1 px at these ranges; 0.4 px put a quarter of
    the inliers outside the 4σ threshold, and the RANSAC draw decided which)."""
    import cv2

    from fusion.camera import Camera, project
    from fusion.pairs import Pairs

    rng = np.random.default_rng(seed)
    cam = Camera(K=np.array([[885.0, 0, 360], [0, 964, 288], [0, 0, 1]]),
                 dist=np.array([0.0 if k_free else -0.2, 0.0 if k_free else 0.05, 0, 0, 0]),
                 size=(720, 576))
    r_cl = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    t_cl = np.array([-0.03, 0.12, -0.05])
    uv, xyz, sigma = [], [], []
    for _ in range(n_poses):
        rvec = np.radians(rng.uniform(-20, 20, 3))
        rb, _ = cv2.Rodrigues(rvec)
        c = np.array([rng.uniform(-0.2, 0.2), rng.uniform(1.6, 2.8), rng.uniform(-0.1, 0.2)])
        local = np.column_stack([rng.uniform(-0.4, 0.4, 50), np.zeros(50),
                                 rng.uniform(-0.28, 0.28, 50)])
        p = c + local @ rb.T
        xyz.append(p + rng.normal(0, 0.002, p.shape))
        uv.append(project(p @ r_cl.T + t_cl, cam) + rng.normal(0, 0.3, (50, 2)))
        depth_m = (p @ r_cl.T + t_cl)[:, 2]
        sigma.append(np.hypot(0.3, cam.K[0, 0] * 0.002 / depth_m) if k_free else np.full(50, 0.4))
    uv_a, xyz_a = np.vstack(uv), np.vstack(xyz)
    bad = rng.random(len(uv_a)) < 0.05
    uv_a[bad] += rng.uniform(-40, 40, (int(bad.sum()), 2))
    return Pairs(uv_a, xyz_a, sigma_px=np.concatenate(sigma), source="bench"), cam


def _solver_case(k_given: bool) -> Measurement:
    from fusion.calibration import calibrate

    pairs, cam = _board_pairs(k_free=not k_given)
    camera = cam if k_given else None
    # Thread CPU time: the machine's other work does not count (the target is ≤ 20 ms).
    median = time_ms(lambda: calibrate(pairs, method="pnp-lm", camera=camera), repeat=15,
                     warmup=2, clock=time.thread_time_ns)
    lens = "" if k_given else ", no lens distortion, true σ"
    return Measurement(median, "ms", f"200 board pairs, 5 % outliers{lens}, {ON_ONE_CORE}, "
                       "thread CPU time")


@functools.cache
def _sweep() -> list[dict[str, float]]:
    import json

    from app.calib_board import calibrate_boards
    from app.simrender import render_session
    from drivers.fileio import shared_data_dir
    from fusion.calibration import rotation_angle_deg
    from fusion.camera import camera_from_dict
    from sim.score import truth_calibration

    seeds = [int(s) for s in os.environ.get("POLARFUSE_BENCH_BOARD_SEEDS", "0,1").split(",")]
    cal = shared_data_dir() / "ml30s" / "ML30S_A1_Default.cal"
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            sessions = []
            for pose in range(POSES):
                s = Path(tmp) / f"s{seed}-p{pose}"
                render_session(s, scene="calib-board", seed=seed, pose=pose, cal=cal)
                sessions.append(s)
            truth = json.loads((sessions[0] / "truth.json").read_text())
            run = calibrate_boards(sessions, camera=camera_from_dict(truth["intrinsics"]))
            true = truth_calibration(truth)
            c, h = run.run.calibration, run.run.heldout
            assert h is not None
            out.append({"rot_deg": rotation_angle_deg(c.R, np.asarray(true["R"])),
                        "trans_mm": float(np.linalg.norm(c.t - np.asarray(true["t"])) * 1e3),
                        "rate": h.matching_rate, "e_avg_mm": h.e_avg_mm,
                        "e_max_mm": h.e_max_mm})
    return out


def _sweep_case(key: str, worst: Any, unit: str) -> Measurement:
    rows = _sweep()
    return Measurement(float(worst([r[key] for r in rows])), unit,
                       f"worst of {len(rows)} seeds, {POSES} poses each, 0.01 lx")


def cases() -> list[Case]:
    return [
        Case("calibrate pnp-lm (K given) 200 board pairs", functools.partial(_solver_case, True)),
        Case("calibrate pnp-lm 200 board pairs", functools.partial(_solver_case, False)),
        Case("board calibration: rotation error vs truth",
             functools.partial(_sweep_case, "rot_deg", max, "deg")),
        Case("board calibration: translation error vs truth",
             functools.partial(_sweep_case, "trans_mm", max, "mm")),
        Case("board calibration: held-out matching rate (3 px)",
             functools.partial(_sweep_case, "rate", min, "fraction")),
        Case("board calibration: held-out E_avg", functools.partial(_sweep_case, "e_avg_mm", max,
                                                                    "mm")),
        Case("board calibration: held-out E_max", functools.partial(_sweep_case, "e_max_mm", max,
                                                                    "mm")),
    ]
