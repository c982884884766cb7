"""``make bench``: run every ``tests/bench/bench_*.py`` and print one table.

Each bench module defines ``cases() -> list[Case]``. A case returns a ``Measurement`` — a median
in some unit and what it ran on — so figures other than wall time (CPU share, frames per second)
fit the same table. Timing runs pinned to one core with single-threaded BLAS/OpenMP unless a case
says otherwise, so the numbers are comparable across machines of different core counts.
"""

from __future__ import annotations

import os

# Before numpy is imported anywhere: one thread, so "on one core" means what it says.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402


@dataclass(frozen=True)
class Measurement:
    median: float
    unit: str
    on: str


@dataclass(frozen=True)
class Case:
    name: str
    run: Callable[[], Measurement]


def time_ms(fn: Callable[[], object], *, repeat: int = 30, warmup: int = 3,
            clock: Callable[[], int] = time.perf_counter_ns) -> float:
    """Median time of ``fn()`` in milliseconds over ``repeat`` calls after ``warmup``: wall time,
    or with ``clock=time.thread_time_ns`` the calling thread's CPU time (which does not count
    waiting for a core that other work holds)."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeat):
        t0 = clock()
        fn()
        samples.append((clock() - t0) / 1e6)
    return statistics.median(samples)


def simd_level(*, numba: bool = False) -> str:
    """The widest x86 SIMD level numpy's own loops run on here (its dispatch: X86_V4 is
    AVX-512, where numpy's float32 arctan2 is vectorised; X86_V3 is AVX2), and with ``numba``
    the CPU numba compiles for."""
    from numpy._core._multiarray_umath import __cpu_features__ as found

    levels = [f"numpy on {name} ({level})" for level, name in
              (("X86_V4", "AVX-512"), ("X86_V3", "AVX2"), ("X86_V2", "SSE4.2")) if found.get(level)]
    other = [k for k in ("ASIMD", "NEON", "VSX") if found.get(k)]
    text = levels[0] if levels else f"numpy on {other[0] if other else 'no SIMD found'}"
    if numba:
        from llvmlite import binding
        from numba.core import config

        text += f", numba for {config.CPU_NAME or binding.get_host_cpu_name()}"
    return text


# What numpy and numba leave out to run as on an x86 machine without AVX-512 (AVX2 only): numpy's
# dispatch stops at X86_V3 (its float32 arctan2 then runs one element at a time), numba compiles
# for Haswell. The caches and memory stay this machine's.
AS_AVX2 = {"NPY_DISABLE_CPU_FEATURES": "X86_V4", "NUMBA_CPU_NAME": "haswell"}

_CASE_SCRIPT = """
import importlib, sys
m = getattr(importlib.import_module(sys.argv[1]), sys.argv[2])()
print(m.median)
print(m.unit)
print(m.on)
"""


def as_avx2(module: str, case: str) -> Measurement:
    """``module.case()`` measured in a fresh process set up by :data:`AS_AVX2` (pinned to this
    process's core), so an AVX-512 host also prints what an AVX2 machine's code paths give."""
    import subprocess

    run = subprocess.run([sys.executable, "-c", _CASE_SCRIPT, module, case], check=True,
                         text=True, capture_output=True, env={**os.environ, **AS_AVX2})
    median, unit, on = run.stdout.strip().splitlines()[-3:]
    return Measurement(float(median), unit,
                       f"{on} (as on AVX2)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-k", default="", help="run only cases whose name contains this")
    args = parser.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    rows: list[tuple[str, str, str, str]] = []
    for path in sorted(Path(__file__).parent.glob("bench_*.py")):
        module = importlib.import_module(f"tests.bench.{path.stem}")
        for case in module.cases():
            if args.k and args.k not in case.name:
                continue
            print(f"running {case.name} ...", file=sys.stderr, flush=True)
            m = case.run()
            rows.append((case.name, f"{m.median:.4g}", m.unit, m.on))
    header = ("figure", "median", "unit", "run on")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(4)]
    line = "  ".join(f"{{:<{w}}}" for w in widths)
    print(line.format(*header))
    print(line.format(*("-" * w for w in widths)))
    for row in rows:
        print(line.format(*row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
