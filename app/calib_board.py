"""Board captures → 2D–3D pairs, one session per pose, and the calibration scored pose by pose.

Per session: S0 of the four exposures ((I0 + I45 + I90 + I135)/2) gives the board in the image
(:func:`fusion.board_image.find_board`: inner and outer corners, σ in pixels); the accumulated
LiDAR cloud gives it in the LiDAR frame (:func:`fusion.board_lidar.find_board_lidar`: the
board's pose from its plane and edges, σ in metres). A pose gives one pair per inner checker
corner (its LiDAR point from the board's pose), per outer corner and for the centre. Each
pair's σ (pixels) joins the image's σ and the LiDAR's, the latter taken to pixels at the
point's depth: σ² = σ_img² + (f·σ_lidar/Z)².

With K given, the image corners are found on undistorted pixels and put back through the lens
(the solvers project with the distortion); without it, on the raw pixels.

Held out: leave one pose out — each pose's pairs are scored by the calibration fitted on the
other poses, and the metrics taken over all of them (``metrics.heldout``, ``folds`` = poses).
``truth.json`` is never read here.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusion.board_image import BoardGeometry, find_board
from fusion.board_lidar import BoardInLidar, Checker, find_board_lidar
from fusion.calibration import calibrate, evaluate, pair_errors
from fusion.calibration.recipe import CalibrationRun
from fusion.camera import Camera, normalized, to_pixels
from fusion.cloud import accumulate
from fusion.metrics import DEFAULT_TAU_PX, MatchMetrics, match_metrics
from fusion.pairs import Pairs

log = logging.getLogger(__name__)

# The bench's board (and the simulator's calib-board): 10 × 7 squares of 8 cm, the checker
# reaching the board's edge.
BENCH_BOARD = BoardGeometry(cols=9, rows=6, square_m=0.08, margin_m=0.08)
MIN_POSES = 3  # leave-one-pose-out needs two poses to fit, and a third keeps the fit rigid


@dataclass(frozen=True)
class PosePairs:
    """One pose's pairs and where they came from (``source`` = the session folder);
    ``size`` the (width, height) pixels of its images."""

    session: str
    pairs: Pairs
    image_sigma_px: float
    lidar_sigma_m: float
    board_lidar: BoardInLidar
    size: tuple[int, int]


@dataclass(frozen=True)
class BoardMiss:
    """A session whose board was not found: ``sensor`` is "camera" or "lidar"."""

    session: str
    sensor: str
    why: str


def s0_image(images: dict[int, np.ndarray]) -> np.ndarray:
    return 0.5 * (images[0] + images[45] + images[90] + images[135])


def pose_pairs(session: str | Path, *, geometry: BoardGeometry = BENCH_BOARD,
               camera: Camera | None = None, inputs: Any = None) -> PosePairs | BoardMiss:
    """The pairs of one board session, or why there are none (:class:`BoardMiss`).

    ``inputs`` : the session as :func:`app.fuse_inputs.read_session` read it, when the caller
    has it already (read here otherwise).
    """
    from app.fuse_inputs import read_session

    name = str(session)
    fi = read_session(session) if inputs is None else inputs
    board_img = find_board(s0_image(fi.images), geometry, camera=camera)
    if board_img is None:
        return BoardMiss(name, "camera", f"no {geometry.cols}x{geometry.rows} checker in S0")
    cloud = accumulate(fi.dirs_lidar, fi.range_m, fi.intensity, min_returns=3)
    m = geometry.margin_m
    width = (geometry.cols - 1) * geometry.square_m + 2 * m
    height = (geometry.rows - 1) * geometry.square_m + 2 * m
    board = find_board_lidar(cloud, fi.dirs_lidar, width_m=width, height_m=height,
                             checker=Checker(geometry.square_m, m, geometry.cols, geometry.rows))
    if board is None:
        return BoardMiss(name, "lidar", f"no flat {width:g} x {height:g} m board in the cloud")
    inner_xy = geometry.inner_xy_m()
    centre_xy = np.array([[(geometry.cols - 1) * geometry.square_m / 2,
                           (geometry.rows - 1) * geometry.square_m / 2]])
    xy = np.vstack([inner_xy, geometry.outer_xy_m(), centre_xy])
    xyz = board.board_to_lidar(xy + m)
    h = board_img.H
    ph = np.column_stack([xy, np.ones(len(xy))]) @ h.T
    uv = ph[:, :2] / ph[:, 2:]
    n_in = len(inner_xy)
    uv[:n_in] = board_img.corners_px
    sig_img = np.concatenate([np.full(n_in, board_img.corner_sigma_px), board_img.outer_sigma_px,
                              [board_img.corner_sigma_px / np.sqrt(n_in)]])
    sig_lid = np.concatenate([np.full(n_in, board.corner_sigma_m.mean()), board.corner_sigma_m,
                              [board.centre_sigma_m]])
    if camera is not None:
        xy_n = normalized(uv, Camera(K=camera.K, dist=np.zeros(5)))
        uv = to_pixels(xy_n[:, 0], xy_n[:, 1], camera.K, camera.dist)
        f_px = float(camera.K[0, 0])
    else:
        f_px = float(fi.images[0].shape[1])  # about the focal length of a 40–60° lens
    depth_m = np.maximum(xyz[:, 1], 0.1)  # the LiDAR's boresight is near the camera's
    sigma = np.sqrt(sig_img**2 + (f_px * sig_lid / depth_m) ** 2)
    dop, aop = polarization_at(fi.images, uv)
    pairs = Pairs(uv, xyz, sigma_px=np.maximum(sigma, 0.05), dop=dop, aop_deg=aop,
                  intensity=reflectivity_near(cloud, xyz), source=name)
    h_px, w_px = fi.images[0].shape
    return PosePairs(name, pairs, board_img.corner_sigma_px, float(board.corner_sigma_m.mean()),
                     board, (int(w_px), int(h_px)))


@dataclass(frozen=True)
class BoardViews:
    """The checker's inner corners (raw pixels, lens in them) in each session's S0 that shows
    it, for the camera's intrinsics: ``corners_px`` per view (N, 2), ``used`` their indices
    among the sessions, ``missed`` the sessions without it, ``size`` the images' (w, h)."""

    corners_px: list[np.ndarray]
    used: list[int]
    missed: list[BoardMiss]
    size: tuple[int, int]


