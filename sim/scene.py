"""Scenes of the simulated bench: geometry, materials, the pane, sensor poses and the light level.

A scene is plain data. It is written in JSON (``load_scene(path)``) or comes from one of the
built-in factories (``make_scene(name, seed=...)``: ``glass-cart``, ``open-room``,
``calib-board``); both go through :func:`scene_from_dict`, so a file and a built-in are checked by
the same code. A factory returns ``(scene, truth)``: the stimulus, and the ground-truth scalars
that ``truth.json`` carries (glass corners and normal, targets), computed from the same numbers.

Frames and units. Everything is in the LiDAR frame (``../shared/specs/ml30s.md`` §3.2: X right,
Y boresight, Z up), metres; the LiDAR sits at the origin. The camera pose is given as its position
in the LiDAR frame and a small rotation on top of the axis change LiDAR → camera (OpenCV: x right,
y down, z forward), so ``x_cam = R · x_lidar + t`` with ``t = −R · position``.

Objects are boxes (rotated by ``rotation_deg`` = [rx, ry, rz], applied as Rz·Ry·Rx about their
centre). A box may carry a checkerboard (``checker_m`` squares on its −Y face, alternating its
material with ``checker_dark``). Panes are rectangles with a yaw about Z; their normal points
toward the sensors.

Material reflectances are the defaults of ``../shared/specs/physics.md`` §2.7, per camera band
(VIS 380–700, NIR1 700–850, NIR2 850–1100 nm) and at the LiDAR's 905 nm.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

BANDS = ("vis", "nir1", "nir2")


@dataclass(frozen=True)
class Material:
    """Reflectances of one surface (Lambertian-equivalent albedo, 0–1) and its refractive index.

    rho : per camera band (VIS, NIR1, NIR2).
    rho_905 : at the LiDAR wavelength.
    n : refractive index for the Fresnel terms of its polarization (§2.5).
    texture_sigma_ln : lognormal σ of the patch-to-patch variation of ``rho_905`` (§4.5).
    retro : a retro-reflector (LiDAR returns saturate).
    """

    rho: tuple[float, float, float]
    rho_905: float
    n: float = 1.5
    texture_sigma_ln: float = 0.5
    retro: bool = False


DEFAULT_MATERIALS: dict[str, Material] = {
    "white_paint": Material((0.80, 0.80, 0.80), 0.80),
    "grey_floor": Material((0.30, 0.35, 0.35), 0.30),
    "cart_paint": Material((0.15, 0.40, 0.40), 0.40, n=1.55),
    "black_plastic": Material((0.04, 0.05, 0.05), 0.05),
    "wood": Material((0.35, 0.55, 0.55), 0.55),
    "board_white": Material((0.85, 0.85, 0.85), 0.85, texture_sigma_ln=0.1),
    "board_black": Material((0.05, 0.10, 0.10), 0.10, texture_sigma_ln=0.1),
}


@dataclass(frozen=True)
class Box:
    """An oriented box. ``R_lidar_from_box`` maps box-local axes into the LiDAR frame."""

    name: str
    center_m: np.ndarray
    size_m: np.ndarray
    material: str
    R_lidar_from_box: np.ndarray = field(default_factory=lambda: np.eye(3))
    target: bool = False
    checker_m: float = 0.0
    checker_dark: str = ""


@dataclass(frozen=True)
class Pane:
    """A glass pane (physics.md §3.4 defaults: the ``lidar_opaque`` IR-absorbing pane).

    center_m, width_m, height_m : the rectangle; yaw_deg turns its normal about +Z.
    t_cam : pane transmittance per camera band at normal incidence (slab, both faces).
    t_905 : one-way transmittance at 905 nm.
    rho_d_905 : the pane's diffuse backscatter (equivalent Lambertian reflectance) at 905 nm.
    specular_half_angle_deg : within this of the normal the LiDAR echo is specular and saturates.
    """

    name: str
    center_m: np.ndarray
    width_m: float
    height_m: float
    yaw_deg: float = 0.0
    thickness_mm: float = 6.0
    n_vis: float = 1.52
    n_905: float = 1.51
    t_cam: tuple[float, float, float] = (0.89, 0.10, 0.03)
    t_905: float = 0.03
    rho_d_905: float = 0.01
    specular_half_angle_deg: float = 1.5

    @property
    def normal(self) -> np.ndarray:
        """Unit normal, LiDAR frame, pointing toward the sensors (−Y at yaw 0)."""
        a = math.radians(self.yaw_deg)
        return np.array([math.sin(a), -math.cos(a), 0.0])

    @property
    def corners(self) -> np.ndarray:
        """(4, 3) metres: counter-clockwise as seen from the sensors (bottom-left first)."""
        a = math.radians(self.yaw_deg)
        right = np.array([math.cos(a), math.sin(a), 0.0]) * (self.width_m / 2)
        up = np.array([0.0, 0.0, self.height_m / 2])
        c = np.asarray(self.center_m, float)
        return np.array([c - right - up, c + right - up, c + right + up, c - right + up])


@dataclass(frozen=True)
class Scene:
    """One bench scene: what the sensors look at and how it is lit.

    lux : illuminance on every surface (uniform, unpolarized hemispherical ambient, both sides
        of the pane equal), lx, 3200 K halogen spectrum (physics.md §2.6).
    camera_position_m : camera centre in the LiDAR frame.
    R_cam_from_lidar, t_cam_from_lidar_m : x_cam = R · x_lidar + t.
    board_poses : calibration-board poses, each (R_lidar_from_board, centre_m); the board box
        named ``board`` is placed at ``board_poses[pose_index]``.
    """

    name: str
    boxes: tuple[Box, ...]
    panes: tuple[Pane, ...]
    materials: dict[str, Material]
    lux: float
    R_cam_from_lidar: np.ndarray
    t_cam_from_lidar_m: np.ndarray
    board_poses: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    pose_index: int = 0
    source: dict[str, Any] = field(default_factory=dict)

    def with_lux(self, lux: float) -> Scene:
        if not (lux > 0 and math.isfinite(lux)):
            raise ValueError(f"--lux: must be a positive number of lux, got {lux}")
        return _replace(self, lux=float(lux))

    def with_pose(self, index: int) -> Scene:
        """The scene with the calibration board at pose ``index``."""
        if not self.board_poses:
            raise ValueError(f"--pose: scene {self.name!r} has no board poses")
        if not 0 <= index < len(self.board_poses):
            raise ValueError(f"--pose: {index} out of range 0..{len(self.board_poses) - 1}")
        R, c = self.board_poses[index]
        boxes = tuple(
            Box(b.name, c, b.size_m, b.material, R, b.target, b.checker_m, b.checker_dark)
            if b.name == "board"
            else b
            for b in self.boxes
        )
        return _replace(self, boxes=boxes, pose_index=index)


def _replace(scene: Scene, **changes: Any) -> Scene:
    import dataclasses

    return dataclasses.replace(scene, **changes)


def rotation_deg(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rz·Ry·Rx for angles in degrees (right-hand, about the fixed axes x, then y, then z)."""
    x, y, z = (math.radians(v) for v in (rx, ry, rz))
    Rx = np.array([[1, 0, 0], [0, math.cos(x), -math.sin(x)], [0, math.sin(x), math.cos(x)]])
    Ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    Rz = np.array([[math.cos(z), -math.sin(z), 0], [math.sin(z), math.cos(z), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


# The axis change LiDAR (X right, Y forward, Z up) → camera (x right, y down, z forward).
R_CAM_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


# -- file format ------------------------------------------------------------------------------
def _vec(d: dict[str, Any], key: str, where: str, n: int = 3) -> np.ndarray:
    if key not in d:
        raise ValueError(f"{where}: missing {key!r}")
    try:
        v = np.asarray(d[key], dtype=float)
    except (TypeError, ValueError):
        v = np.full(0, np.nan)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: {key!r} must be {n} finite numbers, got {d[key]!r}")
    return v


def _num(d: dict[str, Any], key: str, where: str, default: float | None = None) -> float:
    if key not in d:
        if default is None:
            raise ValueError(f"{where}: missing {key!r}")
        return default
    v = d[key]
    if not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{where}: {key!r} must be a number, got {v!r}")
    return float(v)


def _positive(d: dict[str, Any], key: str, where: str, default: float | None = None) -> float:
    v = _num(d, key, where, default)
    if not v > 0:
        raise ValueError(f"{where}: {key!r} must be positive, got {v}")
    return v


def _fraction(d: dict[str, Any], key: str, where: str, default: float | None) -> float:
    v = _num(d, key, where, default)
    if not 0 <= v <= 1:
        raise ValueError(f"{where}: {key!r} must be in 0..1, got {v}")
    return v


def _non_negative(d: dict[str, Any], key: str, where: str) -> float:
    v = _num(d, key, where, 0.0)
    if v < 0:
        raise ValueError(f"{where}: {key!r} must not be negative, got {v}")
    return v


def _objects(d: dict[str, Any], key: str, where: str) -> list[dict[str, Any]]:
    """``d[key]``: a list of JSON objects (empty when absent)."""
    items = d.get(key, [])
    if not isinstance(items, list) or not all(isinstance(i, dict) for i in items):
        raise ValueError(f"{where}: {key!r} must be a list of objects")
    return items


def _materials(d: dict[str, Any], where: str) -> dict[str, Material]:
    """The default materials plus the scene's own (``materials``), checked."""
    materials = dict(DEFAULT_MATERIALS)
    given = d.get("materials", {})
    if not isinstance(given, dict) or not all(isinstance(m, dict) for m in given.values()):
        raise ValueError(f"{where}: 'materials' must be an object of objects")
    for name, m in given.items():
        w = f"{where}: materials.{name}"
        rho = _vec(m, "rho", w) if "rho" in m else np.full(0, np.nan)
        if rho.shape != (3,) or not np.all((rho >= 0) & (rho <= 1)):
            raise ValueError(f"{w}: 'rho' must be 3 reflectances in 0..1 (VIS, NIR1, NIR2)")
        materials[name] = Material(
            (float(rho[0]), float(rho[1]), float(rho[2])),
            _fraction(m, "rho_905", w, None),
            n=_positive(m, "n", w, 1.5),
            texture_sigma_ln=_non_negative(m, "texture_sigma_ln", w) if "texture_sigma_ln" in m
            else 0.5,
            retro=bool(m.get("retro", False)),
        )
    return materials


def _boxes(d: dict[str, Any], where: str, materials: dict[str, Material]) -> list[Box]:
    """The scene's ``boxes``, checked against ``materials``."""
    boxes = []
    for i, b in enumerate(_objects(d, "boxes", where)):
        w = f"{where}: boxes[{i}]"
        mat = b.get("material")
        if mat not in materials:
            raise ValueError(f"{w}: unknown material {mat!r}; known: {sorted(materials)}")
        dark = b.get("checker_dark", "")
        if dark and dark not in materials:
            raise ValueError(f"{w}: unknown checker_dark material {dark!r}")
        size = _vec(b, "size_m", w)
        if np.any(size <= 0):
            raise ValueError(f"{w}: 'size_m' must be positive")
        rot = _vec(b, "rotation_deg", w) if "rotation_deg" in b else np.zeros(3)
        boxes.append(
            Box(
                str(b.get("name", f"box{i}")),
                _vec(b, "center_m", w),
                size,
                mat,
                rotation_deg(*rot),
                bool(b.get("target", False)),
                _non_negative(b, "checker_m", w),
                dark,
            )
        )
    return boxes


def _panes(d: dict[str, Any], where: str) -> list[Pane]:
    """The scene's ``panes``, checked."""
    panes = []
    for i, p in enumerate(_objects(d, "panes", where)):
        w = f"{where}: panes[{i}]"
        kw: dict[str, Any] = {}
        for key in ("thickness_mm", "n_vis", "n_905", "specular_half_angle_deg"):
            if key in p:
                kw[key] = _positive(p, key, w)
        for key in ("t_905", "rho_d_905"):
            if key in p:
                kw[key] = _fraction(p, key, w, 0.0)
        if "yaw_deg" in p:
            kw["yaw_deg"] = _num(p, "yaw_deg", w)
        if "t_cam" in p:
            t_cam = _vec(p, "t_cam", w)
            # The internal transmittance is solved for a slab that transmits something.
            if not np.all((t_cam > 0) & (t_cam <= 1)):
                raise ValueError(f"{w}: 't_cam' must be 3 numbers in (0, 1], got {p['t_cam']!r}")
            kw["t_cam"] = tuple(float(v) for v in t_cam)
        # A negative width or height would flip the corners' order and the normal's sense.
        panes.append(
            Pane(str(p.get("name", f"pane{i}")), _vec(p, "center_m", w),
                 _positive(p, "width_m", w), _positive(p, "height_m", w), **kw)
        )
    return panes


def scene_from_dict(d: dict[str, Any], *, where: str = "scene") -> Scene:
    """Build and check a :class:`Scene` from its JSON form; errors name ``where`` and the field."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: a scene is a JSON object")
    materials = _materials(d, where)
    boxes = _boxes(d, where, materials)
    panes = _panes(d, where)
    lux = _num(d, "lux", where, 1e-3)
    if lux <= 0:
        raise ValueError(f"{where}: 'lux' must be positive, got {lux}")
    cam = d.get("camera", {})
    if not isinstance(cam, dict):
        raise ValueError(f"{where}: 'camera' must be an object")
    pos = _vec(cam, "position_m", f"{where}: camera") if "position_m" in cam else np.zeros(3)
    rot = _vec(cam, "rotation_deg", f"{where}: camera") if "rotation_deg" in cam else np.zeros(3)
    R = rotation_deg(*rot) @ R_CAM_AXES
    poses = []
    for i, bp in enumerate(_objects(d, "board_poses", where)):
        w = f"{where}: board_poses[{i}]"
        poses.append((rotation_deg(*_vec(bp, "rotation_deg", w)), _vec(bp, "center_m", w)))
    if not boxes:  # nothing for a ray to meet: every later stage would index an empty scene
        raise ValueError(f"{where}: 'boxes' is missing or empty; a scene needs at least one box")
    if poses and not any(b.name == "board" for b in boxes):
        raise ValueError(f"{where}: board_poses given but no box named 'board'")
    scene = Scene(
        name=str(d.get("name", "scene")),
        boxes=tuple(boxes),
        panes=tuple(panes),
        materials=materials,
        lux=lux,
        R_cam_from_lidar=R,
        t_cam_from_lidar_m=-R @ pos,
        board_poses=tuple(poses),
        source=copy.deepcopy(d),
    )
    return scene.with_pose(0) if poses else scene


def load_scene(path: str | os.PathLike[str]) -> Scene:
    """Read a scene from a JSON file (the format of :func:`scene_from_dict`)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: line {exc.lineno}: not JSON ({exc.msg})") from exc
    return scene_from_dict(d, where=str(p))


# -- built-in scenes ---------------------------------------------------------------------------
_ROOM_X, _ROOM_Y0, _ROOM_Y1, _FLOOR_Z, _CEIL_Z = 3.0, -1.0, 8.0, -1.2, 1.6
_WALL_Y = 3.5  # sensor-side face of the wall holding the pane
_WIN = (-0.6, 0.6, -0.7, 0.3)  # window opening x0, x1, z0, z1 (1.2 m × 1.0 m)
_DOOR = (-0.6, 0.6, _FLOOR_Z, 0.8)  # a glass door: 1.2 m × 2.0 m, from the floor


def _room(*, window: bool, opening: tuple[float, float, float, float] = _WIN
          ) -> list[dict[str, Any]]:
    """Floor, ceiling, walls; the front wall at 3.5 m with an opening (x0, x1, z0, z1), metres."""
    cy, ly = (_ROOM_Y0 + _ROOM_Y1) / 2, _ROOM_Y1 - _ROOM_Y0
    h, cz = _CEIL_Z - _FLOOR_Z, (_CEIL_Z + _FLOOR_Z) / 2
    t = 0.1
    boxes: list[dict[str, Any]] = [
        {"name": "floor", "center_m": [0, cy, _FLOOR_Z - t / 2], "size_m": [2 * _ROOM_X, ly, t],
         "material": "grey_floor"},
        {"name": "ceiling", "center_m": [0, cy, _CEIL_Z + t / 2], "size_m": [2 * _ROOM_X, ly, t],
         "material": "white_paint"},
        {"name": "wall_left", "center_m": [-_ROOM_X - t / 2, cy, cz], "size_m": [t, ly, h],
         "material": "white_paint"},
        {"name": "wall_right", "center_m": [_ROOM_X + t / 2, cy, cz], "size_m": [t, ly, h],
         "material": "white_paint"},
        {"name": "wall_back", "center_m": [0, _ROOM_Y0 - t / 2, cz], "size_m": [2 * _ROOM_X, t, h],
         "material": "white_paint"},
        {"name": "wall_far", "center_m": [0, _ROOM_Y1 + t / 2, cz], "size_m": [2 * _ROOM_X, t, h],
         "material": "white_paint"},
    ]
    x0, x1, z0, z1 = opening
    wy = _WALL_Y + t / 2
    if not window:
        return [*boxes, {"name": "wall_front", "center_m": [0, wy, cz],
                         "size_m": [2 * _ROOM_X, t, h], "material": "white_paint"}]
    pieces = {
        "wall_front_left": ((-_ROOM_X + x0) / 2, -_ROOM_X, x0, cz, h),
        "wall_front_right": ((_ROOM_X + x1) / 2, x1, _ROOM_X, cz, h),
        "wall_front_below": ((x0 + x1) / 2, x0, x1, (_FLOOR_Z + z0) / 2, z0 - _FLOOR_Z),
        "wall_front_above": ((x0 + x1) / 2, x0, x1, (z1 + _CEIL_Z) / 2, _CEIL_Z - z1),
    }
    for name, (cx, xa, xb, pz, ph) in pieces.items():
        if ph <= 0:  # an opening down to the floor (a door) has no wall below it
            continue
        boxes.append({"name": name, "center_m": [cx, wy, pz], "size_m": [xb - xa, t, ph],
                      "material": "white_paint"})
    return boxes


def _camera(rng: np.random.Generator) -> dict[str, Any]:
    # A camera bolted 12 cm above the LiDAR, aimed by hand: a degree or so off in each axis.
    return {"position_m": [0.03, 0.05, 0.12],
            "rotation_deg": [float(v) for v in rng.normal(0.0, 0.8, 3)]}


def _room_scene(name: str, *, seed: int, glass: bool, yaw_deg: float = 0.0,
                door: bool = False) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    cart_x = float(rng.uniform(-0.1, 0.1))
    cart_y = float(rng.uniform(4.9, 5.2))  # 1.4–1.7 m behind the pane
    opening = _DOOR if door else _WIN
    boxes = _room(window=True, opening=opening)
    boxes += [
        # The cart behind the window: its lower half hides behind the wall below the opening
        # (behind a door, its floor contact is in the camera's view).
        {"name": "cart", "center_m": [cart_x, cart_y, -0.7], "size_m": [0.7, 0.5, 1.0],
         "material": "cart_paint", "target": True},
        # Things in front of the glass.
        {"name": "desk", "center_m": [-1.4, 2.0, -0.8], "size_m": [0.8, 0.6, 0.8],
         "material": "wood"},
        {"name": "bin", "center_m": [1.3, 2.4, -0.95], "size_m": [0.4, 0.4, 0.5],
         "material": "black_plastic"},
        # The desk and the bin stand outside the camera's ±22° view; this one stands inside
        # it, right of the window (its inner edge clear of the sight lines through the pane),
        # so both sensors see something in front of the glass.
        {"name": "cabinet", "center_m": [0.85, 2.8, -0.6], "size_m": [0.4, 0.4, 1.2],
         "material": "wood"},
    ]
    panes = []
    if glass:
        x0, x1, z0, z1 = opening
        if yaw_deg:
            # A yawed pane cannot sit inside a 10 cm wall: it stands behind the wall, wider
            # and taller than the opening, its near end reaching into the wall, so the sensors
            # see it only through the opening (its visible part is the opening's outline).
            panes.append({"name": "pane", "center_m": [(x0 + x1) / 2, 4.12, -0.275],
                          "width_m": 2.1, "height_m": 1.45, "yaw_deg": yaw_deg})
        else:
            panes.append({"name": "pane",
                          "center_m": [(x0 + x1) / 2, _WALL_Y + 0.05, (z0 + z1) / 2],
                          "width_m": x1 - x0, "height_m": z1 - z0})
    camera = _camera(rng)
    if door:
        # Aimed 6° down, so the floor behind the door (the cart's contact) is in view.
        camera["rotation_deg"][0] += 6.0
    return {"name": name, "lux": 1e-3, "boxes": boxes, "panes": panes, "camera": camera,
            "seed": seed}


def _calib_scene(*, seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    d = _room_scene("calib-board", seed=seed, glass=True)
    # 10 × 7 squares of 8 cm on a 0.8 × 0.56 m board, 1.6–2.8 m away, in front of the glass,
    # kept inside the camera's view (the LiDAR's is far wider).
    d["boxes"].append({"name": "board", "center_m": [0, 2, 0], "size_m": [0.8, 0.02, 0.56],
                       "material": "board_white", "checker_m": 0.08, "checker_dark": "board_black",
                       "target": True})
    poses = []
    for _ in range(12):
        y = float(rng.uniform(1.6, 2.8))
        poses.append({
            "center_m": [float(rng.uniform(-0.12, 0.12)) * y, y,
                         0.12 + float(rng.uniform(-0.06, 0.06)) * y],
            "rotation_deg": [float(rng.uniform(-20, 20)), float(rng.uniform(-10, 10)),
                             float(rng.uniform(-25, 25))],
        })
    d["board_poses"] = poses
    d["lux"] = 1e-2
    return d


SCENE_NAMES = ("glass-cart", "glass-cart-oblique", "glass-door", "open-room", "calib-board")


def scene_dict(name: str, *, seed: int = 0) -> dict[str, Any]:
    """The JSON form of a built-in scene (what ``load_scene`` would read)."""
    if name == "glass-cart":
        return _room_scene(name, seed=seed, glass=True)
    if name == "glass-cart-oblique":  # physics.md §2.4: the pane yawed 35°, polarizing
        return _room_scene(name, seed=seed, glass=True, yaw_deg=35.0)
    if name == "glass-door":  # the pane reaches the floor: the cart's contact is in view
        return _room_scene(name, seed=seed, glass=True, door=True)
    if name == "open-room":
        return _room_scene(name, seed=seed, glass=False)
    if name == "calib-board":
        return _calib_scene(seed=seed)
    raise ValueError(f"--scene: unknown scene {name!r}; built-ins: {', '.join(SCENE_NAMES)}")


def make_scene(name: str, *, seed: int = 0) -> tuple[Scene, dict[str, Any]]:
    """A built-in scene (or a JSON file, when ``name`` ends in ``.json``) and its truth.

    Returns
    -------
    scene : the stimulus.
    truth : ``glass`` (corners_lidar (4, 3) m counter-clockwise as seen from the sensors,
        normal_lidar toward them; None without glass), ``targets`` (name, center_lidar m,
        size_m [w, h, d] m axis-aligned in the LiDAR frame: w along X, h along Z, d along Y;
        range_m), ``extrinsics`` (R, t).
    """
    scene = load_scene(name) if name.endswith(".json") else scene_from_dict(
        scene_dict(name, seed=seed), where=f"scene {name}")
    return scene, scene_truth(scene)


def scene_truth(scene: Scene) -> dict[str, Any]:
    """Ground-truth scalars of a scene (see :func:`make_scene`)."""
    from sim.raycast import Tracer  # raycast builds on this module's types

    tracer = Tracer(scene)
    glass = None
    if scene.panes:
        p = scene.panes[0]
        glass = {"name": p.name, "corners_lidar": p.corners.tolist(),
                 "normal_lidar": p.normal.tolist(), "type": "lidar_opaque",
                 "thickness_mm": p.thickness_mm, "t_905": p.t_905, "t_cam": list(p.t_cam),
                 "visible_corners_lidar": visible_corners(tracer, p).tolist()}
    targets = []
    for b in scene.boxes:
        if not b.target:
            continue
        # Axis-aligned extent of the (possibly rotated) box in the LiDAR frame, given as
        # [w, h, d]: width along X (right), height along Z (up), depth along Y (boresight).
        dx, dy, dz = np.abs(b.R_lidar_from_box) @ np.asarray(b.size_m)
        targets.append({"name": b.name, "center_lidar": np.asarray(b.center_m).tolist(),
                        "size_m": [float(dx), float(dz), float(dy)],
                        "range_m": float(np.linalg.norm(b.center_m)),
                        "footprint_range_m": footprint_range_m(b),
                        **_sight_interval(scene, tracer, b)})
    truth: dict[str, Any] = {
        "scene": scene.name, "lux": scene.lux, "glass": glass, "targets": targets,
        "extrinsics": {"R": scene.R_cam_from_lidar.tolist(),
                       "t": scene.t_cam_from_lidar_m.tolist(),
                       "convention": "x_cam = R x_lidar + t; LiDAR X right Y forward Z up; "
                                     "camera x right y down z forward"},
    }
    if scene.board_poses:
        board = next(b for b in scene.boxes if b.name == "board")
        truth["board"] = {
            "size_m": np.asarray(board.size_m).tolist(), "square_m": board.checker_m,
            "pose_index": scene.pose_index,
            "poses": [{"R_lidar_from_board": R.tolist(), "center_lidar": c.tolist()}
                      for R, c in scene.board_poses],
        }
    return truth


def visible_corners(tracer: Any, pane: Pane, *, step_m: float = 0.003) -> np.ndarray:
    """The 4 corners of the part of ``pane`` the LiDAR (at the origin) sees, (4, 3) metres.

    The pane is sampled on a ``step_m`` grid in its own coordinates (s along its width, z up),
    every sample cast from the origin; the seen samples' extremes along the four diagonals
    are the corners (bottom-left, bottom-right, top-right, top-left as seen from the sensors,
    like :attr:`Pane.corners`). Exact to the grid for a pane seen through a rectangular opening
    (a quadrilateral whose edges slope less than 45° in pane coordinates).
    """
    a = math.radians(pane.yaw_deg)
    right = np.array([math.cos(a), math.sin(a), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    s = np.arange(-pane.width_m / 2, pane.width_m / 2 + step_m / 2, step_m)
    z = np.arange(-pane.height_m / 2, pane.height_m / 2 + step_m / 2, step_m)
    S, Z = (g.ravel() for g in np.meshgrid(s, z))
    pts = np.asarray(pane.center_m, float) + S[:, None] * right + Z[:, None] * up
    dist = np.linalg.norm(pts, axis=1)
    hits = tracer.cast(np.zeros(3), pts / dist[:, None])
    idx = tracer.names.index(pane.name)
    seen = (hits.obj == idx) & (np.abs(hits.t_m - dist) < 2 * step_m)
    if not seen.any():
        return np.full((4, 3), np.nan)
    S, Z, pts = S[seen], Z[seen], pts[seen]
    picks = [np.argmin(S + Z), np.argmax(S - Z), np.argmax(S + Z), np.argmin(S - Z)]
    return pts[picks]


def footprint_range_m(box: Box) -> float:
    """Horizontal (X–Y) distance from the LiDAR origin to the nearest point of the box's ground
    footprint (its outline projected on the floor), metres; 0 if the origin is above it."""
    half = np.asarray(box.size_m, float) / 2
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    xy = (corners @ box.R_lidar_from_box.T + box.center_m)[:, :2]
    from scipy.spatial import ConvexHull

    hull = xy[ConvexHull(xy).vertices]
    edges = np.roll(hull, -1, axis=0) - hull
    # Inside test: the origin on the same side of every edge (hull is counter-clockwise).
    cross = edges[:, 0] * (0 - hull[:, 1]) - edges[:, 1] * (0 - hull[:, 0])
    if np.all(cross >= 0):
        return 0.0
    t = np.clip(np.einsum("ij,ij->i", -hull, edges) / np.einsum("ij,ij->i", edges, edges), 0, 1)
    return float(np.min(np.linalg.norm(hull + t[:, None] * edges, axis=1)))


def _sight_interval(scene: Scene, tracer: Any, box: Box) -> dict[str, Any]:
    """Where the camera's lowest line of sight to the target leaves it on the floor.

    The camera ray through the lowest point of the target it sees (through glass) crosses the
    pane, then meets the floor: the target's footprint lies between the two. Returns
    ``lowest_visible_lidar`` (the point, m), ``range_interval_geometric_m`` [near, far]
    (horizontal distances from the LiDAR origin of the pane crossing — the camera's own
    position when no pane is on the ray — and of the floor point, m) and ``contact_visible``
    (the camera sees the target down to its floor contact, within 2 cm).
    """
    half = np.asarray(box.size_m, float) / 2
    g = np.linspace(-1, 1, 41)
    faces = []
    for ax in range(3):
        o1, o2 = [k for k in range(3) if k != ax]
        A, B = np.meshgrid(g, g)
        for sign in (-1, 1):
            f = np.zeros((A.size, 3))
            f[:, ax], f[:, o1], f[:, o2] = sign, A.ravel(), B.ravel()
            faces.append(f)
    local = np.concatenate(faces) * half * 0.999
    pts = local @ box.R_lidar_from_box.T + box.center_m
    origin = -scene.R_cam_from_lidar.T @ scene.t_cam_from_lidar_m
    seen = tracer.visible_from(origin, pts, tol_m=0.005) & _in_image(scene, pts)
    floor_z = _floor_z(scene)
    out: dict[str, Any] = {"lowest_visible_lidar": None, "range_interval_geometric_m": None,
                           "contact_visible": False}
    if not seen.any() or floor_z is None:
        return out
    cam = (pts[seen] - origin) @ scene.R_cam_from_lidar.T
    k = int(np.argmax(cam[:, 1] / cam[:, 2]))  # the lowest in the image: largest y/z
    low = pts[seen][k]
    d = (low - origin) / np.linalg.norm(low - origin)
    if d[2] >= 0:
        return out
    far = origin + d * (floor_z - origin[2]) / d[2]
    near = origin
    if scene.panes:
        p = scene.panes[0]
        denom = d @ p.normal
        if abs(denom) > 1e-9:
            tp = ((np.asarray(p.center_m) - origin) @ p.normal) / denom
            if 0 < tp < np.linalg.norm(low - origin):
                near = origin + d * tp
    out["lowest_visible_lidar"] = low.tolist()
    out["range_interval_geometric_m"] = [float(np.hypot(*near[:2])), float(np.hypot(*far[:2]))]
    out["contact_visible"] = bool(low[2] - floor_z < 0.02)
    return out


def _in_image(scene: Scene, pts: np.ndarray, *, margin_px: float = 2.0) -> np.ndarray:
    """Which of ``pts`` (N, 3, LiDAR frame) fall inside the default camera's image."""
    import cv2

    from sim.camera import CameraParams  # the camera model builds on this module

    cp = CameraParams()
    cam = pts @ scene.R_cam_from_lidar.T + scene.t_cam_from_lidar_m
    front = cam[:, 2] > 0.05
    uv, _ = cv2.projectPoints(np.where(front[:, None], cam, 1.0), np.zeros(3), np.zeros(3),
                              cp.camera_matrix, np.asarray(cp.dist))
    uv = uv.reshape(-1, 2)
    return (front & (uv[:, 0] >= margin_px) & (uv[:, 0] < cp.width - margin_px)
            & (uv[:, 1] >= margin_px) & (uv[:, 1] < cp.height - margin_px))


def _floor_z(scene: Scene) -> float | None:
    """Height of the floor's top face (the box named ``floor``), metres; None without one."""
    for b in scene.boxes:
        if b.name == "floor":
            return float(b.center_m[2] + b.size_m[2] / 2)
    return None
