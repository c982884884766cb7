"""One session fused: the steps of ``polarfuse fuse`` on plain arrays, in order.

1. Stokes from the four exposures (``fusion.polarization``), Gaussian-filtered; DoP, AoP.
   (The target is segmented on the unfiltered planes, step 5.)
2. The LiDAR frames accumulated per slot (``fusion.cloud``), gated to the sensor's 0.2–40 m.
3. The pane (``fusion.glass``): plane, visible corners, blind zone; its sides refined where the
   camera sees through it (``fusion.glass_image``).
4. Every LiDAR point coloured through the occlusion-aware projection (``fusion.projection``);
   the pane's own points are see-through.
5. Behind the pane: the target segmented in the image (``fusion.fill``), the floor fitted in
   front of the glass, the target ranged (``fusion.ranging``: contact or bounds), and the
   target's pixels back-projected into image-derived points with a per-point σ.
   The paper's M_polar reading (``fusion.paperpolar``: depth regressed on DoP, AoP, S0 around
   the pane) ranges the same target as a second depth model; ``depth_model`` picks which one
   gives ``target`` and the image-derived points, and ``targets_by_model`` holds both.

The GUI and the CLI call :func:`fuse`; it reads and writes nothing.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from fusion.cloud import SOURCE_IMAGE, Cloud, accumulate
from fusion.fill import TargetBlob, find_target, footprint_mask, image_points, less_nearer
from fusion.glass import Glass, blind_zone, find_glass
from fusion.glass_image import PaneOutline, refine_outline
from fusion.paperpolar import PAPER_POLAR, PolarDepth, fit_polar_depth, polar_target
from fusion.projection import Projection, colour_points, edge_strength, project_points, splat_for
from fusion.ranging import BOUNDS, Floor, Target, camera_rays, fit_floor, range_target, ray_plane

log = logging.getLogger(__name__)

ANGLES_DEG = (0.0, 45.0, 90.0, 135.0)
GEOMETRY = "geometry"  # depth from the floor contact or the bounds (fusion.ranging)
DEPTH_MODELS = (GEOMETRY, PAPER_POLAR)
Progress = Callable[[str, float], None]


class FuseError(ValueError):
    """The inputs hold no answer (no pane, nothing behind it); the message says what is missing."""


@dataclass(frozen=True)
class Camera:
    """K (3, 3) px, dist (5,), R (3, 3) and t (3,) m with x_cam = R·x_lidar + t, size (w, h)."""

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]


@dataclass
class FuseResult:
    """Everything a fused session yields (the files of ``polarfuse fuse`` are views of it).

    stokes : (3, H, W) filtered S0, S1, S2 (DN); dop, aop_deg, edge : (H, W).
    cloud : the accumulated LiDAR cloud; projection : its points seen from the camera.
    glass, floor, blob, target : the pane, the floor, the target's image blob and its range.
    image_cloud : image-derived points (``source = image``) of the target.
    timings_s : wall time of each step.
    target_notes : why no target was found (each smoothing tried and its reason), else empty.
    outline : the camera's check of the pane's outline (which sides it saw through, moved).
    depth_model : which of :data:`DEPTH_MODELS` gave ``target`` and ``image_cloud``.
    targets_by_model : the target as each depth model ranges it (None where it could not).
    polar_depth : the paper-polar regression (None where too few points were around the pane).
    """

    stokes: np.ndarray
    dop: np.ndarray
    aop_deg: np.ndarray
    edge: np.ndarray
    cloud: Cloud
    projection: Projection
    glass: Glass
    floor: Floor | None
    blob: TargetBlob | None
    target: Target | None
    image_cloud: Cloud
    image_uv: np.ndarray
    corners_uv: np.ndarray
    timings_s: dict[str, float] = field(default_factory=dict)
    target_notes: list[str] = field(default_factory=list)
    outline: PaneOutline | None = None
    depth_model: str = GEOMETRY
    targets_by_model: dict[str, Target | None] = field(default_factory=dict)
    polar_depth: PolarDepth | None = None


def polarization_maps(images: dict[float, np.ndarray], *, sigma_px: float = 1.5
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Stokes (3, H, W) filtered, DoP, AoP in degrees, Stokes unfiltered) from exposures at
    0/45/90/135°. The target is segmented on the unfiltered planes: its hot pixels (the same
    in all four exposures, so in S0 only) are single pixels there, which a median removes,
    and a Gaussian would first spread into blobs of ten times the foot's contrast."""
    from fusion.polarization import dop_aop, filter_stokes, stokes

    S = stokes([images[a] for a in ANGLES_DEG], list(ANGLES_DEG))
    Sf = filter_stokes(S, method="gaussian", sigma_px=sigma_px)
    dop, aop = dop_aop(Sf, s0_floor=1e-6)
    return Sf, dop, aop, S


