"""The realism table of ``sim/REALISM.md``: the same measurement code on real data and on the sim.

Run ``.venv/bin/python -m tests.sim.realism`` to print every figure (about a minute). The checks
follow ``../shared/specs/physics.md`` §6; ``tests/sim/test_realism.py`` asserts the ones whose
tolerance the sim meets.
"""

from __future__ import annotations

import itertools
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from drivers.types import LidarFrame


# -- LiDAR (physics.md §6.3) ---------------------------------------------------------------------
def lidar_stats(frames: list[LidarFrame]) -> dict[str, float]:
    """Frame-to-frame statistics of a static scene, per slot (no registration needed)."""
    D = np.stack([f.distance for f in frames]).astype(np.float64)
    V = np.stack([f.valid for f in frames])
    I = np.stack([f.reflectivity for f in frames])
    stable = V.all(axis=0)
    sig = D[:, stable].std(axis=0, ddof=1)
    rng_m = D[:, stable].mean(axis=0)
    out: dict[str, float] = {"frames": len(frames), "valid_share": float(V.mean())}
    for lo, hi in ((1.5, 5.0), (5.0, 10.0), (10.0, 16.0), (20.0, 30.0)):
        m = (rng_m >= lo) & (rng_m < hi)
        med = float(np.median(sig[m]) * 100) if m.sum() > 50 else math.nan
        out[f"sigma_cm_{lo:g}_{hi:g}m"] = med
    both = V[1:] & V[:-1]
    dr = (D[1:] - D[:-1])[both]
    small = np.abs(dr) < 0.2
    out["rms_dr_cm"] = float(np.sqrt(np.mean(dr[small] ** 2)) * 100)
    near = ((D[1:] + D[:-1]) / 2)[both]
    band = small & (near >= 1.5) & (near < 5.0)
    out["rms_dr_cm_1.5_5m"] = float(np.sqrt(np.mean(dr[band] ** 2)) * 100)
    out["jump_share_pct_1.5_5m"] = float(np.mean(np.abs(dr[(near >= 1.5) & (near < 5.0)]) > 0.1)
                                         * 100)
    out["jump_share_pct"] = float(np.mean(np.abs(dr) > 0.1) * 100)
    seen = V.any(axis=0)
    out["toggle_pct"] = float(np.mean(V[1:, seen] != V[:-1, seen]) * 100)
    out["stable_I0_pct"] = float(np.mean((I[:, stable] == 0).all(axis=0)) * 100)
    # Normalised residual tails, against each slot's own 10-frame median and the robust σ.
    res = D[:, stable] - np.median(D[:, stable], axis=0)
    mad = np.median(np.abs(np.diff(D[:, stable], axis=0))) / math.sqrt(2) / 0.6745
    z = np.abs(res) / mad
    out["tail3_pct"] = float(np.mean(z > 3) * 100)
    out["tail4_pct"] = float(np.mean(z > 4) * 100)
    return out


def real_lidar_frames(shared: Path) -> list[LidarFrame]:
    from drivers.ml30s import open_source

    d = shared / "ml30s"
    with open_source(d / "ML30S_A1_Default.pcap", cal=d / "ML30S_A1_Default.cal") as src:
        return list(src)


def sim_lidar_frames(shared: Path, *, scene: str = "glass-cart", n: int = 10, seed: int = 0
                     ) -> list[LidarFrame]:
    """Frames of the simulated ML-30S through its wire: encoder → pcap → the project's decoder."""
    from drivers.ml30s import open_source
    from drivers.pcap import PcapWriter
    from sim.lidar import LidarSim
    from sim.ml30s_wire import PACKETS_PER_FRAME, encode_frame, read_angle_table
    from sim.scene import make_scene

    cal = shared / "ml30s" / "ML30S_A1_Default.cal"
    sc, _ = make_scene(scene, seed=seed)
    lidar = LidarSim(sc, read_angle_table(cal), seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "sim.pcap"
        with PcapWriter(path) as w:
            for k in range(n):
                shot = lidar.frame()
                pk = encode_frame(shot.raw19, shot.flags13, t0_ns=36_000_000_000 + k * 10**8)
                for s in range(PACKETS_PER_FRAME):
                    w.write_udp(pk[s].tobytes(), 10**18 + k * 10**8 + s * 250_000,
                                src=("192.168.1.200", 2368), dst=("255.255.255.255", 2368))
        with open_source(path, cal=cal) as src:
            return list(src)


# -- low-light images (physics.md §6.1) ----------------------------------------------------------
_LAPLACE = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float64)
MEAN_BINS = (0, 4, 8, 16, 32, 64, 128)


