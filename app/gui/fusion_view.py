"""What the Fusion page draws of a fusion, read back from the files ``polarfuse fuse`` wrote
(``fused.ply``, ``glass.json``, ``target.json``) and the session's exposures. No Qt.

The page shows what the command wrote, not a second computation: the points, their DoP, AoP,
edge flag and source (LiDAR or image fill) are the PLY's fields; the glass polygon and the
target box are the JSON files'; the 2D overlay is the LiDAR points put on S0 through the
calibration by :func:`fusion.projection.project_points`, the fusion's own projection.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

CHANNELS = ("intensity", "dop", "aop", "edges")
FILL_RGBA = (1.0, 0.55, 0.1, 1.0)  # image-derived points: one colour, apart from any channel
EDGE_RGBA, NO_EDGE_RGBA = (1.0, 0.15, 0.15, 1.0), (0.35, 0.35, 0.35, 1.0)
SOURCE_LIDAR = 0
AOP_CMAP = "CET-C1"  # cyclic: AoP 0° and 180° are the same orientation


@dataclass(frozen=True)
class FusedScene:
    """One fusion's layers.

    xyz_m : (N, 3) float32, LiDAR frame. intensity, dop, aop_deg : (N,) float. edge : (N,) bool.
    lidar : (N,) bool, True for LiDAR points, False for image-derived fill.
    glass_corners_m : (4, 3) LiDAR frame, or (0, 3) when no pane. target : ``target.json``'s
    first target or None. s0 : (H, W) float64 DN. overlay_uv_px : (M, 2) pixels of the LiDAR
    points in the image; overlay_depth_m : (M,) their camera depths.
    """

    xyz_m: np.ndarray
    intensity: np.ndarray
    dop: np.ndarray
    aop_deg: np.ndarray
    edge: np.ndarray
    lidar: np.ndarray
    glass_corners_m: np.ndarray
    target: dict[str, Any] | None
    s0: np.ndarray
    overlay_uv_px: np.ndarray
    overlay_depth_m: np.ndarray


def load_fused(out: str | Path, session: str | Path, calib: str | Path) -> FusedScene:
    """Read a fusion's outputs in ``out`` (seconds for a session: run it on a job thread)."""
    from app.fuse_inputs import read_calib, read_session
    from drivers.cloudio import read_cloud
    from fusion.polarization import stokes
    from fusion.projection import project_points

    folder = Path(out)
    cloud = read_cloud(folder / "fused.ply")
    f = cloud.fields
    glass = json.loads((folder / "glass.json").read_text())["glass"]
    targets = json.loads((folder / "target.json").read_text())["targets"]
    fi = read_session(session)
    angles = sorted(fi.images)
    s0 = stokes([fi.images[a] for a in angles], [float(a) for a in angles])[0]
    cal = read_calib(calib)
    lidar = np.asarray(f["source"]) == SOURCE_LIDAR
    uv, depth = project_points(cloud.xyz[lidar], cal.K, cal.dist, cal.R, cal.t)
    w, h = cal.size
    inside = (np.isfinite(uv).all(axis=1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5)
              & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5))
    corners = np.asarray(glass.get("corners_lidar") or np.zeros((0, 3)), np.float64)
    return FusedScene(np.asarray(cloud.xyz, np.float32), np.asarray(cloud.intensity),
                      np.asarray(f["dop"]), np.asarray(f["aop"]), np.asarray(f["edge"]) > 0,
                      lidar, corners.reshape(-1, 3), targets[0] if targets else None,
                      np.asarray(s0, np.float64), uv[inside], depth[inside])


def load_layers(out: str | Path, session: str | Path, calib: str | Path
                ) -> tuple[FusedScene, np.ndarray]:
    """:func:`load_fused` and its :func:`overlay_rgb`, as one job computes them."""
    scene = load_fused(out, session, calib)
    return scene, overlay_rgb(scene)


