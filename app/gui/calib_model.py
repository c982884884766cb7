"""What the Calibration page holds and computes, without Qt: board sessions loaded, poses and
pairs dropped, manual pairs picked, the calibration solved and saved.

Every step calls the functions ``polarfuse calibrate --board`` and ``polarfuse export`` call:
the pairs of a pose are :func:`app.calib_board.pose_pairs`, the solve is
:func:`app.calib_board.calibrate_poses` (the one ``calibrate_boards`` ends with), the
record is :meth:`app.calib_board.BoardRun.record`, the figure
:func:`app.calib_board.fig25_png`, and each export ``app.cmd_export.run``. What this module adds
is only the choice of inputs: which poses, which pairs, which manual pairs.

A manual pair joins the pose it was picked on (a pixel of that pose's S0, a LiDAR slot picked on
that pose's reflectivity panorama), so leave-one-pose-out holds it out with its pose.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.calib_board import (
    BoardMiss,
    BoardRun,
    PosePairs,
    calibrate_poses,
    fig25_png,
    join,
    pose_pairs,
)
from fusion.camera import Camera
from fusion.cloud import Cloud, accumulate
from fusion.metrics import DEFAULT_TAU_PX
from fusion.pairs import Pairs

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

MANUAL_SIGMA_PX = 2.0  # a pixel and a LiDAR slot picked by eye: about a slot's width at 5 m
PX_PER_DEG = 320 / 140  # the panorama's scale, as `lidar panorama` draws it by default
EXPORTS = {"kitti": ".kitti.txt", "ros": ".ros.yaml", "koide3": ".koide3.json"}
SOURCE = "--board"  # the pairs are named as the command names them


@dataclass(frozen=True)
class PoseView:
    """One board session as the page shows it.

    found : its pairs (:class:`PosePairs`) or why there are none (:class:`BoardMiss`).
    s0 : (H, W) float64 DN, the image the board was looked for in.
    cloud : the accumulated LiDAR cloud (one point per slot with a return).
    panorama : (Hp, Wp) uint8 reflectivity; pano_map : `lidar panorama`'s slot map
        {slot, u, v, azimuth_deg, elevation_deg, reflectivity}.
    pano_corners_px : (N, 2) where the board's LiDAR corners fall on the panorama (NaN: no
        slot); s0_levels : S0's display levels (1st, 99.5th percentile). Both made with the
        rest on the job thread, so showing a pose computes nothing on the GUI thread.
    images : {0, 45, 90, 135: (H, W) DN}, the per-angle images S0 was made of: a manual
        pair's DoP and AoP are read off them as the board's own pairs' are.
    """

    session: Path
    found: PosePairs | BoardMiss
    s0: np.ndarray
    cloud: Cloud
    panorama: np.ndarray
    pano_map: dict[str, np.ndarray]
    pano_corners_px: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    s0_levels: tuple[float, float] = (0.0, 1.0)
    images: dict[int, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return isinstance(self.found, PosePairs)

    def slot_at(self, u_px: float, v_px: float, *, max_px: float = 3.0) -> int | None:
        """The slot drawn nearest panorama pixel (u, v), None when none lies within ``max_px``.

        Slots whose directions round to one pixel share it; the one the image shows there
        (the last written, as numpy assigns) is the one returned.
        """
        m = self.pano_map
        d2 = (m["u"] - u_px) ** 2 + (m["v"] - v_px) ** 2
        if d2.size == 0 or d2.min() > max_px**2:
            return None
        return int(m["slot"][np.flatnonzero(d2 == d2.min())[-1]])

    def point_of_slot(self, slot: int) -> np.ndarray | None:
        """The cloud's point (3,) metres, LiDAR frame, of ``slot``; None: the slot kept none."""
        hit = np.flatnonzero(self.cloud.slot == slot)
        return None if hit.size == 0 else np.asarray(self.cloud.xyz_m[hit[0]], np.float64)


