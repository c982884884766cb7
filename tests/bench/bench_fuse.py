"""Figures of ``polarfuse fuse``: one session's fusion beside Open3D's point-to-point ICP (the
paper's baseline) on the same cloud, the report, and the range's accuracy over seeds and light.

The sessions are rendered once per run into a temporary folder, or into ``$BENCH_FUSE_DIR``
where they are kept for the next run (the seed sweeps render 10 each: they take minutes;
``-k fuse`` runs the timings alone, ``-k sweep`` the sweeps). The range-vs-light case draws
``build/bench/fuse_range_vs_light.png``: range error against 10⁻³ … 10⁻¹ lx at 25 and 100
frames per angle, seeds 0–2.
"""

from __future__ import annotations

import functools
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from tests.bench.run import Case, Measurement

ON_ONE_CORE = "1 core, single-threaded BLAS"
# BENCH_FUSE_DIR keeps the renders between runs (they take most of the sweeps' time).
_TMP = Path(os.environ.get("BENCH_FUSE_DIR") or tempfile.mkdtemp(prefix="bench_fuse_"))
PLOT_PATH = Path("build") / "bench" / "fuse_range_vs_light.png"


@functools.cache
def _session(scene: str, seed: int, lux: float, fpa: int) -> Path:
    from app.simrender import render_session
    from drivers.fileio import shared_data_dir

    out = _TMP / f"{scene}-{seed}-{lux:g}-{fpa}"
    if (out / "truth.json").is_file():
        return out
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


@functools.cache
def _scored(scene: str, seed: int, lux: float, fpa: int) -> dict[str, Any]:
    """The score (``sim.score``) of the target fused from one session; {} when none."""
    from sim.score import score

    inp, cam, truth = _inputs(scene, seed, lux, fpa, None)
    res = _fuse(inp, cam)
    t = res.target
    s = score(truth, {"glass": res.glass.as_json()},
              {"targets": [t.as_json()] if t is not None else []})
    return dict(s["targets"][0]) if s["targets"] else {}


def _sweep(lux: float, fpa: int, what: str, seeds: range = range(10)) -> Measurement:
    """Over seeds: ``within2sigma`` — seeds with |error| ≤ 2σ; ``max_err`` — worst |error| %;
    ``max_sigma`` — largest σ %; ``max_lateral`` — worst lateral centre error, cm."""
    rows = [_scored("glass-door", seed, lux, fpa) for seed in seeds]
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


# -- range against light: a figure ------------------------------------------------------------
PLOT_LUX = (1e-3, 3e-3, 1e-2, 3e-2, 1e-1)
PLOT_FPA = (25, 100)
PLOT_SEEDS = range(3)


def range_rows(cells: Any, seeds: Any) -> list[dict[str, Any]]:
    """One row per (lux, frames per angle, seed) on glass-door: the range error and σ in % of
    the true range, or ``error_pct`` None where no target was reported."""
    rows = []
    for lux, fpa in cells:
        for seed in seeds:
            r = _scored("glass-door", seed, lux, fpa)
            rows.append({"lux": lux, "fpa": fpa, "seed": seed,
                         "error_pct": r.get("range_error_pct"), "sigma_pct": r.get("sigma_pct")})
    return rows


