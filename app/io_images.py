"""The image files of the command line: single-channel images read, arrays written as ``.npy``
and as pseudo-colour PNGs, every output through the atomic writer (a full disk leaves nothing
half-written under the final name).

OpenCV does the decoding: 8- and 16-bit PNG, TIFF (including 32-bit float), JPEG, BMP.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from drivers.fileio import atomic_write, atomic_write_bytes

log = logging.getLogger(__name__)


def read_gray(path: str | Path) -> np.ndarray:
    """One single-channel image as stored (uint8, uint16 or float32), shape (H, W).

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file when it
    cannot be decoded or has several channels (a colour image is not an analyzer exposure).
    """
    import cv2

    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{p}: is a folder, not an image file")
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    image = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{p}: not an image OpenCV can read")
    if image.ndim == 3:
        if image.shape[2] == 1:
            image = image[:, :, 0]
        elif (image[:, :, 1:] == image[:, :, :1]).all():
            # Grey stored as RGB(A)-identical channels: take one.
            image = image[:, :, 0]
        else:
            raise ValueError(f"{p}: expected a single-channel image, got {image.shape[2]} channels")
    if image.dtype not in (np.uint8, np.uint16, np.float32):
        raise ValueError(f"{p}: unsupported pixel type {image.dtype} (8/16-bit or float32)")
    return np.ascontiguousarray(image)


def _write_png(path: Path, bgr: np.ndarray) -> None:
    import cv2

    ok, data = cv2.imencode(".png", bgr)
    if not ok:
        raise ValueError(f"{path}: could not encode PNG")
    atomic_write_bytes(path, data.tobytes())


def write_npy(path: str | Path, array: np.ndarray) -> None:
    """Write ``array`` as a ``.npy`` file through the atomic writer."""
    atomic_write(path, lambda f: np.save(f, array))


def write_scalar_png(
    path: str | Path,
    values: np.ndarray,
    *,
    lo: float | None = None,
    hi: float | None = None,
    colormap: str = "viridis",
) -> None:
    """Write a float image as pseudo-colour; NaN pixels are black.

    Parameters
    ----------
    values : ndarray (H, W), float
    lo, hi : the values mapped to the ends of the colour map (default: 1st and 99th percentile)
    colormap : {"viridis", "twilight", "gray"}; ``twilight`` is cyclic, for angles.
    """
    import cv2

    maps = {"viridis": cv2.COLORMAP_VIRIDIS, "twilight": cv2.COLORMAP_TWILIGHT, "gray": None}
    if colormap not in maps:
        raise ValueError(f"colormap must be one of {sorted(maps)}, got {colormap!r}")
    v = np.asarray(values, dtype=np.float32)
    finite = np.isfinite(v)
    if lo is None or hi is None:
        if finite.any():
            p1, p99 = np.percentile(v[finite], [1, 99])
        else:
            p1, p99 = 0.0, 1.0
        lo = float(p1) if lo is None else lo
        hi = float(p99) if hi is None else hi
    span = hi - lo if hi > lo else 1.0
    scaled = np.clip((np.where(finite, v, lo) - lo) / span, 0.0, 1.0)
    u8 = (scaled * 255.0 + 0.5).astype(np.uint8)
    cmap = maps[colormap]
    bgr = cv2.cvtColor(u8, cv2.COLOR_GRAY2BGR) if cmap is None else cv2.applyColorMap(u8, cmap)
    bgr[~finite] = 0
    _write_png(Path(path), bgr)
