"""LiDAR → camera calibration against exact truth: synthetic scenes and KITTI's factory matrix."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.demo import make_scene
from fusion.calibration import (
    METHODS,
    calibrate,
    compose,
    decompose,
    dlt,
    evaluate,
    kfold,
    rotation_angle_deg,
    to_record,
)
from fusion.camera import Camera
from fusion.pairs import Pairs


def _clean_scene(rng, n=100, **kw):
    return make_scene(rng, n_pairs=n, pixel_sigma_px=0.0, range_sigma_m=0.0,
                      outlier_fraction=0.0, walk_m_per_decade=0.0, **kw)


def _without_sigma(p: Pairs) -> Pairs:
    return Pairs(p.uv_px, p.xyz_m, None, p.dop, p.aop_deg, p.intensity, p.source)


@pytest.mark.parametrize(("method", "k_given"),
                         [(m, False) for m in METHODS] + [("pnp-lm", True), ("wls", True)])
def test_noise_free_pairs_give_exact_m_k_r_t(rng, method, k_given):
    scene = _clean_scene(rng)
    pairs = _without_sigma(scene.pairs)
    cal = calibrate(pairs, method=method, camera=scene.camera if k_given else None)
    m_true = compose(scene.camera.K, scene.R, scene.t)
    # Exact data: only float64 rounding through SVDs and the solver's stopping rule remain.
    np.testing.assert_allclose(cal.M, m_true, atol=1e-6)
    np.testing.assert_allclose(cal.K, scene.camera.K, atol=1e-5)
    assert rotation_angle_deg(cal.R, scene.R) < 1e-6
    np.testing.assert_allclose(cal.t, scene.t, atol=1e-8)
    assert cal.residuals_px.max() < 1e-5
    assert cal.inliers.all()
    assert np.linalg.norm(cal.M[2, :3]) == pytest.approx(1.0, abs=1e-12)
    if method == "paper-polar":
        assert cal.range_correction is not None
        assert np.abs(cal.range_correction.coefficients).max() < 1e-6


def test_decompose_inverts_compose(rng):
    k = np.array([[700.0, 0.3, 310.0], [0.0, 690.0, 250.0], [0.0, 0.0, 1.0]])
    scene = _clean_scene(rng, n=10)
    k2, r2, t2 = decompose(3.0 * compose(k, scene.R, scene.t))  # any positive scale
    np.testing.assert_allclose(k2, k, atol=1e-9)
    np.testing.assert_allclose(r2, scene.R, atol=1e-12)
    np.testing.assert_allclose(t2, scene.t, atol=1e-12)


def _kitti(shared_data: Path, frame: str = "000000"):
    folder = shared_data / "kitti-object-3frames"
    rows = {}
    for line in (folder / "calib" / f"{frame}.txt").read_text().splitlines():
        if ":" in line:
            key, vals = line.split(":", 1)
            rows[key] = np.array([float(x) for x in vals.split()])
    p2 = rows["P2"].reshape(3, 4)
    r0 = np.eye(4)
    r0[:3, :3] = rows["R0_rect"].reshape(3, 3)
    tr = np.eye(4)
    tr[:3] = rows["Tr_velo_to_cam"].reshape(3, 4)
    m = p2 @ r0 @ tr
    pts = np.fromfile(folder / "velodyne" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)
    return m, pts[:, :3].astype(np.float64), p2


def test_dlt_recovers_kittis_factory_projection_from_its_own_points(shared_data: Path, rng):
    m_true, xyz, p2 = _kitti(shared_data)
    xh = xyz @ m_true[:, :3].T + m_true[:, 3]
    uv = xh[:, :2] / xh[:, 2:3]
    seen = (xh[:, 2] > 1.0) & (uv[:, 0] >= 0) & (uv[:, 0] < 1242) & (uv[:, 1] >= 0) & (
        uv[:, 1] < 375)
    assert seen.sum() > 15000  # SOURCE.md: 20285 points land in the image
    idx = rng.choice(np.flatnonzero(seen), 150, replace=False)
    m = dlt(uv[idx], xyz[idx])
    scale = np.linalg.norm(m_true[2, :3])
    np.testing.assert_allclose(m, m_true / scale, atol=1e-8 * np.abs(m_true).max())
    k, _, _ = decompose(m)
    # KITTI's rectified camera 2: P2 = K·[I | t2]. Its rotations are given to 7 digits, so
    # R0·R_velo is orthonormal to ~1e-6, which moves K's entries by < 1e-3 px.
    np.testing.assert_allclose(k, p2[:, :3], atol=2e-3)


def test_pnp_lm_on_kitti_points_with_noise_and_outliers(shared_data: Path, rng):
    m_true, xyz, _ = _kitti(shared_data)
    k_true, r_true, t_true = decompose(m_true / np.linalg.norm(m_true[2, :3]))
    xh = xyz @ m_true[:, :3].T + m_true[:, 3]
    uv = xh[:, :2] / xh[:, 2:3]
    seen = (xh[:, 2] > 3.0) & (xh[:, 2] < 40) & (uv[:, 0] >= 0) & (uv[:, 0] < 1242) & (
        uv[:, 1] >= 0) & (uv[:, 1] < 375)
    idx = rng.choice(np.flatnonzero(seen), 200, replace=False)
    uv_noisy = uv[idx] + rng.normal(0, 1.0, (200, 2))
    bad = rng.choice(200, 20, replace=False)
    uv_noisy[bad] += rng.uniform(30, 200, (20, 2)) * rng.choice([-1, 1], (20, 2))
    cal = calibrate(Pairs(uv_noisy, xyz[idx]), camera=Camera(K=k_true))
    assert not cal.inliers[bad].any()
    # 180 inliers at 1 px on a 1242 px wide view: rotation to a few hundredths of a degree,
    # translation to a few cm (the depth range 3–40 m couples them).
    assert rotation_angle_deg(cal.R, r_true) < 0.1
    assert np.linalg.norm(cal.t - t_true) < 0.05


def test_sixty_noisy_pairs_as_in_the_demo(rng):
    scene = make_scene(rng, n_pairs=60)
    clean = ~scene.outlier
    cal = calibrate(scene.pairs, camera=scene.camera)  # the default method, K from a chessboard
    assert cal.method == "pnp-lm"
    assert rotation_angle_deg(cal.R, scene.R) < 0.1
    assert np.linalg.norm(cal.t - scene.t) < 0.02
    assert np.mean(cal.residuals_px[clean] <= 3.0) >= 0.95
    assert not cal.inliers[scene.outlier].any()
    plain = calibrate(scene.pairs, method="dlt")
    assert evaluate(plain, scene.pairs).matching_rate < evaluate(cal, scene.pairs).matching_rate
    assert rotation_angle_deg(plain.R, scene.R) > rotation_angle_deg(cal.R, scene.R)


def test_sixty_noisy_pairs_without_intrinsics(rng):
    scene = make_scene(rng, n_pairs=60)
    cal = calibrate(scene.pairs)
    assert not cal.inliers[scene.outlier].any()
    assert np.mean(cal.residuals_px[~scene.outlier] <= 3.0) >= 0.95
    # With K free a rotation trades against the principal point (2 px of cx is 0.17°), so the
    # pose is looser than with K given: over 30 seeds the median was 0.14°, the worst 0.36°.
    assert rotation_angle_deg(cal.R, scene.R) < 0.5
    assert np.linalg.norm(cal.t - scene.t) < 0.03


def test_pnp_accepts_a_planar_target_when_k_is_known(rng):
    scene = _clean_scene(rng, n=40)
    xyz = scene.pairs.xyz_m.copy()
    xyz[:, 1] = 6.0  # a wall 6 m down the LiDAR's boresight
    import cv2

    rvec, _ = cv2.Rodrigues(scene.R)
    uv, _ = cv2.projectPoints(xyz, rvec, scene.t, scene.camera.K, None)
    pairs = Pairs(uv.reshape(-1, 2), xyz)
    with pytest.raises(ValueError, match="coplanar"):
        calibrate(pairs, method="dlt")
    with pytest.raises(ValueError, match="coplanar"):
        calibrate(pairs)  # no K: the default starts from a DLT
    cal = calibrate(pairs, camera=scene.camera)
    assert rotation_angle_deg(cal.R, scene.R) < 1e-6


def test_too_few_pairs_and_non_finite_values_are_refused(rng):
    scene = _clean_scene(rng, n=10)
    with pytest.raises(ValueError, match="at least 6 pairs, got 5"):
        calibrate(scene.pairs.subset(np.arange(5)))
    xyz = scene.pairs.xyz_m.copy()
    xyz[3, 2] = np.nan
    with pytest.raises(ValueError, match="row 3: non-finite xyz_m"):
        Pairs(scene.pairs.uv_px, xyz)
    with pytest.raises(ValueError, match="method must be one of"):
        calibrate(scene.pairs, method="icp")


def test_paper_polar_needs_polarization_columns(rng):
    scene = _clean_scene(rng, n=20)
    with pytest.raises(ValueError, match="dop, aop and intensity"):
        calibrate(Pairs(scene.pairs.uv_px, scene.pairs.xyz_m), method="paper-polar")


def test_paper_polar_recovers_an_intensity_dependent_range_bias(rng):
    # A wide baseline (60 cm) and near points make a range error visible as parallax.
    scene = make_scene(rng, n_pairs=200, walk_m_per_decade=0.0, range_sigma_m=0.005,
                       t_m=np.array([-0.6, -0.1, 0.0]), depth_m=(2.0, 6.0))
    p = scene.pairs
    assert p.intensity is not None
    ray = p.xyz_m / np.linalg.norm(p.xyz_m, axis=1, keepdims=True)
    bias_m = 0.15 * p.intensity / 255  # strong returns read 15 cm long
    biased = Pairs(p.uv_px, p.xyz_m + ray * bias_m[:, None], p.sigma_px, p.dop, p.aop_deg,
                   p.intensity)
    clean = ~scene.outlier
    base = calibrate(biased, camera=scene.camera)
    polar = calibrate(biased, method="paper-polar", camera=scene.camera)
    assert polar.range_correction is not None and polar.M_polar is not None
    assert polar.M_polar.shape == (3, 7)
    # The 5 cm prior pulls the estimate toward 0 by a few per cent of 15 cm; noise adds ~1 cm.
    assert polar.range_correction.per_intensity_m == pytest.approx(-0.15, abs=0.03)
    rms = np.sqrt(np.mean(polar.residuals_px[clean] ** 2))
    rms_base = np.sqrt(np.mean(base.residuals_px[clean] ** 2))
    # 1 px per axis gives an RMS Euclidean error of √2 px once the model is right.
    assert rms == pytest.approx(np.sqrt(2), rel=0.1)
    assert rms_base > 1.3 * rms
    assert not polar.inliers[scene.outlier].any()


def test_heldout_metrics_follow_the_noise_law(rng):
    scene = make_scene(rng, n_pairs=100, outlier_fraction=0.0)
    held = kfold(scene.pairs, camera=scene.camera)
    assert held.n == 100
    # 1 px per axis: Euclidean errors are Rayleigh, mean √(π/2) = 1.253 px, P(e ≤ 3) = 0.989.
    # 100 pairs give the mean to ±7 % (1 s.d. 5 %), and held-out fits add a few per cent.
    assert held.e_avg_px == pytest.approx(1.2533, rel=0.15)
    assert held.matching_rate >= 0.95


def test_results_are_reproducible(rng):
    scene = make_scene(rng, n_pairs=60)
    a = calibrate(scene.pairs, seed=7)
    b = calibrate(scene.pairs, seed=7)
    np.testing.assert_array_equal(a.M, b.M)
    np.testing.assert_array_equal(a.inliers, b.inliers)


def test_record_has_the_contract_keys(rng):
    scene = make_scene(rng, n_pairs=40)
    cal = calibrate(scene.pairs, camera=scene.camera)
    doc = to_record(cal, evaluate(cal, scene.pairs), kfold(scene.pairs, camera=scene.camera))
    for key in ("K", "dist", "R", "t", "M", "method", "residuals_px", "inliers", "metrics"):
        assert key in doc
    assert len(doc["residuals_px"]) == 40 and len(doc["inliers"]) == 40
    assert all(isinstance(b, bool) for b in doc["inliers"])
    keys = {"matching_rate", "tau_px", "e_avg_px", "e_max_px", "e_avg_mm", "e_max_mm"}
    assert keys <= set(doc["metrics"]) and keys <= set(doc["metrics"]["heldout"])
    assert np.asarray(doc["M"]).shape == (3, 4) and np.asarray(doc["R"]).shape == (3, 3)


def test_pnp_lm_with_distortion_on_opencalib_lidar_points(shared_data: Path, rng):
    """A real roof LiDAR cloud and its camera (K, k1 k2 p1 p2, extrinsic) from OpenCalib."""
    import cv2
    import open3d as o3d

    folder = shared_data / "opencalib-lidar2camera" / "ours1"
    rows = {}
    for line in (folder / "calib.txt").read_text().splitlines():
        key, vals = line.split(":", 1)
        rows[key.strip()] = np.array([float(x) for x in vals.split()])
    camera = Camera(K=rows["K"].reshape(3, 3), dist=rows["D"], size=(1920, 1200))
    t34 = rows["T"].reshape(3, 4)
    # The reference rotation is printed to 6 digits; snap it to the nearest rotation.
    u, _, vt = np.linalg.svd(t34[:, :3])
    r_true, t_true = u @ vt, t34[:, 3]
    cloud = o3d.t.io.read_point_cloud(str(folder / "calib.pcd"))
    xyz = cloud.point.positions.numpy().astype(np.float64)
    z = xyz @ r_true[2] + t_true[2]
    near = np.flatnonzero((z > 3.0) & (z < 40.0))
    uv, _ = cv2.projectPoints(xyz[near], cv2.Rodrigues(r_true)[0], t_true, camera.K, camera.dist)
    uv = uv.reshape(-1, 2)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 1920) & (uv[:, 1] >= 0) & (uv[:, 1] < 1200)
    assert inside.sum() > 2000  # SOURCE.md: the reference aligns many points with the image
    pick = rng.choice(np.flatnonzero(inside), 150, replace=False)
    labelled = uv[pick] + rng.normal(0, 1.0, (150, 2))
    bad = rng.choice(150, 15, replace=False)
    labelled[bad] += rng.uniform(30, 300, (15, 2)) * rng.choice([-1, 1], (15, 2))
    pairs = Pairs(labelled, xyz[near][pick])
    cal = calibrate(pairs, camera=camera)
    assert not cal.inliers[bad].any()
    clean = np.ones(150, bool)
    clean[bad] = False
    assert np.mean(cal.residuals_px[clean] <= 3.0) >= 0.95
    # f ≈ 2150 px: 1 px noise on 135 inliers pins the rotation to ~0.01°; the 3–40 m depth
    # range couples the translation to it at the cm level.
    assert rotation_angle_deg(cal.R, r_true) < 0.05
    assert np.linalg.norm(cal.t - t_true) < 0.05
    # Ignoring the distortion the camera has costs accuracy: the same pairs without it.
    naive = calibrate(pairs, camera=Camera(K=camera.K))
    assert np.median(naive.residuals_px[clean]) > np.median(cal.residuals_px[clean])


def _pixels_cv(params, xyz, r_true, k0, k_free):
    """OpenCV's projection at the pose exp(ω)·R_true, t (and fx, fy, cx, cy when free)."""
    import cv2

    k = k0.copy()
    if k_free:
        k[0, 0], k[1, 1], k[0, 2], k[1, 2] = params[6:10]
    r = cv2.Rodrigues(params[:3])[0] @ r_true
    uv, _ = cv2.projectPoints(xyz, cv2.Rodrigues(r)[0], params[3:6], k, None)
    return uv.ravel()


