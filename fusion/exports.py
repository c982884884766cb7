"""A calibration in other tools' formats, as text or plain dicts (the file edge is the caller's).

Our calibration: x_cam = R·x_lidar + t (metres), pixels through K and OpenCV's five distortion
terms (k1, k2, p1, p2, k3), image ``size`` (width, height).

``kitti``
    KITTI's ``calib.txt``: ``P0``…``P3`` (3 × 4 rectified projections), ``R0_rect`` (3 × 3),
    ``Tr_velo_to_cam`` and ``Tr_imu_to_velo`` (3 × 4), row-major, one line each. A point is seen
    at ``P2 · R0_rect · Tr_velo_to_cam · [x, 1]``. Written: P0…P3 = [K | 0], R0_rect = I,
    Tr_velo_to_cam = [R | t], Tr_imu_to_velo = [I | 0] (no IMU). KITTI's images are rectified:
    the formula has no lens distortion, so it holds for undistorted pixels
    (:func:`fusion.camera.undistort_points`). :func:`kitti_to_calibration` reads one back, the
    camera's offset in P2's fourth column folded into t.
``ros``
    ROS ``camera_info`` YAML (camera_calibration_parsers' layout: ``image_width``,
    ``image_height``, ``camera_name``, ``camera_matrix``, ``distortion_model: plumb_bob``,
    ``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix``) and, in the
    same file, ``T_lidar_camera``: the camera's pose in the LiDAR frame (p_lidar = T·p_cam), as
    a 4 × 4 matrix and as ``xyz`` + quaternion ``xyzw`` (static_transform_publisher's order).
``koide3``
    koide3/direct_visual_lidar_calibration's ``calib.json``: ``camera`` {``camera_model``:
    "plumb_bob", ``intrinsics`` [fx, fy, cx, cy], ``distortion_coeffs`` [k1, k2, p1, p2, k3]},
    ``results`` {``T_lidar_camera``: [x, y, z, qx, qy, qz, qw]} (camera pose in the LiDAR
    frame, as that tool writes it) and ``meta``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

FORMATS = ("kitti", "ros", "koide3")


def _rows(a: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(a, dtype=np.float64).ravel())


def _parts(calib: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    k = np.asarray(calib.K, dtype=np.float64)
    r = np.asarray(calib.R, dtype=np.float64)
    t = np.asarray(calib.t, dtype=np.float64).ravel()
    d = np.zeros(5)
    dist = np.asarray(calib.dist, dtype=np.float64).ravel()
    d[: min(5, dist.size)] = dist[:5]
    return k, d, r, t


def kitti_calib_text(calib: Any) -> str:
    """KITTI ``calib.txt`` text of a calibration (anything with K, dist, R, t)."""
    k, _, r, t = _parts(calib)
    p = np.column_stack([k, np.zeros(3)])
    lines = [f"P{i}: {_rows(p)}" for i in range(4)]
    lines.append(f"R0_rect: {_rows(np.eye(3))}")
    lines.append(f"Tr_velo_to_cam: {_rows(np.column_stack([r, t]))}")
    lines.append(f"Tr_imu_to_velo: {_rows(np.column_stack([np.eye(3), np.zeros(3)]))}")
    return "\n".join(lines) + "\n"


_KITTI_SHAPES = {"P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4), "R0_rect": (3, 3),
                 "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4)}


def parse_kitti_calib(text: str, *, source: str = "calib.txt") -> dict[str, np.ndarray]:
    """The matrices of a KITTI ``calib.txt``; ``ValueError`` naming the line when malformed
    (P2, R0_rect and Tr_velo_to_cam are required)."""
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep:
            raise ValueError(f"{source}: line {lineno}: expected 'KEY: numbers'")
        try:
            values = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise ValueError(f"{source}: line {lineno}: not a number in {key}") from None
        shape = _KITTI_SHAPES.get(key)
        if shape is None:
            continue  # other keys (e.g. the raw-data sets') are not ours to check
        if values.size != shape[0] * shape[1]:
            raise ValueError(f"{source}: line {lineno}: {key} has {values.size} numbers, "
                             f"expected {shape[0] * shape[1]}")
        out[key] = values.reshape(shape)
    for key in ("P2", "R0_rect", "Tr_velo_to_cam"):
        if key not in out:
            raise ValueError(f"{source}: no {key} line")
    return out


def kitti_project(mats: dict[str, np.ndarray], xyz_velo_m: np.ndarray) -> np.ndarray:
    """KITTI's projection P2 · R0_rect · Tr_velo_to_cam · [x, 1] of points (N, 3): pixels
    (N, 2), NaN where the point is behind the camera (z ≤ 0)."""
    x = np.column_stack([np.asarray(xyz_velo_m, dtype=np.float64), np.ones(len(xyz_velo_m))])
    cam = mats["R0_rect"] @ (mats["Tr_velo_to_cam"] @ x.T)
    z = cam[2]
    img = mats["P2"] @ np.vstack([cam, np.ones(cam.shape[1])])
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (img[:2] / img[2]).T
    return np.where((z > 0)[:, None], uv, np.nan)


def kitti_to_calibration(mats: dict[str, np.ndarray], size: tuple[int, int]) -> dict[str, Any]:
    """A CALIB.json document ({K, dist, R, t, size}) of KITTI's camera 2 from its matrices:
    K = P2[:, :3], R = R0_rect · Tr[:, :3], t = R0_rect · Tr[:, 3] + K⁻¹ · P2[:, 3] (the
    rectified camera 2 sits beside camera 0, P2's fourth column)."""
    p2, r0, tr = mats["P2"], mats["R0_rect"], mats["Tr_velo_to_cam"]
    k = p2[:, :3] / p2[2, 2]
    r = r0 @ tr[:, :3]
    # Orthonormalise: KITTI's matrices carry 7 digits.
    u, _, vt = np.linalg.svd(r)
    r = u @ vt
    t = r0 @ tr[:, 3] + np.linalg.solve(k, p2[:, 3] / p2[2, 2])
    return {"K": k.tolist(), "dist": [0.0] * 5, "R": r.tolist(), "t": t.tolist(),
            "size": [int(size[0]), int(size[1])], "method": "given"}


def _quat_xyzw(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w ≥ 0, of a rotation matrix (Shepperd's method)."""
    m = r
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s,
                      (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.zeros(4)
        q[i] = 0.25 * s
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
        q[3] = (m[k, j] - m[j, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def t_lidar_camera(calib: Any) -> np.ndarray:
    """The camera's pose in the LiDAR frame, 4 × 4: p_lidar = T·p_cam = Rᵀ·(p_cam − t)."""
    _, _, r, t = _parts(calib)
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t
    return out


def _yaml_matrix(name: str, a: np.ndarray, indent: str = "") -> str:
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    data = ", ".join(f"{v:.12g}" for v in a.ravel())
    return (f"{indent}{name}:\n{indent}  rows: {a.shape[0]}\n{indent}  cols: {a.shape[1]}\n"
            f"{indent}  data: [{data}]\n")


def ros_yaml_text(calib: Any, *, camera_name: str = "polarfuse_camera",
                  lidar_frame: str = "lidar", camera_frame: str = "camera") -> str:
    """ROS ``camera_info`` YAML with ``T_lidar_camera`` (module docstring)."""
    k, d, _, _ = _parts(calib)
    size = getattr(calib, "size", None)
    if size is None:
        raise ValueError("size: a camera_info needs the image size (width, height)")
    tlc = t_lidar_camera(calib)
    q = _quat_xyzw(tlc[:3, :3])
    xyz = ", ".join(f"{v:.12g}" for v in tlc[:3, 3])
    xyzw = ", ".join(f"{v:.12g}" for v in q)
    return (f"image_width: {int(size[0])}\nimage_height: {int(size[1])}\n"
            f"camera_name: {camera_name}\n"
            + _yaml_matrix("camera_matrix", k)
            + "distortion_model: plumb_bob\n"
            + _yaml_matrix("distortion_coefficients", d[None])
            + _yaml_matrix("rectification_matrix", np.eye(3))
            + _yaml_matrix("projection_matrix", np.column_stack([k, np.zeros(3)]))
            + "T_lidar_camera:\n"
            + f"  parent_frame: {lidar_frame}\n  child_frame: {camera_frame}\n"
            + _yaml_matrix("matrix", tlc, indent="  ")
            + f"  xyz: [{xyz}]\n  xyzw: [{xyzw}]\n")


def koide3_doc(calib: Any) -> dict[str, Any]:
    """koide3/direct_visual_lidar_calibration's ``calib.json`` document (module docstring)."""
    k, d, _, _ = _parts(calib)
    tlc = t_lidar_camera(calib)
    pose = [*tlc[:3, 3].tolist(), *_quat_xyzw(tlc[:3, :3]).tolist()]
    return {
        "camera": {"camera_model": "plumb_bob",
                   "intrinsics": [float(k[0, 0]), float(k[1, 1]), float(k[0, 2]),
                                  float(k[1, 2])],
                   "distortion_coeffs": d.tolist()},
        "meta": {"source": "polarfuse calibrate", "method": str(getattr(calib, "method", ""))},
        "results": {"T_lidar_camera": pose},
    }


def export_text(calib: Any, fmt: str) -> str:
    """The export of ``calib`` in ``fmt`` (one of :data:`FORMATS`) as text."""
    import json

    if fmt == "kitti":
        return kitti_calib_text(calib)
    if fmt == "ros":
        return ros_yaml_text(calib)
    if fmt == "koide3":
        return json.dumps(koide3_doc(calib), indent=2) + "\n"
    raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