def plot_range_vs_light(rows: list[dict[str, Any]], path: Path) -> Path:
    """Draw range error (%, with ±2σ bars) against illuminance (log) per frames-per-angle
    into ``path`` (PNG); a target not reported is a cross on the top line."""
    import cv2

    w, h, x0, x1, y0, y1 = 900, 520, 90, 860, 60, 450
    img = np.full((h, w, 3), 255, np.uint8)
    lim = 6.0  # ± % of range shown

    def px(lux: float, err: float) -> tuple[int, int]:
        fx = (np.log10(lux) + 3.15) / 2.3
        fy = (lim - np.clip(err, -lim, lim)) / (2 * lim)
        return int(x0 + fx * (x1 - x0)), int(y0 + fy * (y1 - y0))

    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    for e in (-4, -2, 0, 2, 4):
        y = px(1e-3, e)[1]
        grid = (120, 120, 120) if e == 0 else (150, 150, 235) if abs(e) == 2 else (210, 210, 210)
        cv2.line(img, (x0, y), (x1, y), grid, 1)  # ±2 %: the goal, in red
        cv2.putText(img, f"{e:+d}" if e else "0", (x0 - 40, y + 5), 0, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
    for lux in (1e-3, 1e-2, 1e-1):
        x = px(lux, 0)[0]
        cv2.line(img, (x, y1), (x, y1 + 6), (0, 0, 0), 1)
        cv2.putText(img, f"{lux:g} lx", (x - 30, y1 + 24), 0, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    colours = {25: (0, 110, 230), 100: (200, 60, 0)}  # BGR: orange, blue
    for r in rows:
        c = colours.get(r["fpa"], (0, 0, 0))
        dx = (-14 if r["fpa"] == 25 else 6) + 4 * (r["seed"] % 3)
        if r["error_pct"] is None:
            x, _ = px(r["lux"], 0)
            cv2.drawMarker(img, (x + dx, y0 + 12), c, cv2.MARKER_TILTED_CROSS, 10, 2)
            continue
        x, y = px(r["lux"], r["error_pct"])
        lo, hi = (px(r["lux"], r["error_pct"] + s * 2 * r["sigma_pct"])[1] for s in (-1, 1))
        cv2.line(img, (x + dx, lo), (x + dx, hi), c, 1)
        cv2.circle(img, (x + dx, y), 4, c, -1)
    cv2.putText(img, "glass-door: range error, % of range (dot), +-2 sigma (bar); "
                "x = no target reported", (x0, 30), 0, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "error %", (8, y0 - 8), 0, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "goal +-2 %", (x1 - 95, px(1e-3, 2)[1] - 6), 0, 0.45, (60, 60, 200), 1,
                cv2.LINE_AA)
    for k, (fpa, c) in enumerate(colours.items()):
        cv2.circle(img, (x0 + 20 + 200 * k, h - 25), 5, c, -1)
        cv2.putText(img, f"{fpa} frames per angle", (x0 + 32 + 200 * k, h - 20), 0, 0.5,
                    (0, 0, 0), 1, cv2.LINE_AA)
    seeds = sorted({r["seed"] for r in rows})
    cv2.putText(img, f"seeds {seeds[0]}-{seeds[-1]}", (x1 - 110, h - 20), 0, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    path.write_bytes(buf.tobytes())
    return path


def _plot_case() -> Measurement:
    cells = [(lux, fpa) for lux in PLOT_LUX for fpa in PLOT_FPA]
    rows = range_rows(cells, PLOT_SEEDS)
    path = plot_range_vs_light(rows, PLOT_PATH)
    shown = [r for r in rows if r["error_pct"] is not None]
    inside = sum(abs(r["error_pct"]) <= 2 * r["sigma_pct"] for r in shown)
    return Measurement(inside, f"of {len(shown)} within 2σ",
                       f"range vs light plot {path} ({len(rows) - len(shown)} not reported)")


def cases() -> list[Case]:
    out = [Case("fuse one session", _fuse_case), Case("fuse: Open3D ICP, same cloud", _icp_case),
           Case("fuse / ICP time", _ratio_case), Case("fuse report.html", _report_case)]
    for lux, fpa in ((1e-2, 25), (1e-3, 100), (1e-3, 25)):
        for what in ("within2sigma", "max_err", "max_sigma", "max_lateral"):
            out.append(Case(f"fuse sweep {what} {lux:g} lx {fpa} f/angle",
                            functools.partial(_sweep, lux, fpa, what)))
    out.append(Case("fuse sweep range vs light plot", _plot_case))
    return out


if __name__ == "__main__":  # a quick look without the table: the timings alone
    import os

    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    t0 = time.perf_counter()
    for c in cases()[:4]:
        m = c.run()
        print(f"{c.name}: {m.median:.4g} {m.unit} ({m.on})")
    print(f"{time.perf_counter() - t0:.1f} s")