def _rotation_crlb(scene, *, k_free: bool, sigma_px: float = 1.0) -> np.ndarray:
    """Cramér–Rao covariance (3, 3), rad², of the rotation error ω of any unbiased solver.

    The inverse Fisher information of the clean pairs' pixels (σ px per axis) with respect to
    (ω, t[, fx, fy, cx, cy]), by central differences of OpenCV's projection, not ours.
    """
    xyz = scene.pairs.xyz_m[~scene.outlier]
    k0 = scene.camera.K
    p0 = np.concatenate([np.zeros(3), scene.t, [k0[0, 0], k0[1, 1], k0[0, 2], k0[1, 2]]])
    n = 10 if k_free else 6
    jac = np.empty((2 * len(xyz), n))
    for j in range(n):
        h = 1e-7 * max(1.0, abs(p0[j]))
        hi, lo = p0.copy(), p0.copy()
        hi[j] += h
        lo[j] -= h
        jac[:, j] = (_pixels_cv(hi, xyz, scene.R, k0, k_free)
                     - _pixels_cv(lo, xyz, scene.R, k0, k_free)) / (2 * h)
    return np.linalg.inv(jac.T @ jac / sigma_px**2)[:3, :3]


@pytest.mark.slow
def test_k_free_rotation_error_is_the_cramer_rao_limit_not_the_solver():
    """60 pairs without K: ~0.14° of rotation error is what the data allow, K from a chessboard
    is what brings it under 0.1° (the principal point trades against pan and tilt)."""
    import cv2

    d2, bound_free_deg, bound_given_deg = [], [], []
    for seed in range(20):  # each scene seeds its own generator
        scene = make_scene(np.random.default_rng(seed), n_pairs=60)
        cov = _rotation_crlb(scene, k_free=True)
        cal = calibrate(scene.pairs)
        w = cv2.Rodrigues(cal.R @ scene.R.T)[0].ravel()
        d2.append(float(w @ np.linalg.solve(cov, w)))
        bound_free_deg.append(np.degrees(np.sqrt(np.trace(cov))))
        bound_given_deg.append(np.degrees(np.sqrt(np.trace(_rotation_crlb(scene, k_free=False)))))
    # An efficient solver's ωᵀC⁻¹ω is χ²(3): mean 3, and over 20 scenes s.d. √(6/20) = 0.55.
    # 4.5 is 2.7 s.d. above; a solver 1.5× worse than the bound would give 6.75. (Measured: 2.9.)
    assert np.mean(d2) < 4.5
    # The bound itself: without K its RMS is above the 0.1° (measured 0.175°), so no
    # solver meets 0.1° without K; with K given it is well under (measured 0.047°).
    assert np.median(bound_free_deg) > 0.1
    assert np.median(bound_given_deg) < 0.06


