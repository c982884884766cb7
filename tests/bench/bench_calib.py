"""Figures of board calibration: the solver on 200 board pairs, and a seed sweep of the whole
chain (render 10 board poses, find the board in both sensors, calibrate, leave one pose out)
against the simulator's truth. The sweep's seeds: ``POLARFUSE_BENCH_BOARD_SEEDS`` (default
"0,1,2"; each seed renders ten sessions, minutes; ``POLARFUSE_BENCH_RENDERS`` keeps them).
A row per seed (its rotation error, the rest and pass/fail against the issue's targets beside
it), then the worst of the seeds per target."""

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


# The targets for ten poses, each seed: (key, sense, bound, unit).
TARGETS = [("rot_deg", max, 0.1, "deg"), ("trans_mm", max, 10.0, "mm"), ("rate", min, 0.98, ""),
           ("e_avg_mm", max, 5.0, "mm"), ("e_max_mm", max, 15.0, "mm"),
           ("lidar_corner_mm", max, 5.0, "mm"), ("image_corner_px", max, 0.5, "px")]


def _seeds() -> list[int]:
    return [int(s) for s in os.environ.get("POLARFUSE_BENCH_BOARD_SEEDS", "0,1,2").split(",")]


@functools.cache
def _render_root() -> Path:
    """Where the sweep's sessions live: ``POLARFUSE_BENCH_RENDERS`` (kept, reused: a session
    ``s{seed}-p{pose}`` there is not rendered again), else a folder removed at exit."""
    import atexit
    import shutil

    given = os.environ.get("POLARFUSE_BENCH_RENDERS")
    if given:
        Path(given).mkdir(parents=True, exist_ok=True)
        return Path(given)
    tmp = Path(tempfile.mkdtemp(prefix="bench-calib-"))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    return tmp


def _sessions(seed: int) -> list[Path]:
    from app.simrender import render_session
    from drivers.fileio import shared_data_dir

    cal = shared_data_dir() / "ml30s" / "ML30S_A1_Default.cal"
    out = []
    for pose in range(POSES):
        s = _render_root() / f"s{seed}-p{pose}"
        if not (s / "truth.json").is_file():
            render_session(s, scene="calib-board", seed=seed, pose=pose, cal=cal,
                           overwrite=True)
        out.append(s)
    return out


def _corner_errors(run: Any, truth: dict[str, Any]) -> tuple[float, float]:
    """Mean LiDAR outer-corner error (mm) and mean image inner-corner error (px) over the
    poses, against the truth (the pixels through the true projection, lens included)."""
    import json

    import cv2

    from app.calib_board import BENCH_BOARD
    from tests.calib.conftest import board_truth_corners

    k = np.asarray(truth["intrinsics"]["K"])
    dist = np.asarray(truth["intrinsics"]["dist"])
    r, t = np.asarray(truth["extrinsics"]["R"]), np.asarray(truth["extrinsics"]["t"])
    geo = BENCH_BOARD
    lidar, image = [], []
    for pose in run.poses:
        corners = board_truth_corners(Path(pose.session))
        lidar.append(np.linalg.norm(pose.board_lidar.corners_lidar_m - corners, axis=1))
        w, h = json.loads((Path(pose.session) / "truth.json").read_text())["board"]["size_m"][::2]
        x_hat, y_hat = (corners[1] - corners[0]) / w, (corners[3] - corners[0]) / h
        xy = geo.inner_xy_m() + geo.margin_m
        xyz = corners[0] + xy[:, :1] * x_hat + xy[:, 1:] * y_hat
        uv, _ = cv2.projectPoints((xyz @ r.T + t).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                  k, dist)
        found = pose.pairs.uv_px[: len(xy)]
        image.append(np.linalg.norm(found - uv.reshape(-1, 2), axis=1))
    return float(np.concatenate(lidar).mean() * 1e3), float(np.concatenate(image).mean())


@functools.cache
def _seed_row(seed: int) -> dict[str, float]:
    """Ten poses of one seed: found in both sensors, calibrated with the true K, left one pose
    out, scored against the truth (through ``sim.score``)."""
    import json

    from app.calib_board import calibrate_boards
    from fusion.calibration import rotation_angle_deg
    from fusion.camera import camera_from_dict
    from sim.score import truth_calibration

    sessions = _sessions(seed)
    truth = json.loads((sessions[0] / "truth.json").read_text())
    run = calibrate_boards(sessions, camera=camera_from_dict(truth["intrinsics"]))
    true = truth_calibration(truth)
    c, h = run.run.calibration, run.run.heldout
    assert h is not None
    lidar_mm, image_px = _corner_errors(run, truth)
    return {"rot_deg": rotation_angle_deg(c.R, np.asarray(true["R"])),
            "trans_mm": float(np.linalg.norm(c.t - np.asarray(true["t"])) * 1e3),
            "rate": h.matching_rate, "e_avg_mm": h.e_avg_mm, "e_max_mm": h.e_max_mm,
            "lidar_corner_mm": lidar_mm, "image_corner_px": image_px,
            "poses": float(len(run.poses))}


