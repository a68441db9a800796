"""Robust relative-pose estimators: the OpenCV ones, MAGSAC and the 8-point reference (the paper's Sec. III).

- :mod:`epidiff.estimators.base`: result type, protocol, input checks, shared pose recovery, registry.
- :mod:`epidiff.estimators.opencv`: the ``cv2.findEssentialMat`` estimators (``"RANSAC"``, ``"MAGSAC++"``, ...).
- :mod:`epidiff.estimators.magsac`: ``"MAGSAC"`` (``pymagsac``, original MAGSAC).
- :mod:`epidiff.estimators.eight_point`: ``"8-point"`` (unweighted, non-robust).
- :mod:`epidiff.estimators.learned`: ``"GraphDiffSVD"``, ``"DSAC"``, ``"DFM"`` (trained networks); not
  imported here, importing that package registers them.

Importing this package registers the classic estimators in :data:`ESTIMATORS`.
"""

from .base import (
    ESTIMATORS,
    MIN_POINTS,
    CheckedEstimator,
    Estimator,
    EstimatorResult,
    check_correspondences,
    RobustConfig,
    checked_input,
    make_estimator,
    precheck_motion,
    recover_pose_cv2,
    register_estimator,
)

# registration order = the order of ESTIMATORS: the OpenCV ones, MAGSAC, 8-point
from .opencv import MagsacPPConfig, MagsacPPEstimator, RansacConfig, RansacEstimator
from .magsac import MagsacConfig, MagsacEstimator
from .eight_point import EightPointConfig, EightPointEstimator

__all__ = [
    "EstimatorResult",
    "Estimator",
    "RansacConfig",
    "MagsacPPConfig",
    "MagsacConfig",
    "RansacEstimator",
    "MagsacPPEstimator",
    "MagsacEstimator",
    "ESTIMATORS",
    "register_estimator",
    "make_estimator",
    "recover_pose_cv2",
    "check_correspondences",
    "precheck_motion",
    "checked_input",
    "RobustConfig",
    "CheckedEstimator",
    "EightPointConfig",
    "EightPointEstimator",
    "MIN_POINTS",
]
