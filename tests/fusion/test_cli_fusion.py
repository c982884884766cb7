"""``polarfuse polar`` and ``polarfuse calibrate`` through the dispatcher, in process."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.demo import make_scene
from app.io_calib import write_pairs_csv
from fusion.calibration import rotation_angle_deg
from fusion.polarization import dop_aop, stokes


def _write(path: Path, image: np.ndarray) -> str:
    import cv2

    assert cv2.imwrite(str(path), image)
    return str(path)


def _polarized_images(rng, dtype=np.uint8, scale=1.0):
    h, w = 40, 50
    s0 = rng.uniform(60, 160, (h, w)) * scale
    dop = rng.uniform(0, 0.8, (h, w))
    aop = np.deg2rad(rng.uniform(0, 180, (h, w)))
    images = [0.5 * s0 * (1 + dop * np.cos(2 * (aop - np.deg2rad(a)))) for a in (0, 45, 90, 135)]
    return [np.round(im).astype(dtype) for im in images]


def test_polar_writes_stokes_dop_aop_and_pngs(tmp_path: Path, rng, capsys):
    images = _polarized_images(rng)
    images[1][5, 6] = 255  # saturated in one exposure
    files = [_write(tmp_path / f"I{a:03d}.png", im) for a, im in zip((0, 45, 90, 135), images,
                                                                       strict=True)]
    out = tmp_path / "out"
    assert main(["polar", *files, "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["bias_corrected"] is False and report["filter"] == "none"
    s = np.stack([np.load(out / f"S{i}.npy") for i in range(3)])
    dop, aop = np.load(out / "dop.npy"), np.load(out / "aop.npy")
    for arr in (s, dop, aop):
        assert arr.dtype == np.float32
    expected = stokes(np.stack(images).astype(np.float32), [0, 45, 90, 135])
    expected[:, 5, 6] = np.nan
    np.testing.assert_allclose(s, expected, atol=1e-3)
    dop_ref, aop_ref = dop_aop(expected)
    np.testing.assert_allclose(dop, dop_ref, atol=1e-6)
    np.testing.assert_allclose(aop, aop_ref, atol=1e-4)  # same float32 path: rounding only
    assert np.isnan(dop[5, 6]) and np.isnan(aop[5, 6])
    assert np.isfinite(dop).sum() == dop.size - 1
    for name in ("S0.png", "dop.png", "aop.png"):
        assert (out / name).stat().st_size > 0


def test_polar_reads_16_bit_png_and_float_tiff_at_given_angles(tmp_path: Path, rng):
    import cv2

    angles = [1.0, 44.8, 91.1, 134.7]
    h, w = 20, 30
    s_true = np.stack([np.full((h, w), 2000.0), np.full((h, w), 400.0), np.full((h, w), -300.0)])
    imgs = [0.5 * (s_true[0] + s_true[1] * np.cos(np.deg2rad(2 * a))
                   + s_true[2] * np.sin(np.deg2rad(2 * a))) for a in angles]
    for kind, dtype in (("png", np.uint16), ("tiff", np.float32)):
        files = [_write(tmp_path / f"{kind}{i}.{kind}", (np.round(im) if dtype == np.uint16
                                                        else im).astype(dtype))
                 for i, im in enumerate(imgs)]
        assert cv2.imread(files[0], cv2.IMREAD_UNCHANGED).dtype == dtype
        out = tmp_path / kind
        args = ["polar", *files, "--angles", *map(str, angles), "--black-level", "0",
                "--out", str(out)]
        assert main(args) == 0
        s0 = np.load(out / "S0.npy")
        # Rounding to integer DN (uint16) moves S by at most ~1 DN; float TIFF is exact.
        tol = 1.0 if dtype == np.uint16 else 1e-3
        np.testing.assert_allclose(s0, s_true[0], atol=tol)
        np.testing.assert_allclose(np.load(out / "S1.npy"), s_true[1], atol=tol)


def test_polar_black_level_filter_and_debias_options(tmp_path: Path, rng, capsys):
    images = _polarized_images(rng)
    files = [_write(tmp_path / f"i{i}.png", im) for i, im in enumerate(images)]
    out = tmp_path / "o"
    args = ["polar", *files, "--black-level", "10", "--filter", "gaussian", "--noise-dn", "2",
            "--out", str(out), "--json"]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["bias_corrected"] is True and report["filter"] == "gaussian"
    # Black level: S0 = ΣI/2 drops by 4·10/2 = 20 DN before smoothing; smoothing keeps the mean.
    s0 = np.load(out / "S0.npy")
    raw_s0 = np.stack(images).astype(np.float64).sum(axis=0) / 2
    assert (raw_s0 - s0).mean() == pytest.approx(20.0, abs=0.5)


@pytest.mark.parametrize("problem", ["shape", "dtype", "missing", "angles", "count", "floor",
                                     "sigma", "folder"])
def test_polar_bad_input_exits_2_naming_the_culprit(tmp_path: Path, rng, capsys, problem):
    images = _polarized_images(rng)
    files = [_write(tmp_path / f"i{i}.png", im) for i, im in enumerate(images)]
    args = ["polar", *files, "--out", str(tmp_path / "o")]
    expect = ""
    if problem == "shape":
        files[2] = _write(tmp_path / "small.png", images[2][:10])
        args = ["polar", *files, "--out", str(tmp_path / "o")]
        expect = "small.png: shape"
    elif problem == "dtype":
        files[3] = _write(tmp_path / "deep.png", images[3].astype(np.uint16))
        args = ["polar", *files, "--out", str(tmp_path / "o")]
        expect = "deep.png: pixel type uint16"
    elif problem == "missing":
        args[2] = str(tmp_path / "nothere.png")
        expect = "nothere.png"
    elif problem == "angles":
        args += ["--angles", "0", "45", "90"]
        expect = "--angles: 3 angles for 4 images"
    elif problem == "folder":
        args[2] = str(tmp_path)
        expect = "is a folder, not an image file"
    elif problem == "floor":
        args += ["--s0-floor", "-1"]
        expect = "argument --s0-floor: must be >= 0.0"
    elif problem == "sigma":
        args += ["--filter", "gaussian", "--sigma-px", "0"]
        expect = "argument --sigma-px: must be > 0.0"
    else:
        args = ["polar", *files[:3], "--out", str(tmp_path / "o")]
        expect = "--angles"
    assert _exit_code(args) == 2
    err = capsys.readouterr().err.strip()
    # A bad option value is argparse's: its usage line, then one line naming the option.
    assert expect in err.splitlines()[-1] and "Traceback" not in err
    assert len(err.splitlines()) == 1 or err.startswith("usage:")


def _exit_code(args: list[str]) -> int:
    try:
        return main(args)
    except SystemExit as exc:
        return int(exc.code or 0)


def _calib_inputs(tmp_path: Path, rng, n=60):
    scene = make_scene(rng, n_pairs=n)
    csv = tmp_path / "pairs.csv"
    write_pairs_csv(csv, scene.pairs)
    kjson = tmp_path / "K.json"
    kjson.write_text(json.dumps(scene.camera.to_dict()))
    return scene, csv, kjson


def test_calibrate_writes_the_contract_file(tmp_path: Path, rng, capsys):
    scene, csv, kjson = _calib_inputs(tmp_path, rng)
    out = tmp_path / "CALIB.json"
    assert main(["calibrate", str(csv), "--K", str(kjson), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    doc = json.loads(out.read_text())
    assert doc["method"] == "pnp-lm" and summary["tau_px"] == 3.0
    assert len(doc["residuals_px"]) == 60 and len(doc["inliers"]) == 60
    inliers = np.asarray(doc["inliers"])
    assert inliers.dtype == bool and not inliers[scene.outlier].any()
    assert inliers[~scene.outlier].mean() >= 0.95
    r, t = np.asarray(doc["R"]), np.asarray(doc["t"])
    assert rotation_angle_deg(r, scene.R) < 0.1 and np.linalg.norm(t - scene.t) < 0.02
    m = np.asarray(doc["M"])
    assert np.linalg.norm(m[2, :3]) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(m, np.asarray(doc["K"]) @ np.column_stack([r, t]), atol=1e-9)
    for block in (doc["metrics"], doc["metrics"]["heldout"]):
        assert {"matching_rate", "tau_px", "e_avg_px", "e_max_px", "e_avg_mm",
                "e_max_mm"} <= set(block)
    assert doc["size"] == [720, 576]


@pytest.mark.slow
@pytest.mark.parametrize("method", ["dlt", "wls", "paper-polar"])
def test_calibrate_other_methods_without_k(tmp_path: Path, rng, method):
    _, csv, _ = _calib_inputs(tmp_path, rng)
    out = tmp_path / "c.json"
    assert main(["calibrate", str(csv), "--method", method, "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["method"] == method and doc["K_given"] is False
    if method == "paper-polar":
        assert np.asarray(doc["M_polar"]).shape == (3, 7)


def test_calibrate_bad_inputs_exit_2_with_one_line(tmp_path: Path, rng, capsys):
    _, csv, _ = _calib_inputs(tmp_path, rng, n=10)
    lines = csv.read_text().splitlines()
    cases = {
        "malformed": ("\n".join([*lines[:4], "1,2,3", *lines[4:]]) + "\n", "line 5: 3 fields"),
        "few": ("\n".join(lines[:6]) + "\n", "need at least 6 pairs, got 5"),
        "coplanar": (
            "u,v,x,y,z\n" + "".join(f"{u},{v},{u / 100},6,{v / 100}\n"
                                    for u, v in rng.uniform(0, 500, (12, 2))),
            "coplanar",
        ),
    }
    for name, (text, expect) in cases.items():
        path = tmp_path / f"{name}.csv"
        path.write_text(text)
        assert main(["calibrate", str(path), "--out", str(tmp_path / "x.json")]) == 2, name
        err = capsys.readouterr().err.strip()
        assert expect in err and f"{name}.csv" in err and len(err.splitlines()) == 1, err
    assert main(["calibrate", str(tmp_path / "none.csv"), "--out", str(tmp_path / "x.json")]) == 2
    assert "none.csv" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


@pytest.mark.slow
def test_demo_prints_the_table_next_to_the_truth(capsys):
    from app import demo

    assert demo.main(["--pairs", "120"]) == 0
    out = capsys.readouterr().out
    assert "τ = 3 px" in out
    for label in ("truth", "dlt", "wls", "pnp-lm (default), K given", "paper-polar",
                  "paper: optimised", "--K K.json"):
        assert label in out


def test_unwritable_out_exits_2_naming_out_not_a_traceback(tmp_path: Path, rng, capsys):
    images = _polarized_images(rng)
    files = [_write(tmp_path / f"i{i}.png", im) for i, im in enumerate(images)]
    a_file = tmp_path / "afile"
    a_file.write_text("")
    assert main(["polar", *files, "--out", str(a_file)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--out" in err and "afile" in err and len(err.splitlines()) == 1, err
    _, csv, _ = _calib_inputs(tmp_path, rng, n=20)
    # A path below a regular file can never be created, whoever runs the test.
    assert main(["calibrate", str(csv), "--out", str(a_file / "CALIB.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--out" in err and "afile" in err and len(err.splitlines()) == 1, err
    assert main(["polar", *files, "--out", str(a_file / "sub")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--out" in err and len(err.splitlines()) == 1, err


@pytest.mark.slow
def test_debias_after_gaussian_filter_does_not_overcorrect(tmp_path: Path, rng, capsys):
    """--filter gaussian --noise-dn: the correction must use the smoothed planes' variance."""
    # 600 × 600 px: the filter correlates pixels over ~2σ, leaving ~12 000 independent samples,
    # so the mean DoP is known to ±0.0007, well inside the bounds below.
    h, w = 600, 600
    s0, p_true, sigma_dn = 100.0, 0.25, 30.0
    angles = (0.0, 45.0, 90.0, 135.0)
    files = []
    for a in angles:
        clean = 0.5 * s0 * (1 + p_true * np.cos(np.deg2rad(2 * a)))
        noisy = (clean + rng.normal(0, sigma_dn, (h, w))).astype(np.float32)
        files.append(_write(tmp_path / f"n{a:03.0f}.tiff", noisy))
    out = tmp_path / "o"
    common = [*files, "--filter", "gaussian", "--sigma-px", "1.5", "--s0-floor", "1"]
    assert main(["polar", *common, "--out", str(out / "raw")]) == 0
    assert main(["polar", *common, "--noise-dn", str(sigma_dn), "--out", str(out / "fix")]) == 0
    inner = (slice(8, -8), slice(8, -8))
    raw = np.load(out / "raw" / "dop.npy")[inner].mean()
    fixed = np.load(out / "fix" / "dop.npy")[inner].mean()
    # After the σ = 1.5 px Gaussian the per-component σ_p is √2·30/100·0.188 = 0.080 against
    # p = 0.25 (p/σ ≈ 3, where the estimator is meant to work): the raw mean is biased up by
    # ≈ 0.17·σ_p = 0.014. Corrected with the unfiltered variance (σ_p = 0.42) it would land
    # far below the truth; with the filtered one the bias left is under a quarter of the raw
    # bias (the criterion of the unfiltered debias tests).
    assert raw - p_true > 0.008
    assert abs(fixed - p_true) < 0.25 * (raw - p_true)
    capsys.readouterr()
    assert main(["polar", *files, "--filter", "guided", "--noise-dn", "3",
                 "--out", str(out / "g")]) == 2
    assert "--noise-dn" in capsys.readouterr().err


