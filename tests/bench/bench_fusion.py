"""Figures of the numeric core: Stokes/DoP/AoP on a PAL frame set, calibration on 200 pairs."""

from __future__ import annotations

import functools

import numpy as np

from tests.bench.run import Case, Measurement, time_ms

ON_ONE_CORE = "1 core, single-threaded BLAS"


def _stokes_case() -> Measurement:
    from fusion.polarization import dop_aop, stokes

    rng = np.random.default_rng(0)
    images = rng.uniform(0, 255, (4, 576, 720)).astype(np.float32)
    angles = [0.0, 44.9, 90.1, 135.0]
    median = time_ms(lambda: dop_aop(stokes(images, angles)), repeat=50, warmup=5)
    return Measurement(median, "ms", f"4 x 720x576 float32, {ON_ONE_CORE}")


def _stokes_u8_case() -> Measurement:
    from fusion.polarization import dop_aop, stokes

    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (4, 576, 720), dtype=np.uint8)
    angles = [0.0, 45.0, 90.0, 135.0]
    median = time_ms(lambda: dop_aop(stokes(images, angles)), repeat=50, warmup=5)
    return Measurement(median, "ms", f"4 x 720x576 uint8 + saturation mask, {ON_ONE_CORE}")


def _calibration_case(method: str, k_given: bool) -> Measurement:
    from app.demo import make_scene
    from fusion.calibration import calibrate

    scene = make_scene(np.random.default_rng(0), n_pairs=200)
    camera = scene.camera if k_given else None
    median = time_ms(lambda: calibrate(scene.pairs, method=method, camera=camera),
                     repeat=15, warmup=2)
    return Measurement(median, "ms", f"200 pairs, 10 % outliers, {ON_ONE_CORE}")


def cases() -> list[Case]:
    out = [
        Case("stokes+dop+aop 4x720x576 float32", _stokes_case),
        Case("stokes+dop+aop 4x720x576 uint8", _stokes_u8_case),
    ]
    for method, k_given in (("dlt", False), ("wls", False), ("pnp-lm", False), ("pnp-lm", True),
                            ("paper-polar", False)):
        label = f"calibrate {method}{' (K given)' if k_given else ''} 200 pairs"
        out.append(Case(label, functools.partial(_calibration_case, method, k_given)))
    return out
