"""Compile (or load from numba's on-disk cache) every compiled kernel the app runs.

The Stokes/DoP/AoP kernels (``fusion.fastmath``) and the ML-30S decoder
(``drivers.ml30s.fastdecode``) are compiled on a machine's first use, which costs several
seconds of CPU. A live LiDAR receiver that compiles while packets arrive loses them, and a
window that compiles on its first capture freezes, so the install step (``make``) runs this
once and the GUI runs it on a worker at start. Later runs only load the cached code.

Run as ``python -m app.warmup``; prints the CPU seconds spent.
"""

from __future__ import annotations

import logging
import time

import numpy as np

log = logging.getLogger(__name__)

# Every dtype a session's exposures come in: float32 averages, 8/16-bit raw frames.
_EXPOSURE_DTYPES = (np.float32, np.float64, np.uint8, np.uint16)


def warm_kernels() -> float:
    """Compile or load every kernel; return the process CPU time it took, in seconds."""
    from drivers.ml30s.fastdecode import ready
    from fusion.polarization import dop_aop, mean_frames, stokes, stokes_dop_aop

    t0_s = time.process_time()
    angles = [0.0, 45.0, 90.0, 135.0]
    for dtype in _EXPOSURE_DTYPES:
        images = np.ones((4, 8, 8), dtype)
        dop_aop(stokes(images, angles))
        stokes_dop_aop(images, angles)
        mean_frames(images)
    ready()
    cpu_s = time.process_time() - t0_s
    log.info("compiled kernels ready in %.1f s of CPU", cpu_s)
    return cpu_s


def main() -> int:
    print(f"compiled kernels ready ({warm_kernels():.1f} s of CPU)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