def fuse(images: dict[float, np.ndarray], dirs_lidar: np.ndarray, range_m: np.ndarray,
         intensity: np.ndarray, camera: Camera, *, progress: Progress | None = None,
         seed: int = 0, depth_model: str = GEOMETRY) -> FuseResult:
    """Fuse one session (module docstring). ``images`` keyed by 0, 45, 90, 135 (degrees),
    DN above black; ``range_m``/``intensity`` (K, S) per frame and slot; ``dirs_lidar`` (S, 3);
    ``depth_model`` one of :data:`DEPTH_MODELS`.

    Raises
    ------
    ValueError : inputs of the wrong shape (names which).
    FuseError : no pane in the cloud.
    """
    report = progress or (lambda _step, _f: None)
    if depth_model not in DEPTH_MODELS:
        raise ValueError(f"depth_model {depth_model!r}: expected one of {', '.join(DEPTH_MODELS)}")
    w, h = camera.size
    for a in ANGLES_DEG:
        if a not in images:
            raise ValueError(f"images: missing the {a:g}° exposure")
        if images[a].shape != (h, w):
            raise ValueError(f"images: the {a:g}° exposure is {images[a].shape[1]} × "
                             f"{images[a].shape[0]}, the calibration's image {w} × {h}")
    tim: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str, frac: float) -> None:
        nonlocal t0
        now = time.perf_counter()
        tim[name] = now - t0
        t0 = now
        report(name, frac)

    S, dop, aop, S_raw = polarization_maps(images)
    edge = edge_strength(S[0])
    lap("polarization", 0.2)
    k = np.asarray(range_m).shape[0] if np.asarray(range_m).ndim == 2 else 1
    cloud = accumulate(dirs_lidar, range_m, intensity, min_returns=max(1, k // 3))
    cloud = cloud.drop_invalid().range_gate(0.2, 40.0)
    lap("cloud", 0.4)
    glass = find_glass(cloud, dirs_lidar, seed=seed)
    if glass is None:
        raise FuseError("no pane in the LiDAR cloud (nothing to look behind)")
    # The camera sees through the pane: where its outline shows as a step in S0, the
    # camera's few mm per pixel place the sides better than the LiDAR's beam spacing.
    outline = refine_outline(glass.corners_lidar, glass.plane, S[0], cloud.xyz_m, K=camera.K,
                             dist=camera.dist, R=camera.R, t=camera.t)
    if any(outline.seen):
        glass = replace(glass, corners_lidar=outline.corners_lidar,
                        blind_slots=blind_zone(dirs_lidar, glass.plane, outline.corners_lidar))
    lap("glass", 0.55)
    clear = np.isin(cloud.slot, glass.pane_slots)
    splat = splat_for(glass.beam_spacing_rad, camera.K)
    proj = colour_points(cloud.xyz_m, K=camera.K, dist=camera.dist, R=camera.R, t=camera.t,
                         size=camera.size, maps={"s0": S[0], "dop": dop, "aop_deg": aop,
                                                 "edge": edge},
                         splat_px=splat, transparent=clear)
    lap("projection", 0.75)
    corners_uv, corners_z = project_points(glass.corners_lidar, camera.K, camera.dist,
                                           camera.R, camera.t)
    why: list[str] = []
    footprint = footprint_mask(corners_uv, camera.size)
    # What stands in front of the pane (a cabinet beside the door) is no part of the view
    # behind it.
    behind = less_nearer(footprint, proj.zbuffer_m, float(np.nanmin(corners_z)))
    blob = find_target(S_raw, behind, why=why)
    # The floor in front of the glass: points on the sensors' side of the pane's plane.
    front = cloud.xyz_m @ glass.plane[:3] + glass.plane[3] > 0.05
    floor = fit_floor(cloud.select(front), seed=seed)
    by_model: dict[str, Target | None] = dict.fromkeys(DEPTH_MODELS)
    if blob is not None and floor is not None:
        by_model[GEOMETRY] = range_target(blob, floor, glass.plane, K=camera.K,
                                          dist=camera.dist, R=camera.R, t=camera.t)
    uv = image_points(blob) if blob is not None else np.zeros((0, 2))
    origin, rays = camera_rays(uv, K=camera.K, dist=camera.dist, R=camera.R, t=camera.t)
    polar = fit_polar_depth(cloud.xyz_m, proj.uv_px, proj.visible, proj.dop, proj.aop_deg,
                            proj.s0, camera_origin=origin, footprint=footprint, exclude=clear)
    polar_pts = None
    if polar is not None and blob is not None:
        got = polar_target(polar, uv, origin, rays, dop=dop, aop_deg=aop, s0=S[0])
        if got is not None:
            by_model[PAPER_POLAR], polar_pts = got
    target = by_model[depth_model]
    if depth_model == PAPER_POLAR and target is not None and polar_pts is not None:
        image_cloud = Cloud.from_points(polar_pts.xyz_m, n_slots=cloud.n_slots,
                                        range_sigma_m=polar_pts.sigma_m, source=SOURCE_IMAGE)
        image_uv = polar_pts.uv_px
    else:  # the geometry's front face (nothing where the chosen model has no target)
        image_cloud, image_uv = _image_cloud(target if depth_model == GEOMETRY else None, uv,
                                             origin, rays, cloud.n_slots)
    lap("target", 1.0)
    return FuseResult(S, dop, aop, edge, cloud, proj, glass, floor, blob, target, image_cloud,
                      image_uv, corners_uv, tim, [] if blob is not None else why, outline,
                      depth_model, by_model, polar)


def _empty(n_slots: int) -> Cloud:
    return Cloud.from_points(np.zeros((0, 3)), n_slots=n_slots, source=SOURCE_IMAGE)


def _image_cloud(target: Target | None, uv: np.ndarray, origin: np.ndarray, d: np.ndarray,
                 n_slots: int) -> tuple[Cloud, np.ndarray]:
    """The target's pixels ``uv`` (M, 2), with camera rays ``d`` (M, 3) from ``origin``, put
    where its range says: on the front face standing on the contact line (σ = the range's σ),
    or for bounds on a face halfway through the interval (σ = the interval's half-width / √3,
    a uniform spread's σ). Returns the cloud and each point's pixel (M, 2)."""
    if target is None or uv.shape[0] == 0:
        return _empty(n_slots), np.zeros((0, 2))
    c = target.contact_lidar
    if target.case == BOUNDS:
        near, far = target.range_interval_m
        r_mid = 0.5 * (near + far)
        heading = np.array([c[0, 0], c[0, 1]]) / max(float(np.hypot(c[0, 0], c[0, 1])), 1e-9)
        n = np.array([-heading[0], -heading[1], 0.0])
        plane = np.append(n, r_mid)
        sigma = (far - near) / 2 / np.sqrt(3)
    else:
        along = c[-1] - c[0]
        n = np.cross(along, [0.0, 0.0, 1.0])
        n /= np.linalg.norm(n)
        if n @ c[0] > 0:
            n = -n
        plane = np.append(n, -n @ c[0])
        sigma = float(target.range_sigma_m or 0.0)
    pts = ray_plane(origin, d, plane)
    ok = np.all(np.isfinite(pts), axis=1)
    return Cloud.from_points(pts[ok], n_slots=n_slots, range_sigma_m=np.full(ok.sum(), sigma),
                             source=SOURCE_IMAGE), uv[ok]