def block_noise_dn(gray: np.ndarray, *, block: int = 16) -> list[float]:
    """Immerkær σ per 16 × 16 block, binned by block mean; the 10th percentile per bin (DN)."""
    import cv2

    g = gray.astype(np.float64)
    conv = np.abs(cv2.filter2D(g, -1, _LAPLACE, borderType=cv2.BORDER_REFLECT))
    h, w = (g.shape[0] // block) * block, (g.shape[1] // block) * block

    def blocks(a: np.ndarray) -> np.ndarray:
        return a[:h, :w].reshape(h // block, block, w // block, block).mean(axis=(1, 3))

    sigma = math.sqrt(math.pi / 2) * blocks(conv) / 6
    mean = blocks(g)
    out = []
    for lo, hi in itertools.pairwise(MEAN_BINS):
        m = (mean >= lo) & (mean < hi)
        out.append(float(np.percentile(sigma[m], 10)) if m.sum() >= 5 else math.nan)
    return out


def grey_stats(gray: np.ndarray, *, floor: int = 0) -> dict[str, float]:
    return {"mean": float(gray.mean()), "median": float(np.median(gray)),
            "p99": float(np.percentile(gray, 99)),
            "floor_pct": float(np.mean(gray <= floor) * 100)}


def luma(img: np.ndarray) -> np.ndarray:
    """BT.601 luma of a BGR image (grey images pass through)."""
    if img.ndim == 2:
        return img.astype(np.float64)
    b, g, r = (img[..., k].astype(np.float64) for k in range(3))
    return 0.299 * r + 0.587 * g + 0.114 * b


# -- polarization (physics.md §6.2) --------------------------------------------------------------
def mosaic_stokes(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """S0, DoLP, AoLP (degrees) of an IMX250MZR mosaic, sub-lattices without interpolation:
    (0,0) = 90°, (0,1) = 45°, (1,0) = 135°, (1,1) = 0°. Cells with a saturated pixel are NaN."""
    r = raw.astype(np.float64)
    i90, i45, i135, i0 = r[0::2, 0::2], r[0::2, 1::2], r[1::2, 0::2], r[1::2, 1::2]
    s0 = (i0 + i45 + i90 + i135) / 2
    s1, s2 = i0 - i90, i45 - i135
    sat = (raw[0::2, 0::2] == 255) | (raw[0::2, 1::2] == 255) | (raw[1::2, 0::2] == 255) | (
        raw[1::2, 1::2] == 255)
    with np.errstate(invalid="ignore", divide="ignore"):
        dolp = np.where(sat | (s0 <= 0), np.nan, np.hypot(s1, s2) / s0)
    aolp = np.degrees(0.5 * np.arctan2(s2, s1)) % 180
    return s0, dolp, aolp


def circular_mean_deg(aop_deg: np.ndarray) -> tuple[float, float]:
    """Circular mean of an axial angle (period 180°) and its resultant length R."""
    z = np.exp(2j * np.radians(aop_deg)).mean()
    return float(np.degrees(np.angle(z)) / 2 % 180), float(abs(z))


def real_polarization(shared: Path) -> dict[str, float]:
    import cv2

    d = shared / "pola-imx250mzr"
    out: dict[str, float] = {}
    raw = cv2.imread(str(d / "carps_IMX250MZR.png"), cv2.IMREAD_UNCHANGED)
    _, dolp, aolp = mosaic_stokes(raw)
    ok = np.isfinite(dolp)
    out["carps_dolp_median"] = float(np.median(dolp[ok]))
    out["carps_dolp_p90"] = float(np.percentile(dolp[ok], 90))
    strong = ok & (dolp > 0.5)
    out["carps_aolp_mean_deg"], out["carps_aolp_R"] = circular_mean_deg(aolp[strong])
    raw = cv2.imread(str(d / "fruits_IMX250MZR.png"), cv2.IMREAD_UNCHANGED)
    _, dolp, _ = mosaic_stokes(raw)
    out["fruits_dolp_median"] = float(np.nanmedian(dolp))
    raw = cv2.imread(str(d / "polarizer_IMX250MZR.png"), cv2.IMREAD_UNCHANGED)
    s0, dolp, _ = mosaic_stokes(raw)
    # Outside the four filter discs (centres at y ≈ 1090 px, full resolution), the bright
    # distant scene seen through the window glass (S0 ≥ 200 in half-resolution cells).
    yy, xx = np.mgrid[0 : s0.shape[0], 0 : s0.shape[1]] * 2
    discs = np.zeros(s0.shape, bool)
    for cx in (375, 1000, 1560, 2110):
        discs |= (xx - cx) ** 2 + (yy - 1090) ** 2 < 260**2
    scene = np.isfinite(dolp) & ~discs & (s0 > 200) & (s0 < 400)
    out["window_scene_dolp_median"] = float(np.median(dolp[scene]))
    return out


def sim_polarization(*, seed: int = 0) -> dict[str, float]:
    """Noise-free DoP of the sim's truth: frontal and 35°-yawed pane, floor, walls."""
    from sim.camera import CameraSim
    from sim.scene import make_scene, scene_dict, scene_from_dict

    out: dict[str, float] = {}
    sc, _ = make_scene("glass-cart", seed=seed)
    cam = CameraSim(sc, seed=seed)
    t = cam.truth_arrays()
    pane = t["object_id"] == cam.names.index("pane")
    out["pane_frontal_dop_median"] = float(np.median(t["dop"][pane]))
    walls = np.isin(t["object_id"], [i for i, n in enumerate(cam.names) if "wall" in n])
    out["walls_dop_median"] = float(np.median(t["dop"][walls]))
    sc_o, _ = make_scene("glass-cart-oblique", seed=seed)
    cam_o = CameraSim(sc_o, seed=seed)
    to = cam_o.truth_arrays()
    pane_o = to["object_id"] == cam_o.names.index("pane")
    out["pane_oblique35_dop_median"] = float(np.median(to["dop"][pane_o]))
    out["pane_oblique35_aop_mean_deg"], out["pane_oblique35_aop_R"] = circular_mean_deg(
        to["aop_deg"][pane_o])
    # A horizontal dielectric seen at grazing angles: the floor, from a camera looking down.
    d = scene_dict("open-room", seed=seed)
    d["camera"]["rotation_deg"] = [30.0, 0.0, 0.0]
    cam_f = CameraSim(scene_from_dict(d), seed=seed)
    tf = cam_f.truth_arrays()
    floor = tf["object_id"] == cam_f.names.index("floor")
    out["floor_dop_median"] = float(np.median(tf["dop"][floor]))
    out["floor_aop_mean_deg"], out["floor_aop_R"] = circular_mean_deg(tf["aop_deg"][floor])
    return out


def sim_lowlight_frame(*, lux: float = 1e-3, seed: int = 0, frames: int = 1) -> np.ndarray:
    """A still frame (or the mean of ``frames``) of glass-cart at ``lux``, polarizer at 0°."""
    from sim.camera import CameraSim, field_angles
    from sim.scene import make_scene

    sc, _ = make_scene("glass-cart", seed=seed)
    cam = CameraSim(sc.with_lux(lux), seed=seed)
    fields = [field_angles(lambda _t: 0.0, 0.0), field_angles(lambda _t: 0.0, 0.02)]
    return np.mean([cam.frame_dn(fields).astype(np.float64) for _ in range(frames)], axis=0)


def main() -> int:
    import cv2

    from tests.conftest import shared_data_dir

    shared = shared_data_dir()
    print("== LiDAR, frame-to-frame (physics.md §6.3)")
    real = lidar_stats(real_lidar_frames(shared))
    sim = lidar_stats(sim_lidar_frames(shared))
    for k in real:
        ratio = sim[k] / real[k] if real[k] and math.isfinite(real[k]) else math.nan
        print(f"{k:24s} real {real[k]:8.3f}  sim {sim[k]:8.3f}  sim/real {ratio:6.2f}")
    print("== low-light images (physics.md §6.1): block σ (DN) per mean bin", MEAN_BINS)
    d = shared / "lowlight-lol-lime"
    for p in sorted((d / "lol_eval_low").glob("*.png")) + sorted((d / "lime").glob("*.bmp")):
        g = luma(cv2.imread(str(p), cv2.IMREAD_COLOR))
        st = grey_stats(g)
        print(f"{p.parent.name}/{p.name:8s} {[round(v, 2) for v in block_noise_dn(g)]} "
              f"mean {st['mean']:.1f} median {st['median']:.0f} p99 {st['p99']:.0f} "
              f"at 0 {st['floor_pct']:.1f} %")
    for frames in (1, 25):
        g = sim_lowlight_frame(frames=frames)
        st = grey_stats(g, floor=1)
        print(f"sim 1e-3 lx x{frames:<3d}    {[round(v, 2) for v in block_noise_dn(g)]} "
              f"mean {st['mean']:.1f} median {st['median']:.1f} p99 {st['p99']:.1f} "
              f"at floor {st['floor_pct']:.1f} %")
    print("== polarization (physics.md §6.2)")
    for k, v in {**real_polarization(shared), **sim_polarization()}.items():
        print(f"{k:30s} {v:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
