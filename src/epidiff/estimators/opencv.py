"""The ``cv2.findEssentialMat`` estimators: ``"RANSAC"``, ``"MAGSAC++"`` (the paper's Sec. III) and ``"LO-RANSAC"``.

- ``"RANSAC"``: ``cv2.findEssentialMat(method=cv2.RANSAC)`` (Nister five-point + RANSAC).
- ``"MAGSAC++"``: ``cv2.findEssentialMat(method=cv2.USAC_MAGSAC)`` (OpenCV's USAC MAGSAC++).
- ``"LO-RANSAC"``: ``cv2.findEssentialMat(method=cv2.USAC_DEFAULT)`` (OpenCV's USAC LO-RANSAC:
  RANSAC with local optimisation of the best models), a reference row beyond the paper.

All then recover the pose with :func:`epidiff.estimators.base.recover_pose_cv2`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ..config import config_or_default
from .base import CheckedEstimator, EstimatorResult, RobustConfig, recover_pose_cv2, register_estimator

__all__ = [
    "RansacConfig",
    "MagsacPPConfig",
    "LoRansacConfig",
    "RansacEstimator",
    "MagsacPPEstimator",
    "LoRansacEstimator",
]


@dataclass(frozen=True)
class RansacConfig(RobustConfig):
    """OpenCV RANSAC on the five-point solver (``cv2.RANSAC``).

    Attributes:
        prob: required confidence.
        threshold_px: maximum point-to-epipolar-line distance of an inlier, pixels.
        max_iters: iteration limit.
        min_flow_px: below this median flow ``|x1 - x0|`` (px) the pair is degenerate (ok=False).
    """


@dataclass(frozen=True)
class MagsacPPConfig(RobustConfig):
    """OpenCV USAC MAGSAC++ (``cv2.USAC_MAGSAC``).

    Attributes:
        prob: required confidence.
        threshold_px: OpenCV's threshold (maximum noise scale of MAGSAC++), pixels.
        max_iters: iteration limit.
        min_flow_px: below this median flow (px) the pair is degenerate (ok=False).
    """


@dataclass(frozen=True)
class LoRansacConfig(RobustConfig):
    """OpenCV USAC LO-RANSAC (``cv2.USAC_DEFAULT``).

    Attributes:
        prob: required confidence.
        threshold_px: maximum point-to-epipolar-line distance of an inlier, pixels (settable
            from notebooks 05 / 06: ``part_options: {LO-RANSAC: {threshold_px: ...}}``).
        max_iters: iteration limit.
        min_flow_px: below this median flow (px) the pair is degenerate (ok=False).
    """


class _OpenCVEssential(CheckedEstimator):
    """Shared body of the two ``cv2.findEssentialMat`` estimators."""

    name = ""
    method = 0
    config_cls: type = RansacConfig

    def __init__(self, cfg: Any = None) -> None:
        self.cfg = config_or_default(cfg, self.config_cls, type(self).__name__)

    def solve(
        self, a: np.ndarray, b: np.ndarray, Km: np.ndarray, image_size_hw: tuple[int, int] | None
    ) -> EstimatorResult:
        """``cv2.findEssentialMat`` then the shared pose recovery; ``image_size_hw`` is unused by OpenCV."""
        try:
            E, mask = cv2.findEssentialMat(
                a, b, Km, method=self.method, prob=self.cfg.prob,
                threshold=self.cfg.threshold_px, maxIters=self.cfg.max_iters,
            )  # fmt: skip
        except cv2.error as exc:
            return EstimatorResult.failure(len(a), f"{self.name}: cv2.findEssentialMat failed: {exc}")
        if E is None or mask is None or np.size(E) == 0:
            return EstimatorResult.failure(len(a), f"{self.name}: no essential matrix found")
        inl = np.asarray(mask).reshape(-1).astype(bool)
        return recover_pose_cv2(E, a, b, Km, inl, self.cfg.threshold_px)


@register_estimator("RANSAC")
class RansacEstimator(_OpenCVEssential):
    """``cv2.findEssentialMat(method=cv2.RANSAC)`` + ``cv2.recoverPose``."""

    name = "RANSAC"
    method = cv2.RANSAC
    config_cls = RansacConfig


@register_estimator("MAGSAC++")
class MagsacPPEstimator(_OpenCVEssential):
    """``cv2.findEssentialMat(method=cv2.USAC_MAGSAC)`` (MAGSAC++) + ``cv2.recoverPose``."""

    name = "MAGSAC++"
    method = cv2.USAC_MAGSAC
    config_cls = MagsacPPConfig


@register_estimator("LO-RANSAC")
class LoRansacEstimator(_OpenCVEssential):
    """``cv2.findEssentialMat(method=cv2.USAC_DEFAULT)`` (LO-RANSAC) + ``cv2.recoverPose``."""

    name = "LO-RANSAC"
    method = cv2.USAC_DEFAULT
    config_cls = LoRansacConfig