def board_views(sessions: list[str | Path], *, geometry: BoardGeometry = BENCH_BOARD
                ) -> BoardViews:
    """The checker in every session's S0 (:func:`fusion.board_image.find_board`, no K).

    Raises ``ValueError`` naming the session whose image size differs from the first's.
    """
    from app.fuse_inputs import read_session

    corners, used, missed = [], [], []
    size: tuple[int, int] | None = None
    for i, session in enumerate(sessions):
        s0 = s0_image(read_session(session, max_frames=1).images)
        shape = (int(s0.shape[1]), int(s0.shape[0]))
        if size is not None and shape != size:
            raise ValueError(f"{session}: images {shape[0]}x{shape[1]}, the first session's "
                             f"{size[0]}x{size[1]}")
        size = shape
        found = find_board(s0, geometry)
        if found is None:
            missed.append(BoardMiss(str(session), "camera",
                                    f"no {geometry.cols}x{geometry.rows} checker in S0"))
            continue
        corners.append(found.corners_px)
        used.append(i)
    return BoardViews(corners, used, missed, size or (0, 0))


def polarization_at(images: dict[int, np.ndarray], uv: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """DoP ([0, 1]) and AoP (degrees) at pixels (N, 2), nearest pixel (for paper-polar)."""
    h, w = images[0].shape
    col = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    row = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    i0, i45, i90, i135 = (images[a][row, col] for a in (0, 45, 90, 135))
    s0 = np.maximum(0.5 * (i0 + i45 + i90 + i135), 1e-9)
    s1, s2 = i0 - i90, i45 - i135
    dop = np.clip(np.hypot(s1, s2) / s0, 0.0, 1.0)
    return dop, np.degrees(0.5 * np.arctan2(s2, s1)) % 180.0


def reflectivity_near(cloud: Any, xyz: np.ndarray) -> np.ndarray:
    """The LiDAR reflectivity of the cloud point nearest each point (N, 3) (for paper-polar)."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(cloud.xyz_m).query(xyz)
    return np.clip(np.asarray(cloud.intensity, dtype=np.float64)[idx], 0.0, 255.0)


def join(poses: list[PosePairs], source: str) -> tuple[Pairs, np.ndarray]:
    """All poses' pairs in one set, and the pose index of every pair."""
    uv = np.vstack([p.pairs.uv_px for p in poses])
    xyz = np.vstack([p.pairs.xyz_m for p in poses])
    sig = np.concatenate([p.pairs.sigma for p in poses])
    group = np.concatenate([np.full(len(p.pairs), i) for i, p in enumerate(poses)])
    feats = {}
    for name in ("dop", "aop_deg", "intensity"):
        cols = [getattr(p.pairs, name) for p in poses]
        feats[name] = None if any(c is None for c in cols) else np.concatenate(cols)
    return Pairs(uv, xyz, sigma_px=sig, source=source, **feats), group


def leave_one_pose_out(pairs: Pairs, group: np.ndarray, *, method: str, camera: Camera | None,
                       seed: int, ransac_sigmas: float, tau_px: float
                       ) -> tuple[MatchMetrics, np.ndarray, np.ndarray]:
    """Held-out metrics, and per-pair held-out errors (px, mm): each pose's pairs scored by
    the calibration fitted on every other pose."""
    r = np.full(len(pairs), np.nan)
    e = np.full(len(pairs), np.nan)
    for g in np.unique(group):
        test = group == g
        cal = calibrate(pairs.subset(~test), method=method, camera=camera, seed=seed,
                        ransac_sigmas=ransac_sigmas)
        r[test], e[test] = pair_errors(cal, pairs.subset(test))
    return match_metrics(r, e, tau_px=tau_px), r, e


@dataclass(frozen=True)
class BoardRun:
    """A calibration from board sessions: the run, the poses used and missed, per-pair
    errors on the fit and held out, the pose of every pair."""

    run: CalibrationRun
    poses: list[PosePairs]
    missed: list[BoardMiss]
    group: np.ndarray
    fit_px: np.ndarray
    fit_mm: np.ndarray
    heldout_px: np.ndarray
    heldout_mm: np.ndarray

    def record(self) -> dict[str, Any]:
        """CALIB.json with a ``board`` block: per pose its pairs, σ and residuals."""
        doc = self.run.record()
        per_pose = []
        for i, p in enumerate(self.poses):
            sel = self.group == i
            per_pose.append({
                "session": p.session, "pairs": int(sel.sum()),
                "image_sigma_px": p.image_sigma_px, "lidar_sigma_m": p.lidar_sigma_m,
                "fit_e_avg_px": float(np.nanmean(self.fit_px[sel])),
                "fit_e_max_px": float(np.nanmax(self.fit_px[sel])),
                "heldout_e_avg_px": float(np.nanmean(self.heldout_px[sel])),
                "heldout_e_max_px": float(np.nanmax(self.heldout_px[sel])),
            })
        doc["metrics"]["heldout"]["scheme"] = "leave-one-pose-out"
        doc["board"] = {"poses": per_pose,
                        "missed": [{"session": m.session, "sensor": m.sensor, "why": m.why}
                                   for m in self.missed]}
        return doc


def calibrate_boards(
    sessions: list[str | Path], *, geometry: BoardGeometry = BENCH_BOARD,
    camera: Camera | None = None, method: str = "pnp-lm", seed: int = 0,
    ransac_sigmas: float = 4.0, tau_px: float = DEFAULT_TAU_PX, option: str = "--board",
) -> BoardRun:
    """Pairs from every board session, the calibration, its scores on the fit and held out.

    Raises ``ValueError`` naming the sessions when fewer than :data:`MIN_POSES` have the board
    in both sensors; a session missing it in one sensor is logged with the sensor and skipped.
    """
    found: list[PosePairs] = []
    missed: list[BoardMiss] = []
    for s in sessions:
        got = pose_pairs(s, geometry=geometry, camera=camera)
        if isinstance(got, BoardMiss):
            log.warning("%s: board not found in the %s (%s); pose left out", got.session,
                        got.sensor, got.why)
            missed.append(got)
        else:
            found.append(got)
    if len(found) < MIN_POSES:
        named = ("; ".join(f"{m.session}: not in the {m.sensor}" for m in missed)
                 or "none missed: give more poses")
        raise ValueError(f"{option}: {len(found)} of {len(sessions)} sessions have the board in "
                         f"both sensors, need {MIN_POSES} ({named})")
    return calibrate_poses(found, missed, camera=camera, method=method, seed=seed,
                           ransac_sigmas=ransac_sigmas, tau_px=tau_px, option=option)


def image_size(poses: list[PosePairs], *, camera: Camera | None = None) -> tuple[int, int]:
    """The (width, height) pixels every pose's images share; ``ValueError`` naming the pose
    whose size differs from the first's, or the K.json whose size differs from theirs."""
    size = poses[0].size
    for p in poses[1:]:
        if p.size != size:
            raise ValueError(f"{p.session}: images {p.size[0]}x{p.size[1]}, "
                             f"{poses[0].session}'s {size[0]}x{size[1]}")
    if camera is not None and camera.size is not None and tuple(camera.size) != size:
        raise ValueError(f"--K: K.json is for {camera.size[0]}x{camera.size[1]} images, the "
                         f"board sessions' are {size[0]}x{size[1]}")
    return size


def calibrate_poses(found: list[PosePairs], missed: list[BoardMiss], *, camera: Camera | None,
                    method: str, seed: int, ransac_sigmas: float, tau_px: float,
                    option: str = "--board") -> BoardRun:
    """The calibration of the poses' pairs (all poses joined), scored on the fit and
    leave-one-pose-out; the poses' image size recorded with it (:func:`image_size`).
    ``missed`` is carried into the record."""
    size = image_size(found, camera=camera)
    pairs, group = join(found, option)
    cal = calibrate(pairs, method=method, camera=camera, seed=seed, ransac_sigmas=ransac_sigmas)
    cal = dataclasses.replace(cal, size=size)
    metrics = evaluate(cal, pairs, tau_px=tau_px)
    fit_px, fit_mm = pair_errors(cal, pairs)
    held, hr, he = leave_one_pose_out(pairs, group, method=method, camera=camera, seed=seed,
                                      ransac_sigmas=ransac_sigmas, tau_px=tau_px)
    run = CalibrationRun(cal, metrics, held, None, len(found))
    return BoardRun(run, found, missed, group, fit_px, fit_mm, hr, he)


def fig25_png(br: BoardRun, *, tau_px: float) -> bytes:
    """A plot like the paper's Fig. 25: the error of every pair, pixels, on the fit (blue dots)
    and held out (red crosses), pose by pose (grey separators), τ dashed; PNG bytes (drawn with
    OpenCV, the project's image library)."""
    import cv2

    w, h, left, bottom, top, right = 1000, 420, 60, 40, 30, 20
    img = np.full((h, w, 3), 255, np.uint8)
    n = len(br.fit_px)
    y_max = float(np.nanmax(np.concatenate([br.fit_px, br.heldout_px, [tau_px]]))) * 1.1

    def at(i: float, e: float) -> tuple[int, int]:
        return (int(left + (w - left - right) * (i + 0.5) / max(n, 1)),
                int(h - bottom - (h - bottom - top) * e / y_max))

    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for k in range(6):
        e = y_max * k / 5
        cv2.putText(img, f"{e:.1f}", (5, at(0, e)[1] + 4), font, 0.4, (0, 0, 0), 1)
    for g in range(1, len(br.poses)):
        x = at(float(np.flatnonzero(br.group == g)[0]) - 0.5, 0)[0]
        cv2.line(img, (x, top), (x, h - bottom), (200, 200, 200), 1)
    y_tau = at(0, tau_px)[1]
    for x in range(left, w - right, 12):
        cv2.line(img, (x, y_tau), (min(x + 6, w - right), y_tau), (0, 0, 0), 1)
    for i in range(n):
        if np.isfinite(br.fit_px[i]):
            cv2.circle(img, at(i, br.fit_px[i]), 2, (200, 90, 0), -1)
        if np.isfinite(br.heldout_px[i]):
            cx, cy = at(i, br.heldout_px[i])
            cv2.line(img, (cx - 3, cy - 3), (cx + 3, cy + 3), (0, 0, 220), 1)
            cv2.line(img, (cx - 3, cy + 3), (cx + 3, cy - 3), (0, 0, 220), 1)
    cv2.putText(img, f"per-pair reprojection error (px): {n} pairs, {len(br.poses)} poses; "
                f"dots fit, crosses held out (one pose out), dashed tau = {tau_px:g} px",
                (left, 20), font, 0.45, (0, 0, 0), 1)
    cv2.putText(img, "pair, grouped by board pose", (w // 2 - 100, h - 12), font, 0.45,
                (0, 0, 0), 1)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("figure: PNG encoding failed")
    return bytes(buf.tobytes())


def run_board(args: Any) -> int:
    """``polarfuse calibrate --board SESSION… --out CALIB.json`` (writes CALIB.png beside it)."""
    from app.common import UsageError, emit
    from app.io_calib import read_camera_json, write_json
    from app.io_out import refuse_existing, writing
    from drivers.fileio import atomic_write_bytes

    png = Path(args.out).with_suffix(".png")
    refuse_existing("--out", [args.out, png], overwrite=args.overwrite)
    for s in args.board:
        if not Path(s).is_dir():
            raise UsageError(f"{s}: not a session folder")
    camera = read_camera_json(args.k_json) if args.k_json else None
    try:
        br = calibrate_boards(list(args.board), camera=camera, method=args.method,
                              seed=args.seed, ransac_sigmas=args.ransac_sigmas,
                              tau_px=args.tau_px)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    doc = br.record()  # with the sessions' image size: export and fuse need it
    if args.size is not None and list(args.size) != doc["size"]:
        raise UsageError(f"--size: {args.size[0]}x{args.size[1]}, but the sessions' images "
                         f"are {doc['size'][0]}x{doc['size'][1]}")
    with writing("--out", args.out):
        write_json(args.out, doc)
    with writing("--out", png):
        atomic_write_bytes(png, fig25_png(br, tau_px=args.tau_px))
    m, h = br.run.metrics, br.run.heldout
    assert h is not None
    text = (f"{args.out}: {len(br.poses)} poses ({len(br.missed)} left out), "
            f"{len(br.group)} pairs, method {br.run.calibration.method}\n"
            f"fit:      matching {m.matching_rate:.1%} at {m.tau_px:g} px, E_avg {m.e_avg_px:.2f} "
            f"px / {m.e_avg_mm:.1f} mm, E_max {m.e_max_px:.2f} px / {m.e_max_mm:.1f} mm\n"
            f"held out: matching {h.matching_rate:.1%}, E_avg {h.e_avg_px:.2f} px / "
            f"{h.e_avg_mm:.1f} mm, E_max {h.e_max_px:.2f} px / {h.e_max_mm:.1f} mm "
            f"(leave one pose out)\nper-pair errors: {png}")
    emit(args, {"out": str(args.out), "figure": str(png), **doc["metrics"],
                "board": doc["board"]}, text)
    return 0
