"""Figures of ``polarfuse fuse``: one session's fusion beside Open3D's point-to-point ICP (the
paper's baseline) on the same cloud, the report, and the range's accuracy over seeds and light.

The sessions are rendered once per run into a temporary folder, or into ``$BENCH_FUSE_DIR``
where they are kept for the next run (the seed sweeps render 10 each: they take minutes;
``python -m tests.bench.bench_fuse`` runs the timings alone, ``-k sweep`` the sweeps). Each
sweep on glass-door (10⁻² lx × 25 frames per angle, 10⁻³ × 100, 10⁻³ × 25; seeds 0–9) prints
its per-seed table on stderr (range error, σ, |error|/σ, lateral error, and the paper-polar
depth model's error beside them) and gives one row judged on the issue's done-when; two more
count the targets reported behind an empty door (``sim/scenes/door-empty.json``). The
range-vs-light case draws ``build/bench/fuse_range_vs_light.png``: range error against
10⁻³ … 10⁻¹ lx at 25 and 100 frames per angle, seeds 0–2.
"""

from __future__ import annotations

import functools
import json
import os
import sys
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

    out = _TMP / f"{Path(scene).stem}-{seed}-{lux:g}-{fpa}"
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
def _scored_models(scene: str, seed: int, lux: float, fpa: int) -> dict[str, dict[str, Any]]:
    """The score (``sim.score``) of the target as each depth model ranges it in one fusion of
    one session, by model; {} for a model that reported none."""
    from sim.score import score

    inp, cam, truth = _inputs(scene, seed, lux, fpa, None)
    res = _fuse(inp, cam)
    out = {}
    for model, t in res.targets_by_model.items():
        s = score(truth, {"glass": res.glass.as_json()},
                  {"targets": [t.as_json()] if t is not None else []})
        out[model] = dict(s["targets"][0]) if s["targets"] else {}
    return out


def _scored(scene: str, seed: int, lux: float, fpa: int) -> dict[str, Any]:
    """The score of the target the default (geometry) depth model ranges; {} when none."""
    from fusion.pipeline import GEOMETRY

    return _scored_models(scene, seed, lux, fpa)[GEOMETRY]


# The issue's done-when for the seed sweeps.
GOAL_WITHIN = 9  # of 10 seeds with |error| ≤ 2σ
GOAL_SIGMA_PCT = 2.0
GOAL_ERROR_PCT = 2.0
GOAL_LATERAL_CM = 5.0
GOALS = ("within", "sigma", "error", "lateral")
# At 10⁻³ lx with 25 frames per angle the issue asks only that the 2σ coverage hold.
CELL_GOALS = {(1e-2, 25): GOALS, (1e-3, 100): GOALS, (1e-3, 25): ("within",)}


def sweep_rows(lux: float, fpa: int, seeds: range = range(10)) -> list[dict[str, Any]]:
    """One row per seed on glass-door: range error and σ (% of the true range), |error|/σ and
    the lateral centre error (cm); ``error_pct`` None where no target was reported. ``pp_*``:
    the paper-polar depth model's error and σ on the same fusion, beside them."""
    from fusion.paperpolar import PAPER_POLAR

    rows = []
    for seed in seeds:
        r = _scored("glass-door", seed, lux, fpa)
        pp = _scored_models("glass-door", seed, lux, fpa)[PAPER_POLAR]
        err, sig = r.get("range_error_pct"), r.get("sigma_pct")
        rows.append({"seed": seed, "error_pct": err, "sigma_pct": sig,
                     "pp_error_pct": pp.get("range_error_pct"), "pp_sigma_pct": pp.get("sigma_pct"),
                     "z": None if err is None or not sig else abs(err) / sig,
                     "lateral_cm": None if "lateral_error_m" not in r
                     else 100 * r["lateral_error_m"], "within": bool(r.get("within_2_sigma"))})
    return rows


def sweep_summary(rows: list[dict[str, Any]], goals: tuple[str, ...] = GOALS
                  ) -> dict[str, Any]:
    """The done-when over a sweep's rows: seeds within 2σ, worst |error|, σ and lateral error,
    and whether each of ``goals`` holds (a seed with no target fails every goal it has no
    number for)."""
    ok = [r for r in rows if r["error_pct"] is not None]
    n = len(rows)
    worst = {"max_err_pct": max((abs(r["error_pct"]) for r in ok), default=float("nan")),
             "max_sigma_pct": max((r["sigma_pct"] for r in ok), default=float("nan")),
             "max_lateral_cm": max((r["lateral_cm"] for r in ok), default=float("nan"))}
    full = len(ok) == n
    held = {"within": sum(r["within"] for r in rows) >= GOAL_WITHIN * n / 10,
            "sigma": full and worst["max_sigma_pct"] <= GOAL_SIGMA_PCT,
            "error": full and worst["max_err_pct"] <= GOAL_ERROR_PCT,
            "lateral": full and worst["max_lateral_cm"] <= GOAL_LATERAL_CM}
    return {"within": sum(r["within"] for r in rows), "of": n, "ranged": len(ok), **worst,
            "pass": {k: v for k, v in held.items() if k in goals}}