def test_demo_truth_row_scores_the_generating_pose(rng):
    from app import demo

    scene = make_scene(rng, n_pairs=100)
    label, row = demo._truth_row(scene, 3.0)
    clean = ~scene.outlier
    # The truth's clean residuals are the drawn pixel noise alone (1 px per axis, Rayleigh
    # mean 1.2533 px), plus the range noise's parallax (≲ 0.1 px): 90 pairs give the mean
    # to ±7 %, 15 % is ~2 s.d.
    assert row["clean_e_avg_px"] == pytest.approx(1.2533, rel=0.15)
    # Outliers sit ≥ 20 px off, so the truth matches exactly the clean pairs within τ.
    assert row["matching_rate"] == pytest.approx(clean.mean() * row["clean_within_tau"])
    assert row["rot_err_deg"] == 0.0 and label.startswith("truth")


@pytest.mark.slow
def test_camera_intrinsics_writes_the_k_json_calibrate_reads(shared_data: Path, tmp_path: Path,
                                                             capsys):
    from app.io_calib import read_camera_json

    views = sorted((shared_data / "opencv-calib-left14").glob("left*.jpg"))
    out = tmp_path / "K.json"
    args = ["camera", "intrinsics", *map(str, views), "--pattern", "9x6", "--square-m", "0.025",
            "--fix-aspect-ratio", "--out", str(out), "--json"]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert len(report["views"]) == 13 and report["unused"] == []
    cam = read_camera_json(out)
    # OpenCV's published left_intrinsics.yml (fx = fy = 535.9157, cx 342.2832, cy 235.5708);
    # corner refinement differs between OpenCV releases: the library test's 1 / 1.5 px.
    assert cam.K[0, 0] == pytest.approx(535.9157, abs=1.0)
    assert cam.K[0, 2] == pytest.approx(342.2832, abs=1.5)
    assert cam.K[1, 2] == pytest.approx(235.5708, abs=1.5)
    assert cam.size == (640, 480)
    assert report["rms_px"] < 0.45
    per_view = np.asarray(report["per_view_rms_px"])
    # Every view has the same 54 corners, so OpenCV's overall RMS is the RMS of the views'.
    assert np.sqrt(np.mean(per_view**2)) == pytest.approx(report["rms_px"], rel=1e-6)
    # By hand for left01: its corners, the pose that fits them best under the written K, and
    # the RMS of the 54 distances (the same minimum calibrateCamera's own pose sits at).
    assert report["views"][0].endswith("left01.jpg")
    assert per_view[0] == pytest.approx(_hand_rms(views[0], cam), abs=2e-3)
    assert per_view[0] == pytest.approx(0.193, abs=0.005)
    assert report["quality"]["grade"] == "good"


