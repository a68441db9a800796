"""Estimator ``"DFM"``: a trained Deep Fundamental Matrix (:mod:`epidiff.models.dfm`).

Of the model's D iterations (learned IRLS on the weighted 8-point), the E with the most inliers
is the estimate (the later one on a tie), its inliers the correspondences with Sampson distance
below ``inlier_px^2`` under it; the pose comes from the shared recovery
(``epidiff.estimators.recover_pose_cv2``). The paper's DFM returns the last iteration: with the
briefly trained default checkpoint the iterations are not monotone (one pair of the rendered
KITTI-layout seq 09 went from 321 inliers at the first iteration to 1 at the last), and the
selection never gives fewer inliers than the last iteration. Degenerate input (fewer than 8
correspondences, zero motion, fewer than 8 correspondences whose weight at the selected
iteration is at least ``weight_floor``, e.g. all weights ~0, a solver failure) gives
``ok=False`` with a status.
Deterministic (no sampling).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from epidiff.checks import is_number
from epidiff.errors import ConfigError
from epidiff.models.dfm import DeepFundamentalMatrix, weighted_count

from ..base import EstimatorResult
from .baseline import BaselineEstimator, BaselineEstimatorConfig, baseline_estimator, finish

__all__ = ["DFMEstimatorConfig", "DFMEstimator"]


@dataclass(frozen=True)
class DFMEstimatorConfig(BaselineEstimatorConfig):
    """Configuration of the ``"DFM"`` estimator.

    Attributes:
        checkpoint: checkpoint holding a ``"dfm"`` model (task ``"dfm"``; required).
        device: torch device of the model.
        inlier_px: None = the checkpoint's ``inlier_px``; else the Sampson inlier threshold (px).
        min_flow_px: below this median flow (px) the pair is degenerate (ok=False).
    """

    inlier_px: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.inlier_px is not None:
            if not is_number(self.inlier_px) or self.inlier_px <= 0:
                raise ConfigError(
                    f"DFMEstimatorConfig.inlier_px: expected None or a number > 0, got {self.inlier_px!r}"
                )
            object.__setattr__(self, "inlier_px", float(self.inlier_px))  # a Python float, as DFMConfig takes it


@baseline_estimator("DFM", model_name="dfm")
class DFMEstimator(BaselineEstimator):
    """Trained Deep Fundamental Matrix (see the module docstring)."""

    config_cls = DFMEstimatorConfig
    override_fields = ("inlier_px",)
    model: DeepFundamentalMatrix

    def judge(self, out: dict, a: np.ndarray, b: np.ndarray, Km: np.ndarray) -> EstimatorResult:
        """The E and inliers of the iteration with the most inliers, then
        :func:`~epidiff.estimators.learned.baseline.finish`."""
        c = self.model.cfg
        inliers = (out["residual"][:, 0] < c.inlier_px**2).cpu().numpy()  # (D, N)
        counts = inliers.sum(1)
        d = len(counts) - 1 - int(np.argmax(counts[::-1]))  # the later iteration on a tie
        n_w = int(weighted_count(out["w"][d], c.weight_floor)[0])
        if n_w < 8:
            return EstimatorResult.failure(
                len(a), f"DFM: degenerate weighting: {n_w} correspondences with weight >= {c.weight_floor:g} (< 8)"
            )
        return finish("DFM", out["E"][d, 0].cpu().numpy(), a, b, Km, inliers[d], c.inlier_px)