def load_pose(session: str | Path, *, camera: Camera | None = None) -> PoseView:
    """Read one board session and find its board (seconds: run it on a job thread)."""
    from app.calib_board import s0_image  # the S0 the board is found in, as the CLI takes it
    from app.cmd_panorama import panorama
    from app.fuse_inputs import read_session

    root = Path(session)
    fi = read_session(root)
    found = pose_pairs(root, camera=camera, inputs=fi)
    cloud = accumulate(fi.dirs_lidar, fi.range_m, fi.intensity)
    img, slot_map = panorama(fi.dirs_lidar, fi.intensity, fi.range_m > 0, px_per_deg=PX_PER_DEG)
    s0 = s0_image(fi.images)
    view = PoseView(root, found, s0, cloud, img, slot_map, images=dict(fi.images))
    lo, hi = (float(v) for v in np.percentile(s0, [1.0, 99.5]))
    return dataclasses.replace(view, pano_corners_px=corners_on_panorama(view),
                               s0_levels=(lo, hi if hi > lo else lo + 1.0))


@dataclass(frozen=True)
class ManualPair:
    """A pair picked by hand on pose ``pose``: pixel (u, v) and the LiDAR point of ``slot``,
    with what the board's own pairs carry for paper-polar: DoP ([0, 1]) and AoP (degrees) at
    the pixel, and the slot's reflectivity (0–255)."""

    pose: int
    uv_px: tuple[float, float]
    slot: int
    xyz_m: tuple[float, float, float]
    dop: float
    aop_deg: float
    intensity: float


def manual_pair(view: PoseView, pose: int, uv_px: tuple[float, float], slot: int
                ) -> ManualPair | None:
    """The pair of pixel ``uv_px`` and ``slot`` on ``view`` (pose ``pose``), its DoP, AoP and
    reflectivity taken by the functions :func:`app.calib_board.pose_pairs` takes them by;
    None when the slot kept no point."""
    from app.calib_board import polarization_at, reflectivity_near

    xyz = view.point_of_slot(slot)
    if xyz is None:
        return None
    u, v = (float(c) for c in uv_px)
    dop, aop = polarization_at(view.images, np.array([[u, v]]))
    x, y, z = (float(c) for c in xyz)
    intensity = reflectivity_near(view.cloud, xyz[None])
    return ManualPair(pose, (u, v), slot, (x, y, z), float(dop[0]), float(aop[0]),
                      float(intensity[0]))


@dataclass(frozen=True)
class PairRef:
    """Where a pair of the solved set came from: pose index, index in that pose's pairs (or in
    the manual list when ``manual``)."""

    pose: int
    index: int
    manual: bool = False


@dataclass
class Selection:
    """What the user chose: poses left out, pairs dropped, pairs added."""

    dropped_poses: set[int] = field(default_factory=set)
    dropped_pairs: set[tuple[int, int]] = field(default_factory=set)  # (pose, index)
    manual: list[ManualPair] = field(default_factory=list)


@dataclass(frozen=True)
class Solved:
    """A solve: the command's :class:`BoardRun` and, for each of its pairs, where it came from.

    ``run.poses[k]`` is pose ``pose_index[k]`` of the loaded list.
    """

    run: BoardRun
    refs: list[PairRef]
    pose_index: list[int]


def _pose_inputs(poses: list[PoseView], sel: Selection
                 ) -> tuple[list[PosePairs], list[PairRef], list[int]]:
    """Each kept pose's pairs less those dropped, plus its manual pairs."""
    used: list[PosePairs] = []
    refs: list[PairRef] = []
    index: list[int] = []
    for i, view in enumerate(poses):
        if not isinstance(view.found, PosePairs) or i in sel.dropped_poses:
            continue
        pp = view.found
        keep = np.array([(i, j) not in sel.dropped_pairs for j in range(len(pp.pairs))])
        parts = [dataclasses.replace(pp, pairs=pp.pairs.subset(keep))]
        refs += [PairRef(i, int(j)) for j in np.flatnonzero(keep)]
        picked = [(k, m) for k, m in enumerate(sel.manual) if m.pose == i]
        if picked:
            extra = Pairs(np.array([m.uv_px for _, m in picked]),
                          np.array([m.xyz_m for _, m in picked]),
                          sigma_px=np.full(len(picked), MANUAL_SIGMA_PX),
                          dop=np.array([m.dop for _, m in picked]),
                          aop_deg=np.array([m.aop_deg for _, m in picked]),
                          intensity=np.array([m.intensity for _, m in picked]), source=SOURCE)
            parts.append(dataclasses.replace(pp, pairs=extra))
            refs += [PairRef(i, k, manual=True) for k, _ in picked]
        pairs, _ = join(parts, SOURCE)
        if len(pairs):
            used.append(dataclasses.replace(pp, pairs=pairs))
            index.append(i)
    return used, refs, index


