"""Calibrate → evaluate on all pairs → k-fold held out: the sequence ``polarfuse calibrate``, the
demo and the GUI run, in one place."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from fusion.calibration.evaluate import evaluate, kfold
from fusion.calibration.model import DEFAULT_METHOD, Calibration
from fusion.calibration.record import to_record
from fusion.calibration.solve import calibrate
from fusion.camera import Camera
from fusion.metrics import DEFAULT_TAU_PX, MatchMetrics
from fusion.pairs import Pairs

log = logging.getLogger(__name__)

# A calibration is "poor" when the share of pairs it matches (all pairs, or held out) or the
# share it keeps as inliers falls below this: most pairs are then not explained by the fit (a
# mirrored axis, wrong units, pairs from another rig), whatever its residuals on the rest.
MIN_GOOD_RATE = 0.5


@dataclass(frozen=True)
class Quality:
    """How far a calibration can be trusted.

    grade : "good", or "poor" when any rate is below ``min_rate`` (``reasons`` says which).
    matching_rate, heldout_rate (None without k-fold), inlier_fraction : the rates judged.
    """

    grade: str
    min_rate: float
    matching_rate: float
    heldout_rate: float | None
    inlier_fraction: float
    reasons: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"grade": self.grade, "min_rate": self.min_rate,
                "matching_rate": self.matching_rate, "heldout_rate": self.heldout_rate,
                "inlier_fraction": self.inlier_fraction, "reasons": list(self.reasons)}


@dataclass(frozen=True)
class CalibrationRun:
    """A calibration with its scores.

    calibration : the fit on all pairs.
    metrics : the paper's matching rate and errors of that fit on all pairs.
    heldout : k-fold held-out metrics, or None when the pairs are too few (``heldout_note``
        says why).
    folds : the k of the k-fold.
    """

    calibration: Calibration
    metrics: MatchMetrics
    heldout: MatchMetrics | None
    heldout_note: str | None
    folds: int

    @property
    def quality(self) -> Quality:
        """:class:`Quality` against :data:`MIN_GOOD_RATE`."""
        inl = self.calibration.inliers
        rates = {
            "matching rate": self.metrics.matching_rate,
            "held-out matching rate": None if self.heldout is None else self.heldout.matching_rate,
            "inlier share": float(inl.mean()) if inl.size else 0.0,
        }
        reasons = tuple(f"{name} {rate:.1%} < {MIN_GOOD_RATE:.0%}" for name, rate in rates.items()
                        if rate is not None and not rate >= MIN_GOOD_RATE)
        return Quality("poor" if reasons else "good", MIN_GOOD_RATE, self.metrics.matching_rate,
                       rates["held-out matching rate"], rates["inlier share"] or 0.0, reasons)

    def record(self) -> dict[str, Any]:
        """The CALIB.json document (:func:`fusion.calibration.to_record`) with its ``quality``."""
        doc = to_record(self.calibration, self.metrics, self.heldout, folds=self.folds)
        doc["quality"] = self.quality.to_dict()
        return doc


def calibrate_and_evaluate(
    pairs: Pairs,
    *,
    method: str = DEFAULT_METHOD,
    camera: Camera | None = None,
    seed: int = 0,
    ransac_sigmas: float = 4.0,
    tau_px: float = DEFAULT_TAU_PX,
    folds: int = 5,
) -> CalibrationRun:
    """Fit ``pairs`` (:func:`fusion.calibration.calibrate`), score the fit on them, and score
    ``folds``-fold held out with the same options; too few pairs for the folds leave
    ``heldout`` None with the reason in ``heldout_note`` (logged as a warning)."""
    cal = calibrate(pairs, method=method, camera=camera, seed=seed, ransac_sigmas=ransac_sigmas)
    metrics = evaluate(cal, pairs, tau_px=tau_px)
    note = None
    try:
        heldout: MatchMetrics | None = kfold(pairs, method=method, camera=camera, folds=folds,
                                             seed=seed, tau_px=tau_px,
                                             ransac_sigmas=ransac_sigmas)
    except ValueError as exc:
        log.warning("no held-out evaluation: %s", exc)
        heldout, note = None, str(exc)
    return CalibrationRun(cal, metrics, heldout, note, folds)
