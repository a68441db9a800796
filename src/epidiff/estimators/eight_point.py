"""The ``"8-point"`` estimator: unweighted Hartley-normalised 8-point on all correspondences.

The non-robust reference that learned weighting must beat (H&Z Alg. 11.1, then the chirality test).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.epipolar import normalize_with_K
from ..geometry.solvers import recover_pose, weighted_eight_point
from .base import CheckedEstimator, EstimatorResult, register_estimator

__all__ = ["EightPointConfig", "EightPointEstimator"]


@dataclass(frozen=True)
class EightPointConfig:
    """Configuration of the unweighted least-squares 8-point reference (no robustness)."""

    min_flow_px: float = 0.3  #: median flow below this: zero motion, flagged failure


@register_estimator("8-point")
class EightPointEstimator(CheckedEstimator):
    """Unweighted Hartley-normalised 8-point on ALL correspondences (H&Z Alg. 11.1), then the
    chirality test: the non-robust reference that learned weighting must beat."""

    name = "8-point"
    config_cls: type = EightPointConfig
    min_points = 8
    input_name = "8-point"

    def __init__(self, cfg: EightPointConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else EightPointConfig()

    def solve(
        self, a: np.ndarray, b: np.ndarray, Km: np.ndarray, image_size_hw: tuple[int, int] | None
    ) -> EstimatorResult:
        """The 8-point on all correspondences, then the chirality test; every one counts as an inlier."""
        E = weighted_eight_point(a, b, None, Km, Km)
        if not np.all(np.isfinite(E)):
            return EstimatorResult.failure(len(a), "8-point: non-finite essential matrix")
        R, t, n_front = recover_pose(E, normalize_with_K(a, Km), normalize_with_K(b, Km))
        if n_front == 0:
            return EstimatorResult.failure(len(a), "8-point: no decomposition puts points in front of both cameras")
        return EstimatorResult(
            E=E, R=R, t=t, inliers=np.ones(len(a), bool), ok=True, status="ok", n_in_front=int(n_front)
        )
