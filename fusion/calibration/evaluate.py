"""Scoring a calibration: the paper's matching rate and errors on pairs, and k-fold held out."""

from __future__ import annotations

import numpy as np

from fusion.calibration.model import DEFAULT_METHOD, Calibration, PointFeatures
from fusion.calibration.solve import MIN_PAIRS, calibrate
from fusion.camera import Camera, project
from fusion.metrics import (
    DEFAULT_TAU_PX,
    MatchMetrics,
    errors_mm,
    match_metrics,
    reprojection_errors,
)
from fusion.pairs import Pairs


def evaluate(calib: Calibration, pairs: Pairs, *, tau_px: float = DEFAULT_TAU_PX) -> MatchMetrics:
    """The paper's matching rate and errors (:mod:`fusion.metrics`) of ``calib`` on ``pairs``."""
    return match_metrics(*pair_errors(calib, pairs), tau_px=tau_px)


def pair_errors(calib: Calibration, pairs: Pairs) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection error (px) and metric error at the point's depth (mm) per pair, (N,) each."""
    feats = None
    if pairs.has_polarization:
        assert pairs.dop is not None and pairs.aop_deg is not None and pairs.intensity is not None
        feats = PointFeatures(pairs.dop, pairs.aop_deg, pairs.intensity)
    x_cam = calib.to_camera_frame(pairs.xyz_m, feats)
    r = reprojection_errors(pairs.uv_px, project(x_cam, calib.camera))
    e = errors_mm(pairs.uv_px, x_cam, calib.camera)
    return r, e


def kfold(
    pairs: Pairs,
    *,
    method: str = DEFAULT_METHOD,
    camera: Camera | None = None,
    folds: int = 5,
    seed: int = 0,
    tau_px: float = DEFAULT_TAU_PX,
    ransac_sigmas: float = 4.0,
) -> MatchMetrics:
    """Held-out metrics: each pair is scored by a calibration fitted without its fold.

    Pairs are dealt into ``folds`` folds by a permutation drawn from ``seed``; every pair is
    held out exactly once, and the metrics are taken over all held-out pairs together.
    """
    n = len(pairs)
    if folds < 2:
        raise ValueError(f"folds must be >= 2, got {folds}")
    if n - int(np.ceil(n / folds)) < MIN_PAIRS:
        raise ValueError(
            f"{pairs.source}: {n} pairs are too few for {folds}-fold evaluation "
            f"(each fit needs {MIN_PAIRS})"
        )
    order = np.random.default_rng(seed).permutation(n)
    r = np.full(n, np.nan)
    e = np.full(n, np.nan)
    for test in np.array_split(order, folds):
        train = np.setdiff1d(order, test)
        cal = calibrate(pairs.subset(train), method=method, camera=camera, seed=seed,
                        ransac_sigmas=ransac_sigmas)
        r[test], e[test] = pair_errors(cal, pairs.subset(test))
    return match_metrics(r, e, tau_px=tau_px)
