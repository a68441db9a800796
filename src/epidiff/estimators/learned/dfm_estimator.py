"""Estimator ``"DFM"``: a trained Deep Fundamental Matrix (:mod:`epidiff.models.dfm`).

Of the model's D iterations (learned IRLS on the weighted 8-point), the estimate is the E
selected by the checkpoint's ``select_iteration``: ``"most_inliers"`` (default) the one with the
most inliers (the later one on a tie), ``"last"`` the last one (the published DFM); its inliers
are the correspondences with Sampson distance below ``inlier_px^2`` under it, and the pose
comes from the shared recovery (``epidiff.estimators.recover_pose_cv2``). Why most inliers:
with the briefly trained default checkpoint the iterations are not monotone (one pair of the
rendered KITTI-layout seq 09 went from 321 inliers at the first iteration to 1 at the last),
and that selection never gives fewer inliers than the last iteration. The checkpoint's (or the
configuration's) ``polish_irls_steps`` and ``polish_lm_evals`` then polish that E (reweighted
8-point solves, then a robust fit on the essential manifold; :class:`~epidiff.models.dfm.DFMConfig`)
and its inliers are those under the polished E. Degenerate input (fewer than 8
correspondences, zero motion, fewer than 8 correspondences whose weight at the selected
iteration is at least ``weight_floor``, e.g. all weights ~0, a solver failure) gives
``ok=False`` with a status.
Deterministic (no sampling).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from epidiff.checks import check_int, is_number
from epidiff.errors import ConfigError
from epidiff.geometry.refine import refine_essential
from epidiff.models.dfm import DeepFundamentalMatrix, pixel_sampson, weighted_count
from epidiff.models.graph_svd.config import GraphSVDConfig
from epidiff.models.graph_svd.solver import reweighted_essential

from ..base import EstimatorResult
from .baseline import BaselineEstimator, BaselineEstimatorConfig, baseline_estimator, finish

__all__ = ["DFMEstimatorConfig", "DFMEstimator"]

#: Truncation (px^2) of the Sampson distances in the score that keeps an IRLS step (GraphDiffSVD's).
POLISH_CLAMP_PX2 = GraphSVDConfig.sampson_clamp_px2


@dataclass(frozen=True)
class DFMEstimatorConfig(BaselineEstimatorConfig):
    """Configuration of the ``"DFM"`` estimator.

    Attributes:
        checkpoint: checkpoint holding a ``"dfm"`` model (task ``"dfm"``; required).
        device: torch device of the model.
        inlier_px: None = the checkpoint's ``inlier_px``; else the Sampson inlier threshold (px).
        polish_irls_steps, polish_lm_evals: None = the checkpoint's; else the polish of the
            selected E (integers >= 0, 0 = none; :class:`~epidiff.models.dfm.DFMConfig`).
        min_flow_px: below this median flow (px) the pair is degenerate (ok=False).
    """

    inlier_px: float | None = None
    polish_irls_steps: int | None = None
    polish_lm_evals: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in ("polish_irls_steps", "polish_lm_evals"):
            if getattr(self, f) is not None:
                check_int(f"DFMEstimatorConfig.{f}", getattr(self, f), 0)
        if self.inlier_px is not None:
            if not is_number(self.inlier_px) or self.inlier_px <= 0:
                raise ConfigError(
                    f"DFMEstimatorConfig.inlier_px: expected None or a number > 0, got {self.inlier_px!r}"
                )
            object.__setattr__(self, "inlier_px", float(self.inlier_px))  # a Python float, as DFMConfig takes it


@baseline_estimator("DFM", model_name="dfm", param="dfm_ckpt")
class DFMEstimator(BaselineEstimator):
    """Trained Deep Fundamental Matrix (see the module docstring)."""

    config_cls = DFMEstimatorConfig
    override_fields = ("inlier_px", "polish_irls_steps", "polish_lm_evals")
    model: DeepFundamentalMatrix

    def judge(self, out: dict, a: np.ndarray, b: np.ndarray, Km: np.ndarray) -> EstimatorResult:
        """The E of the selected iteration (``select_iteration``), polished (:meth:`polish`), its
        inliers, then :func:`~epidiff.estimators.learned.baseline.finish`."""
        c = self.model.cfg
        inliers = (out["residual"][:, 0] < c.inlier_px**2).cpu().numpy()  # (D, N)
        counts = inliers.sum(1)
        if c.select_iteration == "last":
            d = len(counts) - 1
        else:
            d = len(counts) - 1 - int(np.argmax(counts[::-1]))  # the later iteration on a tie
        n_w = int(weighted_count(out["w"][d], c.weight_floor)[0])
        if n_w < 8:
            return EstimatorResult.failure(
                len(a), f"DFM: degenerate weighting: {n_w} correspondences with weight >= {c.weight_floor:g} (< 8)"
            )
        E, inl = out["E"][d, 0].cpu().numpy(), inliers[d]
        if (c.polish_irls_steps or c.polish_lm_evals) and np.isfinite(E).all():  # else finish() says non-finite
            E, inl = self.polish(E, out["w"][d, 0].cpu().numpy(), a, b, Km)
        return finish("DFM", E, a, b, Km, inl, c.inlier_px)

    def polish(
        self, E: np.ndarray, w: np.ndarray, a: np.ndarray, b: np.ndarray, Km: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``E`` after the configured reweighted 8-point steps and manifold fit (the network's
        weights ``w`` as priors, scaled to a maximum of 1) and its inliers."""
        c = self.model.cfg
        w = w / max(float(w.max()), 1e-300)
        t = lambda v: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float64))[None]  # noqa: E731
        x0, x1, K = t(a), t(b), t(Km)
        if c.polish_irls_steps:
            mask = torch.ones(1, len(a), dtype=torch.bool)
            E = reweighted_essential(
                t(E), x0, x1, K, t(w), mask, c.polish_irls_steps, c.polish_sigma_px, POLISH_CLAMP_PX2
            )[0].numpy()
        if c.polish_lm_evals:
            E = refine_essential(E, a, b, Km, w, c.polish_sigma_px, c.polish_lm_evals)
        return E, (pixel_sampson(x0, x1, t(E), K)[0] < c.inlier_px**2).numpy()