def layer_points(scene: FusedScene, *, channel: str, lidar: bool = True, fill: bool = True
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(xyz (K, 3) float32, rgba (K, 4) float32) of the point layers shown: LiDAR points
    coloured by ``channel`` (one of :data:`CHANNELS`), image fill in :data:`FILL_RGBA`."""
    from app.gui.views import colours_by

    if channel not in CHANNELS:
        raise ValueError(f"channel: {channel!r}; one of {', '.join(CHANNELS)}")
    pick = scene.lidar
    if channel == "edges":
        rgba = np.where(scene.edge[pick, None], EDGE_RGBA, NO_EDGE_RGBA).astype(np.float32)
    elif channel == "aop":
        rgba = colours_by(scene.aop_deg[pick], cmap=AOP_CMAP, levels=(0.0, 180.0))
    else:
        values = scene.intensity if channel == "intensity" else scene.dop
        rgba = colours_by(values[pick], cmap="viridis",
                          levels=(0.0, 1.0) if channel == "dop" else None)
    parts_xyz, parts_rgba = [], []
    if lidar:
        parts_xyz.append(scene.xyz_m[pick])
        parts_rgba.append(rgba)
    if fill:
        n_fill = int((~pick).sum())
        parts_xyz.append(scene.xyz_m[~pick])
        parts_rgba.append(np.tile(np.asarray(FILL_RGBA, np.float32), (n_fill, 1)))
    if not parts_xyz:
        return np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32)
    return (np.concatenate(parts_xyz).astype(np.float32),
            np.concatenate(parts_rgba).astype(np.float32))


def box_segments(center_m: np.ndarray, size_m: np.ndarray) -> np.ndarray:
    """(12, 2, 3) the edges of an axis-aligned box (LiDAR frame), as ``CloudView.set_lines``
    takes them."""
    c = np.asarray(center_m, np.float64).reshape(3)
    half = np.asarray(size_m, np.float64).reshape(3) / 2
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * half + c
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8)
             if bin(i ^ j).count("1") == 1]  # corners that differ along one axis
    return np.array([[corners[i], corners[j]] for i, j in edges])


def _m(v: float | None) -> str:
    """Metres to the millimetre; ``?`` for what is not known (a bounds target's height)."""
    return "?" if v is None else f"{v:.3f}"


def summary_text(summary: dict[str, Any]) -> str:
    """``fuse_session``'s summary in lines an operator reads: the pane, the target, the times,
    where the files went."""
    g = summary.get("glass") or {}
    t = summary.get("target")
    lines = [f"glass: {g.get('pane_points', 0)} points on the pane, plane rms "
             f"{1000 * float(g.get('rms_m') or 0):.1f} mm, {g.get('blind_slots', 0)} slots blind "
             "behind it" if g else "glass: none found"]
    if t is not None:
        near, far = t.get("range_interval_m") or (None, None)
        centre = ", ".join(_m(v) for v in t.get("center_lidar") or ())
        line = (f"target: {target_label(t)} ({t.get('case')}), interval {_m(near)}–{_m(far)} m, "
                f"centre [{centre}] m (LiDAR frame)")
        widths = t.get("width_interval_m")
        if widths:
            line += f", {_m(widths[0])}–{_m(widths[1])} m wide at those ends"
        lines.append(line)
    times = summary.get("timings_s") or {}
    lines.append("times: " + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()))
    lines.append(f"written to {summary.get('out')}")
    return "\n".join(lines)


def target_box(target: dict[str, Any] | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(centre (3,), size (3,)) metres of ``target.json``'s target, each None where the file
    has none or part of it is null (a target seen only in part has no full extent)."""

    def vec(key: str) -> np.ndarray | None:
        raw = None if target is None else target.get(key)
        if raw is None or len(raw) != 3 or any(v is None for v in raw):
            return None
        v = np.asarray(raw, np.float64)
        return v if np.isfinite(v).all() else None

    return vec("center_lidar"), vec("size_m")


def target_label(target: dict[str, Any] | None) -> str:
    """The target's range as the box's label: ``5.031 ± 0.012 m``, or its bounds."""
    if target is None:
        return ""
    if target.get("range_m") is not None:
        return f"{target['range_m']:.3f} ± {target['range_sigma_m']:.3f} m"
    near, far = target["range_interval_m"]
    return f"{near:.2f}–{far:.2f} m"


def overlay_rgb(scene: FusedScene, *, radius_px: int = 1) -> np.ndarray:
    """(H, W, 3) uint8: S0 in grey (1st–99.5th percentile stretched) with each LiDAR point drawn
    on its pixel and ``radius_px`` around, coloured by camera depth (near yellow, far purple).
    Drawn into the array here, off the GUI thread, rather than as one Qt item per point."""
    from app.gui.views import colours_by

    s0 = scene.s0
    lo, hi = np.percentile(s0, [1.0, 99.5])
    grey = np.clip((s0 - lo) / max(float(hi - lo), 1e-9), 0, 1)
    img = np.repeat((grey * 255).astype(np.uint8)[..., None], 3, axis=2)
    if len(scene.overlay_uv_px) == 0:
        return img
    rgba = colours_by(-scene.overlay_depth_m, cmap="plasma")
    rgb = (rgba[:, :3] * 255).astype(np.uint8)
    h, w = s0.shape
    cu = np.round(scene.overlay_uv_px[:, 0]).astype(np.int64)
    cv = np.round(scene.overlay_uv_px[:, 1]).astype(np.int64)
    for dv in range(-radius_px, radius_px + 1):
        for du in range(-radius_px, radius_px + 1):
            u, v = np.clip(cu + du, 0, w - 1), np.clip(cv + dv, 0, h - 1)
            img[v, u] = rgb
    return img
