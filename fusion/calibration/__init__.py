"""LiDAR → camera calibration from 2D–3D pairs.

Model: a LiDAR point x (metres, LiDAR frame) is seen at pixel (u, v) with::

    x_cam = R·x + t,      s·[u, v, 1]ᵀ = K·[R | t]·[x, 1]ᵀ = M·[x, 1]ᵀ

(then OpenCV's lens distortion, :mod:`fusion.camera`). M is stored scaled so that its third
row's first three entries have unit norm; its third row then gives the depth in metres.

Methods (``method=``):

``dlt``
    Normalised direct linear transform (Hartley): one SVD for the 11 parameters of M from ≥ 6
    non-coplanar pairs, M decomposed into K (upper triangular), R and t by an RQ decomposition.
    Every pair counts; no outlier rejection (the paper's "original" least squares).
``wls``
    The paper's weighted least squares: the DLT with each pair weighted by wᵢ = 1/σᵢ², then two
    re-weighting passes in which each row is divided by the pair's projective depth (so that the
    algebraic error becomes a pixel error) and the weight becomes 1/(σᵢ² + rᵢ²) with rᵢ the
    previous pass's reprojection error (iteratively re-weighted least squares).
``pnp-lm`` (default)
    The most accurate robust solver here. With known intrinsics: RANSAC PnP (OpenCV, SQPnP) for
    the inliers, then Levenberg–Marquardt refinement of R, t on the inliers with a robust
    (soft-L1) loss on pixel residuals scaled by σᵢ. Without intrinsics: RANSAC over minimal
    6-pair DLTs for the inliers (LO-RANSAC: drawn and scored in batches, each new best
    polished on its inliers before the adaptive stop), ``wls`` on them and RQ decomposition to
    start, then the same robust refinement of fx, fy, cx, cy (zero skew, no distortion), R and
    t. Inliers are re-drawn from all pairs with the refined model (residual ≤ the RANSAC
    threshold).

    Give K. On the bench it comes from chessboard views
    (:func:`fusion.camera.calibrate_chessboard`; ``polarfuse camera intrinsics`` writes the
    K.json that ``polarfuse calibrate --K`` reads; ``--board SESSION…`` takes it from the
    board captures themselves). Without it the principal point trades
    against the pan and tilt of R (a shift of cx looks like a turn about the camera's y
    axis), and that is a limit of the data, not of the solver: for 60 pairs at 1 px over a
    720 × 576 view (10 % outliers, 3–12 m) the Cramér–Rao bound on the rotation error is
    ≈ 0.15° median, and this solver sits on it (0.14°), while with K given the bound and the
    result are ≈ 0.04°. The bound falls as 1/√N: about 130 pairs reach 0.1° without K.
``paper-polar``
    The paper's polarization-augmented mapping M_polar on Fᵢ = [X, Y, Z, DoP, AoP, I, 1]. The
    paper says only that M_polar "contains a depth offset related to polarization". Read here as
    a range correction along each LiDAR ray, linear in the three features::

        x′ = x + (x/|x|)·δr,   δr = c₀ + c_D·DoP + c_A·AoP/180° + c_I·I/255

    which is how a LiDAR's range really errs: time-walk with echo intensity, and bias on glass
    or polarizing (specular) surfaces. Starting from ``pnp-lm``, R, t (and K when not given)
    and the four coefficients are refined together on the inliers; the coefficients carry a
    Gaussian prior of 5 cm (they are seen only through the LiDAR–camera parallax, so a small
    baseline leaves them weakly determined). With the ray direction replaced by the inliers'
    mean direction b̂, the model is the 3 × 7 matrix
    ``M_polar = [M₃ₓ₃ | M₃ₓ₃·b̂·c_D | M₃ₓ₃·b̂·c_A/180 | M₃ₓ₃·b̂·c_I/255 | m₄ + M₃ₓ₃·b̂·c₀]``,
    which is reported; residuals use the exact per-ray model.

With known intrinsics the DLT methods solve M on undistorted pixels and take the pose from
K⁻¹·M (:func:`pose_given_k`); the reported K is the given one.

Modules, one job each: :mod:`~fusion.calibration.model` (the :class:`Calibration` record and how
it maps points), :mod:`~fusion.calibration.dlt` (the algebra of M), :mod:`~fusion.calibration.solve`
and :mod:`~fusion.calibration.refine` (the solvers), :mod:`~fusion.calibration.evaluate`
(metrics, k-fold), :mod:`~fusion.calibration.record` (the CALIB.json document, both ways) and
:mod:`~fusion.calibration.recipe` (calibrate → evaluate → k-fold, as the command line runs it).
"""

from fusion.calibration.dlt import (
    compose,
    decompose,
    dlt,
    normalise_m,
    pose_given_k,
    rotation_angle_deg,
)
from fusion.calibration.evaluate import evaluate, kfold, pair_errors
from fusion.calibration.model import (
    DEFAULT_METHOD,
    METHODS,
    Calibration,
    PointFeatures,
    RangeCorrection,
    range_features,
)
from fusion.calibration.recipe import CalibrationRun, calibrate_and_evaluate
from fusion.calibration.record import read_calibration, to_record
from fusion.calibration.solve import MIN_PAIRS, calibrate, check_pairs
from fusion.metrics import DEFAULT_TAU_PX

__all__ = [
    "DEFAULT_METHOD", "DEFAULT_TAU_PX", "METHODS", "MIN_PAIRS", "Calibration", "CalibrationRun",
    "PointFeatures", "RangeCorrection", "calibrate", "calibrate_and_evaluate", "check_pairs",
    "compose", "decompose", "dlt", "evaluate", "kfold", "normalise_m", "pair_errors",
    "pose_given_k", "range_features", "read_calibration", "rotation_angle_deg", "to_record",
]
