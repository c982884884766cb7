"""CALIB.json both ways: what the writer writes the reader reads back, a minimal document is
enough, and a bad one is refused naming the key; a calibration maps points, not pairs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.common import to_json
from app.demo import make_scene
from app.io_calib import load_calibration
from fusion.calibration import PointFeatures, calibrate, evaluate, read_calibration, to_record
from fusion.camera import project


@pytest.fixture(scope="module")
def polar_fit():
    scene = make_scene(np.random.default_rng(11), n_pairs=80)
    cal = calibrate(scene.pairs, method="paper-polar", camera=scene.camera)
    return scene, cal


def test_written_document_reads_back_to_the_same_mapping(polar_fit, tmp_path: Path):
    scene, cal = polar_fit
    doc = json.loads(to_json(to_record(cal, evaluate(cal, scene.pairs), None)))
    back = read_calibration(doc)
    p = scene.pairs
    feats = PointFeatures(p.dop, p.aop_deg, p.intensity)
    # JSON keeps 17 significant digits: the round trip is exact to float64 rounding.
    np.testing.assert_allclose(back.project(p.xyz_m, feats), cal.project(p.xyz_m, feats),
                               atol=1e-9)
    assert back.method == "paper-polar" and back.K_given and back.size == scene.camera.size
    np.testing.assert_array_equal(back.inliers, cal.inliers)
    path = tmp_path / "CALIB.json"
    path.write_text(json.dumps(doc))
    np.testing.assert_allclose(load_calibration(path).M_polar, cal.M_polar, atol=1e-12)


def test_paper_polar_projection_needs_the_features(polar_fit):
    scene, cal = polar_fit
    with pytest.raises(ValueError, match="features"):
        cal.project(scene.pairs.xyz_m)


def test_minimal_document_projects_as_k_r_t_say(rng):
    scene = make_scene(rng, n_pairs=20)
    k, r, t = scene.camera.K, scene.R, scene.t
    doc = {"K": k.tolist(), "dist": [0, 0, 0, 0, 0], "R": r.tolist(), "t": t.tolist(),
           "size": [720, 576]}
    cal = read_calibration(doc)
    xyz = scene.pairs.xyz_m
    # By hand: the pinhole of K applied to R·x + t.
    x_cam = xyz @ r.T + t
    uv = (x_cam @ k.T)[:, :2] / x_cam[:, 2:3]
    np.testing.assert_allclose(cal.project(xyz), uv, atol=1e-9)
    np.testing.assert_allclose(project(x_cam, cal.camera), uv, atol=1e-9)
    assert cal.method == "given" and cal.size == (720, 576) and cal.residuals_px.size == 0


@pytest.mark.parametrize(("change", "key"), [
    (lambda d: d.pop("R"), "'R': missing"),
    (lambda d: d.pop("size"), "'size': missing"),
    (lambda d: d.update(size=[720]), "'size'"),
    (lambda d: d.update(t=[0, 0]), "'t': shape"),
    (lambda d: d.update(R=(2 * np.eye(3)).tolist()), "'R': not a rotation"),
    (lambda d: d.update(R=np.diag([1.0, 1.0, -1.0]).tolist()), "'R': not a rotation"),
    (lambda d: d.update(K=[[1, 0, 0], [0, 1, 0], [0, 0, "x"]]), "'K'"),
    (lambda d: d.update(t=[0, float("nan"), 0]), "'t': non-finite"),
])
def test_bad_documents_are_refused_naming_the_key(change, key):
    doc = {"K": [[700, 0, 360], [0, 700, 288], [0, 0, 1]], "dist": [0] * 5,
           "R": np.eye(3).tolist(), "t": [0, 0, 0], "size": [720, 576]}
    change(doc)
    with pytest.raises(ValueError, match=key):
        read_calibration(doc)


def test_load_calibration_names_the_file(tmp_path: Path):
    path = tmp_path / "c.json"
    path.write_text("{\"K\": 1")
    with pytest.raises(ValueError, match=f"{path}: line 1: not JSON"):
        load_calibration(path)
    path.write_text("[]")
    with pytest.raises(ValueError, match=f"{path}: a calibration document is a JSON object"):
        load_calibration(path)
