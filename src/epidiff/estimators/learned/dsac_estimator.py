"""Estimator ``"DSAC"``: a trained :class:`epidiff.models.dsac.DSAC` behind the Estimator protocol.

The model gives E (its arg-max hypothesis refined on its soft inliers); the pose comes from the
same recovery as every other row (``epidiff.estimators.recover_pose_cv2``: ``cv2.recoverPose``
on the estimator's inliers, four solutions plus chirality). Degenerate input (fewer than 8
correspondences, non-finite points, zero motion, all learned weights ~0, too few soft inliers,
a solver failure) gives ``ok=False`` with a status, never NaN or an exception; malformed arguments (shapes, K) raise.
Hypothesis sampling uses a generator seeded with ``seed``: the same input gives the same result.

The checkpoint loading, input checks, guarded network call and pose finishing it shares with ``"DFM"`` are in
:mod:`epidiff.estimators.learned.baseline`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from epidiff.checks import is_int
from epidiff.errors import ConfigError
from epidiff.models.dsac import DSAC

from ..base import EstimatorResult
from .baseline import BaselineEstimator, BaselineEstimatorConfig, baseline_estimator, finish, to_batch

__all__ = ["BaselineEstimatorConfig", "DSACEstimatorConfig", "DSACEstimator", "to_batch"]


@dataclass(frozen=True)
class DSACEstimatorConfig(BaselineEstimatorConfig):
    """Configuration of the ``"DSAC"`` estimator.

    Attributes:
        checkpoint: checkpoint holding a ``"dsac"`` model (task ``"dsac"``; required).
        device: torch device of the model (``"cpu"``, ``"cuda"``).
        hypotheses: H at inference; None = the checkpoint's ``hypotheses_eval``.
        seed: seed of the hypothesis sampling (per call, so results are reproducible).
        min_flow_px: below this median flow (px) the pair is degenerate (ok=False).
    """

    hypotheses: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.hypotheses is not None and (not is_int(self.hypotheses) or self.hypotheses < 1):
            raise ConfigError(
                f"DSACEstimatorConfig.hypotheses: expected None or an integer >= 1, got {self.hypotheses!r}"
            )


@baseline_estimator("DSAC", model_name="dsac", param="dsac_ckpt")
class DSACEstimator(BaselineEstimator):
    """Trained DSAC (see the module docstring)."""

    config_cls = DSACEstimatorConfig
    override_fields = ("seed",)
    model: DSAC

    def run(self, x0: torch.Tensor, x1: torch.Tensor, K: torch.Tensor, mask: torch.Tensor) -> dict:
        """The network with its hypothesis sampling seeded by ``cfg.seed`` and ``cfg.hypotheses``."""
        g = torch.Generator(device=self.device).manual_seed(self.cfg.seed)
        return self.model(x0, x1, K, mask, generator=g, hypotheses=self.cfg.hypotheses)

    def judge(self, out: dict, a: np.ndarray, b: np.ndarray, Km: np.ndarray) -> EstimatorResult:
        """The refined E and its soft inliers, then :func:`~epidiff.estimators.learned.baseline.finish`."""
        w_max = float(out["w"][0].max())
        if not np.isfinite(w_max) or w_max < 1e-6:
            return EstimatorResult.failure(len(a), f"DSAC: degenerate: all learned weights ~0 (max {w_max:.3g})")
        soft = out["soft_inliers"][0].cpu().numpy()
        if not np.isfinite(soft).all() or soft.sum() < self.model.cfg.min_soft_inliers:
            return EstimatorResult.failure(
                len(a),
                f"DSAC: degenerate: {float(np.nansum(soft)):.3g} soft inliers (< {self.model.cfg.min_soft_inliers:g})",
            )
        E = out["E"][0].cpu().numpy()
        return finish("DSAC", E, a, b, Km, soft > 0.5, self.model.cfg.inlier_px)