@pytest.mark.parametrize("method", ["dlt", "wls"])
def test_linear_methods_with_k_given_report_the_given_k(rng, method):
    """--K with dlt/wls once wrote the DLT's own K while saying K_given: true."""
    scene = make_scene(rng, n_pairs=60, outlier_fraction=0.0)
    cal = calibrate(scene.pairs, method=method, camera=scene.camera)
    assert cal.K_given
    np.testing.assert_array_equal(cal.K, scene.camera.K)
    np.testing.assert_allclose(cal.M, compose(scene.camera.K, cal.R, cal.t), atol=1e-12)
    np.testing.assert_allclose(cal.R @ cal.R.T, np.eye(3), atol=1e-12)
    # No outliers, 1 px: the linear pose with K known is good to a few tenths of a degree
    # (the robust pnp-lm on the same pairs reaches ~0.04°), and the residuals stay near the
    # pixel noise (Rayleigh mean 1.25 px) rather than the tens of px of a wrong model.
    assert rotation_angle_deg(cal.R, scene.R) < 0.5
    assert np.median(cal.residuals_px) < 2.0


def test_degenerate_pixels_with_k_are_a_value_error_naming_the_file_not_an_opencv_error(rng):
    scene = _clean_scene(rng, n=20)
    same = np.tile(scene.pairs.uv_px[:1], (20, 1))  # every pair labelled at one pixel
    with pytest.raises(ValueError, match=r"f\.csv: PnP"):
        calibrate(Pairs(same, scene.pairs.xyz_m, source="f.csv"), camera=scene.camera)