def _failed(row: dict[str, float]) -> list[str]:
    return [key for key, sense, bound, _ in TARGETS
            if not (row[key] <= bound if sense is max else row[key] >= bound)]


def _seed_case(seed: int) -> Measurement:
    row = _seed_row(seed)
    bad = _failed(row)
    verdict = "pass" if not bad else "FAIL: " + ", ".join(bad)
    return Measurement(row["rot_deg"], "deg",
                       f"{row['poses']:.0f} poses; trans {row['trans_mm']:.2f} mm; held out "
                       f"{row['rate']:.1%}, E_avg {row['e_avg_mm']:.2f}, E_max "
                       f"{row['e_max_mm']:.2f} mm; corners LiDAR {row['lidar_corner_mm']:.2f} "
                       f"mm, image {row['image_corner_px']:.3f} px: {verdict}")


# What ten board poses hold for the intrinsics (camera intrinsics --board), every seed.
K_TOLERANCE = {"focal_rel": 0.01, "centre_px": 5.0, "k1": 0.02}


@functools.cache
def _intrinsics_row(seed: int) -> dict[str, float]:
    """K from the checker in the ten poses' S0 (k3 held, as the command does) against the
    simulator's own."""
    import json

    from app.calib_board import board_views
    from fusion.camera import calibrate_from_corners

    sessions = _sessions(seed)
    views = board_views(list(sessions))
    from app.calib_board import BENCH_BOARD

    got = calibrate_from_corners(views.corners_px, BENCH_BOARD.inner_xy_m(), views.size,
                                 used=views.used, fix_k3=True)
    truth = json.loads((sessions[0] / "truth.json").read_text())["intrinsics"]
    k, k_true = got.camera.K, np.asarray(truth["K"])
    focal = max(abs(k[0, 0] / k_true[0, 0] - 1), abs(k[1, 1] / k_true[1, 1] - 1))
    return {"focal_rel": float(focal),
            "centre_px": float(max(abs(k[0, 2] - k_true[0, 2]), abs(k[1, 2] - k_true[1, 2]))),
            "k1": float(abs(got.camera.dist[0] - truth["dist"][0])), "rms_px": got.rms_px,
            "views": float(len(views.used))}


def _intrinsics_case(seed: int) -> Measurement:
    row = _intrinsics_row(seed)
    bad = [key for key, bound in K_TOLERANCE.items() if row[key] > bound]
    verdict = "pass" if not bad else "FAIL: " + ", ".join(bad)
    return Measurement(row["centre_px"], "px",
                       f"{row['views']:.0f} views; cx, cy error (worst); fx, fy "
                       f"{row['focal_rel']:.2%}, k1 {row['k1']:.3f}, RMS {row['rms_px']:.3f} px; "
                       f"tolerance 1 %, 5 px, 0.02: {verdict}")


def _sweep_case(key: str, worst: Any, unit: str) -> Measurement:
    rows = [_seed_row(s) for s in _seeds()]
    bound = next(b for k, _, b, _ in TARGETS if k == key)
    verdict = "pass" if all(key not in _failed(r) for r in rows) else "FAIL"
    return Measurement(float(worst([r[key] for r in rows])), unit,
                       f"worst of {len(rows)} seeds, {POSES} poses each, 0.01 lx; target "
                       f"{'≤' if worst is max else '≥'} {bound:g}: {verdict}")


def cases() -> list[Case]:
    sweep = [Case(f"board calibration seed {s}: rotation error vs truth",
                  functools.partial(_seed_case, s)) for s in _seeds()]
    return [
        Case("calibrate pnp-lm (K given) 200 board pairs", functools.partial(_solver_case, True)),
        Case("calibrate pnp-lm 200 board pairs", functools.partial(_solver_case, False)),
        *sweep,
        *(Case(f"camera intrinsics --board seed {s}: principal point error",
               functools.partial(_intrinsics_case, s)) for s in _seeds()),
        *(Case(f"board calibration: {name}", functools.partial(_sweep_case, key, sense, unit))
          for name, (key, sense, _, unit) in zip(
              ("rotation error vs truth", "translation error vs truth",
               "held-out matching rate (3 px)", "held-out E_avg", "held-out E_max",
               "LiDAR corner error (mean)", "image corner error (mean)"), TARGETS, strict=True)),
    ]