def _fmt(x: float | None, spec: str) -> str:
    """``x`` in ``spec``; a dash as wide where there is no number."""
    width = int("".join(c for c in spec.split(".")[0] if c.isdigit()) or 0)
    return "—".rjust(width) if x is None else format(x, spec)


def print_sweep(lux: float, fpa: int, rows: list[dict[str, Any]], summ: dict[str, Any]) -> None:
    """The per-seed table and the summary against the goals, on stderr (beside the bench's
    progress lines; the table row carries the summary)."""
    out = [f"glass-door, {lux:g} lx, {fpa} frames per angle:",
           "  seed  error %   σ %   |err|/σ  lateral cm   paper-polar: error %   σ %"]
    out += [f"  {r['seed']:>4}  {_fmt(r['error_pct'], '+7.3f')}  {_fmt(r['sigma_pct'], '5.3f')}"
            f"  {_fmt(r['z'], '7.2f')}  {_fmt(r['lateral_cm'], '10.2f')}"
            f"  {_fmt(r['pp_error_pct'], '+20.2f')}  {_fmt(r['pp_sigma_pct'], '5.2f')}"
            for r in rows]
    p = summ["pass"]

    def verdict(goal: str, limit: str) -> str:
        return "" if goal not in p else f" ({limit}: {'ok' if p[goal] else 'FAIL'})"

    out.append(f"  |error| ≤ 2σ in {summ['within']} of {summ['of']}"
               f"{verdict('within', f'goal ≥ {GOAL_WITHIN}')}; ranged {summ['ranged']} of "
               f"{summ['of']}; max σ {summ['max_sigma_pct']:.3f} % of range"
               f"{verdict('sigma', f'≤ {GOAL_SIGMA_PCT:g}')}; max |error| "
               f"{summ['max_err_pct']:.3f} %{verdict('error', f'≤ {GOAL_ERROR_PCT:g}')}; max "
               f"lateral error {summ['max_lateral_cm']:.2f} cm"
               f"{verdict('lateral', f'≤ {GOAL_LATERAL_CM:g}')}")
    print("\n".join(out), file=sys.stderr, flush=True)


def _sweep(lux: float, fpa: int) -> Measurement:
    rows = sweep_rows(lux, fpa)
    summ = sweep_summary(rows, CELL_GOALS.get((lux, fpa), GOALS))
    print_sweep(lux, fpa, rows, summ)
    verdict = "its goals met" if all(summ["pass"].values()) else "FAILS " + ", ".join(
        k for k, v in summ["pass"].items() if not v)
    return Measurement(summ["within"], f"of {summ['of']} within 2σ",
                       f"glass-door seeds 0-9, {lux:g} lx, {fpa} f/angle: max σ "
                       f"{summ['max_sigma_pct']:.2f} %, max |err| {summ['max_err_pct']:.2f} %, "
                       f"max lateral {summ['max_lateral_cm']:.1f} cm, ranged {summ['ranged']}; "
                       f"{verdict}")


EMPTY_SCENE = str(Path(__file__).resolve().parents[2] / "sim" / "scenes" / "door-empty.json")


def _false_targets(lux: float, fpa: int, seeds: range = range(10)) -> Measurement:
    """Targets reported behind an empty glass door (the glass-door room without the cart),
    over seeds: each is a false target."""
    found = []
    for seed in seeds:
        inp, cam, _ = _inputs(EMPTY_SCENE, seed, lux, fpa, None)
        if _fuse(inp, cam).target is not None:
            found.append(seed)
    print(f"door-empty, {lux:g} lx, {fpa} frames per angle: a target reported on seeds "
          f"{found or 'none'}", file=sys.stderr, flush=True)
    return Measurement(len(found), f"of {len(seeds)} false targets",
                       f"door-empty (glass-door without the cart) seeds 0-9, {lux:g} lx, "
                       f"{fpa} f/angle (goal 0)")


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
        out.append(Case(f"fuse sweep {lux:g} lx {fpa} f/angle", functools.partial(_sweep, lux,
                                                                                  fpa)))
    for lux, fpa in ((1e-2, 25), (1e-3, 25)):
        out.append(Case(f"fuse sweep false targets {lux:g} lx {fpa} f/angle",
                        functools.partial(_false_targets, lux, fpa)))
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
