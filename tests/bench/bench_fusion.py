"""Figures of the numeric core: Stokes/DoP/AoP on a PAL frame set, calibration on 200 pairs."""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable

import numpy as np

from tests.bench.run import Case, Measurement, as_avx2, simd_level, time_ms

ON_ONE_CORE = "1 core, single-threaded BLAS"
CPU_TIME = "thread CPU time"


def cpu_ms(fn: Callable[[], object]) -> float:
    """Median thread CPU time of ``fn()``, ms (:func:`tests.bench.run.time_ms`)."""
    return time_ms(fn, repeat=50, warmup=5, clock=time.thread_time_ns)


def _stokes_case(one_pass: bool = True) -> Measurement:
    from fusion.polarization import dop_aop, stokes, stokes_dop_aop

    rng = np.random.default_rng(0)
    images = rng.uniform(0, 255, (4, 576, 720)).astype(np.float32)
    angles = [0.0, 44.9, 90.1, 135.0]
    fn = (lambda: stokes_dop_aop(images, angles)) if one_pass else (
        lambda: dop_aop(stokes(images, angles)))
    how = "stokes_dop_aop" if one_pass else "stokes, then dop_aop"
    return Measurement(cpu_ms(fn), "ms", f"4 x 720x576 float32, {how}, {ON_ONE_CORE}, "
                       f"{CPU_TIME}, {simd_level(numba=True)}")


def _polanalyser_case() -> Measurement:
    """The same figure by polanalyser (Stokes by its pseudo-inverse, its DoLP and AoLP), when it
    is importable (it is not a dependency: e.g. ``pip install --target DIR polanalyser`` and
    DIR on PYTHONPATH)."""
    try:
        import polanalyser as pa
    except ImportError as e:
        return Measurement(float("nan"), "ms", f"polanalyser not importable ({e})")
    rng = np.random.default_rng(0)
    images = rng.uniform(0, 255, (4, 576, 720)).astype(np.float32)
    angles_rad = np.deg2rad([0.0, 44.9, 90.1, 135.0])

    def run() -> None:
        s = pa.calcLinearStokes(images, angles_rad)
        pa.cvtStokesToDoLP(s)
        pa.cvtStokesToAoLP(s)

    return Measurement(cpu_ms(run), "ms", f"4 x 720x576 float32, {ON_ONE_CORE}, {CPU_TIME}, "
                       f"polanalyser {getattr(pa, '__version__', '')}".rstrip())


_COMPILE_SCRIPT = """
import time
t0 = time.process_time()
from app.warmup import warm_kernels
warm_kernels()
print((time.process_time() - t0) * 1e3)
"""


def _kernel_compile_case(cold: bool) -> Measurement:
    """CPU time of a fresh process's `app.warmup` (the first Stokes + DoP + AoP on every
    exposure dtype and the ML-30S frame decoder): with an empty numba cache (the first run on
    a machine compiles the kernels) or with the cache that run left (every later process loads
    them)."""
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        runs = [subprocess.run([sys.executable, "-c", _COMPILE_SCRIPT], env=env, check=True,
                               capture_output=True, text=True) for _ in range(1 if cold else 4)]
    ms = float(runs[0].stdout) if cold else min(float(r.stdout) for r in runs[1:])
    what = "empty numba cache: compiles" if cold else "numba cache filled: loads"
    return Measurement(ms, "ms", f"process CPU time, import + first calls, {what}")


def _atan2_case(which: str) -> Measurement:
    from fusion.fastmath import atan2

    rng = np.random.default_rng(0)
    y, x = rng.normal(size=(2, 576, 720)).astype(np.float32)
    out = np.empty_like(y)
    fn = (lambda: atan2(y, x, out=out)) if which == "fusion" else (
        lambda: np.arctan2(y, x, out=out))
    median = cpu_ms(fn)
    return Measurement(median, "ms", f"720x576 float32, {ON_ONE_CORE}, {CPU_TIME}, "
                       f"{simd_level()}")


def _stokes_u8_case() -> Measurement:
    from fusion.polarization import stokes_dop_aop

    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (4, 576, 720), dtype=np.uint8)
    angles = [0.0, 45.0, 90.0, 135.0]
    median = cpu_ms(lambda: stokes_dop_aop(images, angles))
    return Measurement(median, "ms",
                       f"4 x 720x576 uint8 + saturation mask, {ON_ONE_CORE}, {CPU_TIME}")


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
        Case("stokes+dop+aop 4x720x576 float32 (two calls)",
             functools.partial(_stokes_case, False)),
        Case("stokes+dop+aop 4x720x576 uint8", _stokes_u8_case),
        Case("stokes+dop+aop 4x720x576 float32 (polanalyser, for comparison)",
             _polanalyser_case),
        Case("stokes+dop+aop 4x720x576 float32 as on AVX2",
             functools.partial(as_avx2, __name__, "_stokes_case")),
        Case("stokes+dop+aop 4x720x576 float32 (polanalyser) as on AVX2",
             functools.partial(as_avx2, __name__, "_polanalyser_case")),
        Case("stokes + lidar kernels first run (compile)",
             functools.partial(_kernel_compile_case, True)),
        Case("stokes + lidar kernels later runs (cached)",
             functools.partial(_kernel_compile_case, False)),
        Case("atan2 720x576 float32 (fusion.fastmath)", functools.partial(_atan2_case, "fusion")),
        Case("atan2 720x576 float32 (numpy, for comparison)",
             functools.partial(_atan2_case, "numpy")),
    ]
    for method, k_given in (("dlt", False), ("wls", False), ("pnp-lm", False), ("pnp-lm", True),
                            ("paper-polar", False)):
        label = f"calibrate {method}{' (K given)' if k_given else ''} 200 pairs"
        out.append(Case(label, functools.partial(_calibration_case, method, k_given)))
    return out