def _hand_rms(path: Path, cam) -> float:
    import cv2

    im = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    found, corners = cv2.findChessboardCorners(im, (9, 6))
    assert found
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    corners = cv2.cornerSubPix(im, corners, (11, 11), (-1, -1), crit).reshape(-1, 2)
    board = np.zeros((54, 3))
    board[:, :2] = np.mgrid[:9, :6].T.reshape(-1, 2) * 0.025
    _, rvec, tvec = cv2.solvePnP(board, corners, cam.K, cam.dist)
    rvec, tvec = cv2.solvePnPRefineLM(board, corners, cam.K, cam.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(board, rvec, tvec, cam.K, cam.dist)
    d = proj.reshape(-1, 2) - corners
    return float(np.sqrt(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2)))


def test_camera_intrinsics_bad_input_exits_2_with_one_line(tmp_path: Path, rng, capsys):
    blank = _write(tmp_path / "blank.png", np.zeros((48, 64), np.uint8))
    deep = _write(tmp_path / "deep.png", np.zeros((48, 64), np.uint16))
    for args, expect in (
        ([blank, "--pattern", "9"], "--pattern must be COLSxROWS"),
        ([blank, "--square-m", "0"], "argument --square-m: must be in (0.0, 100.0], got '0'"),
        ([blank, deep], "deep.png: pixel type uint16"),
        ([blank, blank, blank], "found in 0 images"),
        ([blank, "--pattern", "100000x100000"], "--pattern 100000x100000: 100001x100001 squares"),
    ):
        assert _exit_code(["camera", "intrinsics", *args, "--out", str(tmp_path / "K.json")]) == 2
        err = capsys.readouterr().err.strip()
        assert expect in err.splitlines()[-1], err
        assert len(err.splitlines()) == 1 or err.startswith("usage:"), err
    assert not (tmp_path / "K.json").exists()


def test_command_line_choices_are_the_librarys():
    """The commands keep numpy-free tops, so their choice lists are copies: pin them."""
    from app import cmd_calibrate
    from app.cli import build_parser
    from fusion import calibration, polarization

    assert cmd_calibrate.METHOD_CHOICES == calibration.METHODS
    parser = build_parser()
    args = parser.parse_args(["calibrate", "p.csv", "--out", "c.json"])
    assert args.method == calibration.DEFAULT_METHOD
    assert args.tau_px == calibration.DEFAULT_TAU_PX
    polar = parser.parse_args(["polar", "a", "b", "c", "d", "--out", "o"])
    assert polar.filter == "none"
    sub = next(a for a in parser._actions if a.dest == "command")
    filt = next(a for a in sub.choices["polar"]._actions if a.dest == "filter")
    assert tuple(filt.choices) == polarization.FILTERS
