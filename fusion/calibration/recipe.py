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

    def record(self) -> dict[str, Any]:
        """The CALIB.json document (:func:`fusion.calibration.to_record`)."""
        return to_record(self.calibration, self.metrics, self.heldout, folds=self.folds)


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
