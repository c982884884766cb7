"""CALIB.json: the document a calibration is written as, and its reader.

The writer (:func:`to_record`) gives every key of the command-line contract; the reader
(:func:`read_calibration`) needs only ``K``, ``dist``, ``R``, ``t`` and ``size`` — ``method``,
``M``, ``K_given``, ``residuals_px``, ``inliers``, ``range_correction``/``M_polar`` and
``metrics`` are optional — so a calibration made elsewhere can be given by hand.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fusion.calibration.dlt import compose
from fusion.calibration.model import Calibration, RangeCorrection
from fusion.camera import Camera
from fusion.metrics import MatchMetrics

_METRIC_KEYS = ("matching_rate", "tau_px", "e_avg_px", "e_max_px", "e_avg_mm", "e_max_mm")
_RC_KEYS = ("offset_m", "per_dop_m", "per_aop_m", "per_intensity_m")
# A rotation read back must be one: RᵀR = I and det R = +1 to this tolerance (JSON keeps 17
# significant digits, so a written R passes by many orders of magnitude).
_ROTATION_TOL = 1e-6


def to_record(
    calib: Calibration,
    metrics: MatchMetrics,
    heldout: MatchMetrics | None,
    *,
    size: tuple[int, int] | None = None,
    folds: int = 5,
) -> dict[str, Any]:
    """The CALIB.json document (keys as the command-line contract states), plain lists and floats.

    ``folds`` is recorded with the held-out block: the number :func:`kfold` was run with.
    ``size`` defaults to the calibration's own.
    """
    m: dict[str, Any] = {k: getattr(metrics, k) for k in _METRIC_KEYS}
    m["n"] = metrics.n
    m["heldout"] = None if heldout is None else {
        **{k: getattr(heldout, k) for k in _METRIC_KEYS}, "n": heldout.n, "folds": folds
    }
    doc: dict[str, Any] = {
        "K": calib.K.tolist(),
        "dist": calib.dist.tolist(),
        "R": calib.R.tolist(),
        "t": calib.t.tolist(),
        "M": calib.M.tolist(),
        "method": calib.method,
        "K_given": calib.K_given,
        "residuals_px": calib.residuals_px.tolist(),
        "inliers": [bool(b) for b in calib.inliers],
        "metrics": m,
    }
    size = calib.size if size is None else size
    if size is not None:
        doc["size"] = list(size)
    if calib.range_correction is not None and calib.M_polar is not None:
        rc = calib.range_correction
        doc["range_correction"] = {
            **{k: getattr(rc, k) for k in _RC_KEYS},
            "features": "dr = offset_m + per_dop_m*dop + per_aop_m*aop/180 + per_intensity_m*I/255",
        }
        doc["M_polar"] = calib.M_polar.tolist()
    return doc


def _matrix(doc: dict[str, Any], key: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(doc[key], dtype=np.float64)
    except KeyError:
        raise ValueError(f"{key!r}: missing (a calibration needs K, dist, R, t and size)") from None
    except (TypeError, ValueError):
        raise ValueError(f"{key!r}: not an array of numbers") from None
    if a.shape != shape:
        raise ValueError(f"{key!r}: shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{key!r}: non-finite values")
    return a


def _size(doc: dict[str, Any]) -> tuple[int, int]:
    size = doc.get("size")
    if size is None:
        raise ValueError("'size': missing (a calibration needs K, dist, R, t and size)")
    if not (isinstance(size, list) and len(size) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in size)):
        raise ValueError(f"'size': must be [width, height] in pixels, got {size!r}")
    return int(size[0]), int(size[1])


def read_calibration(doc: dict[str, Any]) -> Calibration:
    """A :class:`Calibration` from a CALIB.json document (:func:`to_record`'s, or a minimal one).

    Parameters
    ----------
    doc : dict with ``K`` (3 × 3, pixels), ``dist`` (up to 5: k1, k2, p1, p2, k3), ``R``
        (3 × 3 rotation, LiDAR → camera), ``t`` (3, metres) and ``size`` ([width, height],
        pixels); optional ``method`` (default "given"), ``M`` (recomputed from K, R, t when
        absent), ``K_given``, ``residuals_px`` and ``inliers`` (default empty), and for
        paper-polar ``range_correction`` (its four coefficients) with ``M_polar`` (3 × 7).

    Raises
    ------
    ValueError naming the key: a missing or malformed key, an R that is not a rotation, a K
    that is not an intrinsic matrix (:class:`fusion.camera.Camera`).
    """
    if not isinstance(doc, dict):
        raise ValueError(f"a calibration document is a JSON object, got {type(doc).__name__}")
    try:
        dist = np.asarray(doc.get("dist", []), dtype=np.float64).ravel()
        camera = Camera(K=_matrix(doc, "K", (3, 3)), dist=dist, size=_size(doc))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"'K'/'dist': {exc}") from None
    r = _matrix(doc, "R", (3, 3))
    if (np.abs(r.T @ r - np.eye(3)).max() > _ROTATION_TOL
            or abs(np.linalg.det(r) - 1.0) > _ROTATION_TOL):
        raise ValueError("'R': not a rotation (RᵀR ≠ I or det R ≠ +1)")
    t = _matrix(doc, "t", (3,))
    m = _matrix(doc, "M", (3, 4)) if "M" in doc else compose(camera.K, r, t)
    residuals = np.asarray(doc.get("residuals_px", []), dtype=np.float64).ravel()
    inliers = np.asarray(doc.get("inliers", []), dtype=bool).ravel()
    rc = m_polar = None
    if doc.get("range_correction") is not None:
        block = doc["range_correction"]
        try:
            rc = RangeCorrection(*(float(block[k]) for k in _RC_KEYS))
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"'range_correction': needs numbers {', '.join(_RC_KEYS)}") from None
        m_polar = _matrix(doc, "M_polar", (3, 7)) if "M_polar" in doc else None
    return Calibration(
        K=camera.K, dist=camera.dist, R=r, t=t, M=m,
        method=str(doc.get("method", "given")),
        residuals_px=residuals, inliers=inliers, K_given=bool(doc.get("K_given", False)),
        range_correction=rc, M_polar=m_polar, size=camera.size,
    )
