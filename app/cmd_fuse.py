"""``polarfuse fuse SESSION [--calib CALIB.json] [--out DIR]``: from a session to the hidden
target's range.

Writes into ``--out`` (default ``SESSION/fusion/``): ``fused.ply`` (x y z, intensity, s0, dop,
aop, edge, source, visible), ``glass.json``, ``target.json``, ``metrics.json`` and
``report.html``. Everything is computed before the first file is written, so bad input (no
LiDAR frames, no pane, a missing exposure, a calibration for another image size) exits 2 naming
what is missing and writes nothing. ``truth.json`` is never read.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.common import EXIT_OK, EXIT_USAGE, emit, to_json

log = logging.getLogger(__name__)

# fusion.pipeline.DEPTH_MODELS, spelt here so the command line starts without numpy.
DEPTH_MODELS = ("geometry", "paper-polar")
OUTPUTS = ("fused.ply", "glass.json", "target.json", "metrics.json", "report.html")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("fuse", parents=[common], help="fuse a session: glass, colours, range",
                       description="Find the glass, colour the LiDAR cloud through the camera "
                                   "with occlusion, fill the blind zone and range the target.")
    p.add_argument("session", help="session folder")
    p.add_argument("--calib", default=None,
                   help="CALIB.json {K, dist, R, t, size} (default: SESSION/calibration.json)")
    p.add_argument("--out", default=None, help="output folder (default: SESSION/fusion/)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--depth-model", choices=DEPTH_MODELS, default=DEPTH_MODELS[0],
                   help="what fixes the target's depth: geometry (the floor contact, or bounds "
                        "where it is hidden; default) or paper-polar (the paper's M_polar read as "
                        "depth regressed on DoP, AoP, S0); metrics.json holds both")
    p.set_defaults(func=cmd_fuse)


class _Bar:
    """A one-line progress bar on stderr, only when stderr is a terminal."""

    def __init__(self) -> None:
        self.on = sys.stderr.isatty()

    def __call__(self, step: str, frac: float) -> None:
        if self.on:
            n = round(30 * frac)
            sys.stderr.write(f"\r[{'#' * n}{'.' * (30 - n)}] {step:<14}")
            sys.stderr.flush()

    def done(self) -> None:
        if self.on:
            sys.stderr.write("\n")


def cmd_fuse(args: argparse.Namespace) -> int:
    from app.fuse_inputs import InputError
    from drivers.fileio import OutputError

    session = Path(args.session)
    out = Path(args.out) if args.out else session / "fusion"
    calib = Path(args.calib) if args.calib else session / "calibration.json"
    bar = _Bar()
    try:
        files, summary = fuse_session(session, calib, progress=bar,
                                      depth_model=args.depth_model)
        bar.done()
        write_outputs(out, files, overwrite=args.overwrite)
    except (InputError, OutputError, ValueError) as exc:
        bar.done()
        print(f"polarfuse fuse: {exc}", file=sys.stderr)
        return EXIT_USAGE
    summary["out"] = str(out)
    t = summary["target"]
    if t is None:
        notes = summary.get("target_notes") or []
        text = f"{out}: pane found, no target behind it" + (f" ({notes[-1]})" if notes else "")
    elif t["range_m"] is not None:
        text = (f"{out}: target at {t['range_m']:.3f} ± {t['range_sigma_m']:.3f} m "
                f"({t['case']}); report {out / 'report.html'}")
    else:
        near, far = t["range_interval_m"]
        text = f"{out}: target between {near:.2f} and {far:.2f} m (bounds); report " \
               f"{out / 'report.html'}"
    emit(args, summary, text)
    return EXIT_OK


def fuse_session(session: Path, calib_path: Path, *, progress: Any = None,
                 depth_model: str = DEPTH_MODELS[0]) -> tuple[dict[str, bytes], dict[str, Any]]:
    """Fuse ``session`` with ``calib_path`` (``depth_model`` as :func:`fusion.pipeline.fuse`'s);
    returns the output files' bytes and a summary."""
    from app.fuse_inputs import InputError, read_calib, read_session
    from fusion.pipeline import Camera, FuseError, fuse
    from fusion.report import render_html

    if not (session / "session.json").is_file():
        raise InputError(f"{session}: not a session folder (no session.json)")
    cal = read_calib(calib_path)
    inp = read_session(session)
    h, w = next(iter(inp.images.values())).shape
    if (w, h) != cal.size:
        raise InputError(f"{calib_path}: made for {cal.size[0]} × {cal.size[1]} images, the "
                         f"session's exposures are {w} × {h}")
    cam = Camera(cal.K, cal.dist, cal.R, cal.t, cal.size)
    images = {float(a): im for a, im in inp.images.items()}
    try:
        res = fuse(images, inp.dirs_lidar, inp.range_m, inp.intensity, cam, progress=progress,
                   depth_model=depth_model)
    except FuseError as exc:
        raise InputError(f"{session}: {exc}") from exc
    t0 = time.perf_counter()
    page = render_html(res, exposures=images, title=f"polarfuse — {session.name}")
    res.timings_s["report"] = time.perf_counter() - t0
    target = res.target.as_json() if res.target is not None else None
    glass = res.glass.as_json()
    files = {
        "fused.ply": fused_ply(res),
        "glass.json": _json({"glass": {"corners_lidar": glass["corners_lidar"],
                                       "normal_lidar": glass["normal_lidar"]}}),
        "target.json": _json({"targets": [target] if target else []}),
        "metrics.json": _json(metrics(res, n_frames=int(inp.range_m.shape[0]))),
        "report.html": page.encode("utf-8"),
    }
    return files, {"session": str(session), "target": target, "glass": glass,
                   "depth_model": depth_model,
                   "target_notes": list(res.target_notes),
                   "pane_outline": None if res.outline is None else res.outline.as_json(),
                   "timings_s": {k: round(v, 4) for k, v in res.timings_s.items()}}


def write_outputs(out: Path, files: dict[str, bytes], *, overwrite: bool) -> None:
    """Check every output first (none exists unless ``overwrite``), then write each atomically."""
    from drivers.fileio import OutputError, atomic_write_bytes, check_output

    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    for name in files:
        check_output(out / name, overwrite=overwrite)
    for name, data in files.items():
        atomic_write_bytes(out / name, data)


def _json(doc: Any) -> bytes:
    return (to_json(doc) + "\n").encode("utf-8")


def metrics(res: Any, *, n_frames: int) -> dict[str, Any]:
    """Counts, qualities and timings of one fusion (``metrics.json``)."""
    from fusion.report import residuals

    def rms(v: np.ndarray) -> float | None:
        v = v[np.isfinite(v)]
        return round(float(np.sqrt(np.mean(v**2))), 5) if v.size else None

    p = res.projection
    blob = res.blob
    return {
        "lidar_frames": n_frames, "lidar_points": res.cloud.n,
        "points_in_view": int(p.in_image.sum()), "points_coloured": int(p.visible.sum()),
        "points_hidden": int((p.in_image & ~p.visible).sum()),
        "image_points": res.image_cloud.n,
        "pane_points": int(res.glass.pane_slots.size),
        "blind_zone_beams": int(res.glass.blind_slots.sum()),
        "residual_rms_m": {k: rms(v) for k, v in residuals(res).items()},
        "floor": None if res.floor is None else {
            "plane": np.round(res.floor.plane, 6).tolist(),
            "sigma_h_m": round(res.floor.sigma_h_m, 5), "points": res.floor.n_points},
        "target_blob": None if blob is None else {
            "bottom_line": np.round(blob.bottom_line, 4).tolist(), "u_range": list(blob.u_range),
            "edge_rms_px": round(blob.bottom_rms_px, 3), "edge_columns": blob.bottom_n,
            "contact_hidden": blob.touches_bottom, "contrast_sigma": round(blob.contrast, 2),
            "foot_edge": None if blob.edge is None else {
                "sigma_px": round(blob.edge.sigma_v_px(0.5 * sum(blob.u_range)), 3),
                "step_snr": round(blob.edge.snr, 2),
                "weights_s0_s1_s2": np.round(blob.edge.weights, 4).tolist()}},
        "target_notes": list(res.target_notes),
        "depth_model": res.depth_model,
        "depth_models": {m: None if t is None else t.as_json()
                         for m, t in res.targets_by_model.items()},
        "paper_polar_fit": None if res.polar_depth is None else res.polar_depth.as_json(),
        "timings_s": {k: round(v, 4) for k, v in res.timings_s.items()},
    }


def fused_ply(res: Any) -> bytes:
    """The LiDAR and image-derived points in the project's one PLY layout (``drivers.cloudio``):
    x y z, intensity, dop, aop, edge (1 on a Canny edge of S0), source (0 LiDAR, 1 image),
    visible, point_index (the LiDAR slot, -1 for image points), then s0 and edge_strength."""
    from drivers.cloudio import cloud_buffers
    from fusion.cloud import SOURCE_IMAGE

    lid, img = res.cloud, res.image_cloud
    p = res.projection
    n_i = img.n
    uv = np.round(res.image_uv).astype(np.int64) if n_i else np.zeros((0, 2), np.int64)

    def at(a: np.ndarray) -> np.ndarray:
        return np.asarray(a, np.float64)[uv[:, 1], uv[:, 0]] if n_i else np.zeros(0)

    strength = np.concatenate([p.edge, at(res.edge)])
    fields = {
        "dop": np.concatenate([p.dop, at(res.dop)]),
        "aop": np.concatenate([p.aop_deg, at(res.aop_deg)]),
        "edge": (np.nan_to_num(strength) > 0).astype(np.uint8),
        "source": np.concatenate([lid.source, np.full(n_i, SOURCE_IMAGE, np.uint8)]),
        "visible": np.concatenate([p.visible, np.ones(n_i, bool)]).astype(np.uint8),
        "point_index": np.concatenate([lid.slot, np.full(n_i, -1)]).astype(np.int32),
        "s0": np.concatenate([p.s0, at(res.stokes[0])]),
        "edge_strength": strength,
    }
    return b"".join(cloud_buffers(
        ".ply", np.concatenate([lid.xyz_m, img.xyz_m]),
        np.concatenate([lid.intensity, np.zeros(n_i)]), fields=fields,
        comment="polarfuse fused cloud, LiDAR frame (X right, Y forward, Z up), "
                "metres; source 0 = LiDAR, 1 = image"))
