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
