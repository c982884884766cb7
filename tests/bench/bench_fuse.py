"""Figures of ``polarfuse fuse``: one session's fusion beside Open3D's point-to-point ICP (the
paper's baseline) on the same cloud, the report, and the range's accuracy over seeds and light.

The sessions are rendered once per run into a temporary folder (the seed sweeps render 10 each:
they take minutes; ``-k fuse`` runs the timings alone, ``-k sweep`` the sweeps).
"""

from __future__ import annotations

import functools
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from tests.bench.run import Case, Measurement

ON_ONE_CORE = "1 core, single-threaded BLAS"
_TMP = Path(tempfile.mkdtemp(prefix="bench_fuse_"))


@functools.cache
def _session(scene: str, seed: int, lux: float, fpa: int) -> Path:
    from drivers.fileio import shared_data_dir
    from app.simrender import render_session

    out = _TMP / f"{scene}-{seed}-{lux:g}-{fpa}"
    render_session(out, scene=scene, seed=seed, lux=lux, frames_per_angle=fpa,
                   cal=shared_data_dir() / "ml30s" / "ML30S_A1_Default.cal")
    return out


@functools.cache
def _inputs(scene: str = "glass-door", seed: int = 0, lux: float = 1e-2, fpa: int = 4,
            frames: int | None = 10) -> tuple[Any, Any, dict[str, Any]]:
    from app.fuse_inputs import read_session
    from fusion.pipeline import Camera
    from sim.score import truth_calibration

    s = _session(scene, seed, lux, fpa)
    truth = json.loads((s / "truth.json").read_text())
    c = truth_calibration(truth)
    cam = Camera(np.asarray(c["K"]), np.asarray(c["dist"]), np.asarray(c["R"]),
                 np.asarray(c["t"]), tuple(c["size"]))
    return read_session(s, max_frames=frames), cam, truth


def _fuse(inp: Any, cam: Any) -> Any:
    from fusion.pipeline import fuse

    return fuse({float(a): im for a, im in inp.images.items()}, inp.dirs_lidar, inp.range_m,
                inp.intensity, cam)


def cpu_ms(fn: Any, *, repeat: int = 7, warmup: int = 1) -> float:
    """Median CPU time of ``fn()`` in ms (the process's, on the one core it is pinned to): on a
    shared machine wall time measures the neighbours' load as much as the code."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        samples.append((time.process_time() - t0) * 1e3)
    return float(np.median(samples))


def _fuse_ms() -> float:
    inp, cam, _ = _inputs()
    return cpu_ms(lambda: _fuse(inp, cam))


def _icp_ms() -> float:
    """Open3D point-to-point ICP of one LiDAR frame onto the next (the same scene's cloud)."""
    import open3d as o3d

    inp, _, _ = _inputs()
    clouds = []
    for k in (0, 1):
        r = inp.range_m[k]
        ok = r > 0
        clouds.append(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
            inp.dirs_lidar[ok] * r[ok, None])))
    est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
    return cpu_ms(lambda: o3d.pipelines.registration.registration_icp(
        clouds[0], clouds[1], 0.05, np.eye(4), est))


def _fuse_case() -> Measurement:
    return Measurement(_fuse_ms(), "ms CPU", f"glass-door, 10 LiDAR frames, 4 exposures, report "
                                         f"excluded, {ON_ONE_CORE}")


def _icp_case() -> Measurement:
    return Measurement(_icp_ms(), "ms CPU", f"Open3D point-to-point ICP, 1 frame onto the next "
                                        f"(51,200 slots), 5 cm, {ON_ONE_CORE}")


def _ratio_case() -> Measurement:
    return Measurement(_fuse_ms() / _icp_ms(), "x", "fusion time / ICP time, same cloud")


def _report_case() -> Measurement:
    from fusion.report import render_html

    inp, cam, _ = _inputs()
    res = _fuse(inp, cam)
    images = {float(a): im for a, im in inp.images.items()}
    return Measurement(cpu_ms(lambda: render_html(res, exposures=images, title="bench"),
                              repeat=3), "ms CPU", f"report.html, {ON_ONE_CORE}")


def _sweep(lux: float, fpa: int, what: str, seeds: range = range(10)) -> Measurement:
    """Over seeds: ``within2sigma`` — seeds with |error| ≤ 2σ; ``max_err`` — worst |error| %;
    ``max_sigma`` — largest σ %; ``max_lateral`` — worst lateral centre error, cm."""
    from sim.score import score

    rows = []
    for seed in seeds:
        inp, cam, truth = _inputs("glass-door", seed, lux, fpa, None)
        res = _fuse(inp, cam)
        t = res.target
        s = score(truth, {"glass": res.glass.as_json()},
                  {"targets": [t.as_json()] if t is not None else []})
        rows.append(s["targets"][0] if s["targets"] else {})
    ok = [r for r in rows if "range_error_pct" in r]
    label = f"glass-door seeds 0-9, {lux:g} lx, {fpa} frames/angle"
    if what == "within2sigma":
        return Measurement(sum(r["within_2_sigma"] for r in ok), "of 10", label)
    if what == "max_err":
        return Measurement(max((abs(r["range_error_pct"]) for r in ok), default=float("nan")),
                           "% of range", label)
    if what == "max_sigma":
        return Measurement(max((r["sigma_pct"] for r in ok), default=float("nan")),
                           "% of range", label)
    return Measurement(max((100 * r["lateral_error_m"] for r in ok), default=float("nan")),
                       "cm", label)


def cases() -> list[Case]:
    out = [Case("fuse one session", _fuse_case), Case("fuse: Open3D ICP, same cloud", _icp_case),
           Case("fuse / ICP time", _ratio_case), Case("fuse report.html", _report_case)]
    for lux, fpa in ((1e-2, 25), (1e-3, 100), (1e-3, 25)):
        for what in ("within2sigma", "max_err", "max_sigma", "max_lateral"):
            out.append(Case(f"fuse sweep {what} {lux:g} lx {fpa} f/angle",
                            functools.partial(_sweep, lux, fpa, what)))
    return out


if __name__ == "__main__":  # a quick look without the table: the timings alone
    import os

    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    t0 = time.perf_counter()
    for c in cases()[:4]:
        m = c.run()
        print(f"{c.name}: {m.median:.4g} {m.unit} ({m.on})")
    print(f"{time.perf_counter() - t0:.1f} s")