def solve(poses: list[PoseView], sel: Selection, *, camera: Camera | None = None,
          method: str = "pnp-lm", seed: int = 0, ransac_sigmas: float = 4.0,
          tau_px: float = DEFAULT_TAU_PX) -> Solved:
    """The calibration of the chosen poses and pairs, scored on the fit and leave-one-pose-out,
    as ``calibrate_boards`` scores it. ``ValueError`` naming the shortfall when fewer than the
    command's minimum of poses remain (seconds: run it on a job thread)."""
    from app.calib_board import MIN_POSES

    used, refs, index = _pose_inputs(poses, sel)
    if len(used) < MIN_POSES:
        raise ValueError(f"{len(used)} poses with pairs left, need {MIN_POSES} "
                         "(put a pose back or load more board sessions)")
    missed = [v.found for v in poses if isinstance(v.found, BoardMiss)]
    run = calibrate_poses(used, missed, camera=camera, method=method, seed=seed,
                          ransac_sigmas=ransac_sigmas, tau_px=tau_px, option=SOURCE)
    return Solved(run, refs, index)


def per_pose_errors(solved: Solved) -> list[dict[str, float]]:
    """Per solved pose: mean and max pixel error on the fit and held out (``record()``'s own)."""
    keys = ("fit_e_avg_px", "fit_e_max_px", "heldout_e_avg_px", "heldout_e_max_px")
    return [{k: float(p[k]) for k in keys} for p in solved.run.record()["board"]["poses"]]


def outputs(out: Path) -> list[Path]:
    """Every file :func:`save` writes for CALIB.json ``out``: it, its figure, its exports."""
    return [out, out.with_suffix(".png"), *(out.with_suffix(s) for s in EXPORTS.values())]


def save(solved: Solved, out: str | Path, *, size: tuple[int, int], camera: Camera | None = None,
         tau_px: float = DEFAULT_TAU_PX, overwrite: bool = False) -> list[Path]:
    """CALIB.json and its Fig. 25 PNG as ``calibrate --board`` writes them, then each export
    beside it through ``polarfuse export``'s own ``run``. An existing output is refused unless
    ``overwrite`` (``UsageError`` naming it, nothing written).

    ``size`` : (width, height) pixels of the board images, recorded when no K.json gave it
    (fuse and export need it; the solve records the same, from the poses' S0).
    """
    from app.cmd_export import run as export_run
    from app.io_calib import write_json
    from app.io_out import refuse_existing, writing
    from drivers.fileio import atomic_write_bytes

    out = Path(out)
    files = outputs(out)
    refuse_existing("save", files, overwrite=overwrite)
    doc: dict[str, Any] = solved.run.record()
    doc["size"] = list(camera.size if camera is not None and camera.size is not None
                       else size)
    with writing("save", out):
        write_json(out, doc)
    with writing("save", files[1]):
        atomic_write_bytes(files[1], fig25_png(solved.run, tau_px=tau_px))
    for fmt, suffix in EXPORTS.items():
        export_run(argparse.Namespace(calib=out, format=fmt, out=out.with_suffix(suffix),
                                      overwrite=True, json=False))
    log.info("calibration saved: %s", ", ".join(str(f) for f in files))
    return files


def corners_on_panorama(view: PoseView) -> np.ndarray:
    """(N, 2) panorama pixels (u, v) of the pose's LiDAR corners: the slot of the cloud point
    nearest each corner, drawn where `lidar panorama` draws that slot (empty without pairs)."""
    from scipy.spatial import cKDTree

    if not isinstance(view.found, PosePairs) or len(view.cloud.xyz_m) == 0:
        return np.zeros((0, 2))
    _, idx = cKDTree(view.cloud.xyz_m).query(view.found.pairs.xyz_m)
    slots = view.cloud.slot[idx]
    m = view.pano_map
    where = {int(s): k for k, s in enumerate(m["slot"])}
    rows = [where.get(int(s), -1) for s in slots]
    return np.array([(m["u"][k], m["v"][k]) if k >= 0 else (np.nan, np.nan) for k in rows],
                    np.float64).reshape(-1, 2)
