"""Estimator ``"DSAC"``: a trained :class:`epidiff.models.dsac.DSAC` behind the Estimator protocol.

The model gives E (its arg-max hypothesis refined on its soft inliers); the pose comes from the
same recovery as every other row (``epidiff.estimators.recover_pose_cv2``: ``cv2.recoverPose``
on the estimator's inliers, four solutions plus chirality). Degenerate input (fewer than 8
correspondences, non-finite points, zero motion, all learned weights ~0, too few soft inliers,
a solver failure) gives ``ok=False`` with a status, never NaN or an exception; malformed arguments (shapes, K) raise.
Hypothesis sampling uses a generator seeded with ``seed``: the same input gives the same result.

This module also holds the checkpoint loading and the pose finishing the ``"DFM"`` estimator shares; the
input checks are :func:`epidiff.estimators.check_correspondences` / :func:`~epidiff.estimators.precheck_motion`
(with the 8-point minimum).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from epidiff.config import config_or_default
from epidiff.errors import ConfigError
from epidiff.estimators import (EstimatorResult, check_correspondences, precheck_motion, recover_pose_cv2,
                                register_estimator)
from epidiff.models.dsac import DSAC
from epidiff.models.registry import load_model

__all__ = ["BaselineEstimatorConfig", "DSACEstimatorConfig", "DSACEstimator", "load_baseline_model", "to_batch"]

#: Correspondences the 8-point needs (``precheck_motion(..., min_points=MIN_POINTS)``).
MIN_POINTS = 8


def load_baseline_model(path: str | None, name: str, device: str, overrides: dict | None = None) -> torch.nn.Module:
    """Rebuild a DSAC / DFM network from a checkpoint holding model ``name`` (strict weights).

    Read with :func:`epidiff.models.load_model`: the architecture comes from the stored
    configuration (plus ``overrides`` of inference-only fields); the training data are not touched.

    Raises:
        ConfigError: no checkpoint given. CheckpointError: unreadable file, a checkpoint of
            another model, or weights that do not fit.
    """
    from epidiff.paths import resolve

    if not path:
        raise ConfigError(f"{name.upper()} estimator: 'checkpoint' is required (train it with "
                          f"`python -m epidiff.train {name}` or notebooks/04_train_graph_svd.ipynb)")
    return load_model(resolve(path), device, expect=name, overrides=overrides).model


def to_batch(x0: np.ndarray, x1: np.ndarray, K: np.ndarray, device: torch.device) -> tuple[torch.Tensor, ...]:
    """``(1, N, 2)``, ``(1, N, 2)``, ``(1, 3, 3)`` float64 and an all-True ``(1, N)`` mask on ``device``."""
    t = lambda a: torch.from_numpy(a)[None].to(device)  # noqa: E731
    return t(x0), t(x1), t(K), torch.ones(1, len(x0), dtype=torch.bool, device=device)


def finish(name: str, E: np.ndarray, x0: np.ndarray, x1: np.ndarray, K: np.ndarray, inliers: np.ndarray,
           threshold_px: float) -> EstimatorResult:
    """Checks on the model's E and inliers, then the shared pose recovery."""
    n = len(x0)
    if not np.isfinite(E).all():
        return EstimatorResult.failure(n, f"{name}: non-finite essential matrix")
    s = np.linalg.svd(E, compute_uv=False)
    if s[0] <= 0 or s[1] <= 1e-9 * s[0]:
        return EstimatorResult.failure(n, f"{name}: degenerate essential matrix (singular values {s.tolist()})")
    if int(inliers.sum()) < MIN_POINTS:
        return EstimatorResult.failure(n, f"{name}: only {int(inliers.sum())} inliers (< {MIN_POINTS})", inliers)
    return recover_pose_cv2(E, x0, x1, K, inliers, threshold_px)


@dataclass(frozen=True)
class BaselineEstimatorConfig:
    """Fields shared by the trained-baseline estimators (DSAC, DFM).

    Attributes:
        checkpoint: training checkpoint of the baseline's task (required).
        device: torch device of the model (``"cpu"``, ``"cuda"``).
        min_flow_px: below this median flow (px) the pair is degenerate (ok=False).
    """

    checkpoint: str | None = None
    device: str = "cpu"
    min_flow_px: float = 0.3

    def __post_init__(self) -> None:
        if not isinstance(self.min_flow_px, (int, float)) or self.min_flow_px < 0:
            raise ConfigError(f"{type(self).__name__}.min_flow_px: expected a number >= 0, got {self.min_flow_px!r}")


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
        if self.hypotheses is not None and (not isinstance(self.hypotheses, int) or self.hypotheses < 1):
            raise ConfigError(f"DSACEstimatorConfig.hypotheses: expected None or an integer >= 1, got {self.hypotheses!r}")


@register_estimator("DSAC")
class DSACEstimator:
    """Trained DSAC (see the module docstring)."""

    name = "DSAC"
    config_cls = DSACEstimatorConfig

    def __init__(self, cfg: DSACEstimatorConfig | None = None) -> None:
        self.cfg = config_or_default(cfg, DSACEstimatorConfig, "DSACEstimator")
        self.model: DSAC = load_baseline_model(self.cfg.checkpoint, "dsac", self.cfg.device,
                                               {"seed": self.cfg.seed})  # type: ignore[assignment]
        self.device = torch.device(self.cfg.device)

    @property
    def checkpoint(self) -> Path | None:
        """The checkpoint the model came from."""
        return Path(self.cfg.checkpoint) if self.cfg.checkpoint else None

    def estimate(self, x0: np.ndarray, x1: np.ndarray, K: np.ndarray,
                 image_size_hw: tuple[int, int] | None = None) -> EstimatorResult:
        """See :class:`epidiff.estimators.Estimator`; ``image_size_hw`` is unused."""
        a, b, Km = check_correspondences(x0, x1, K)
        reason = precheck_motion(a, b, self.cfg.min_flow_px, MIN_POINTS)
        if reason is not None:
            return EstimatorResult.failure(len(a), reason)
        try:
            with torch.no_grad():
                g = torch.Generator(device=self.device).manual_seed(self.cfg.seed)
                out = self.model(*to_batch(a, b, Km, self.device), generator=g, hypotheses=self.cfg.hypotheses)
        except (RuntimeError, ValueError) as exc:  # LinAlgError is a RuntimeError
            return EstimatorResult.failure(len(a), f"DSAC: model failed: {type(exc).__name__}: {exc}")
        w_max = float(out["w"][0].max())
        if not np.isfinite(w_max) or w_max < 1e-6:
            return EstimatorResult.failure(len(a), f"DSAC: degenerate: all learned weights ~0 (max {w_max:.3g})")
        soft = out["soft_inliers"][0].cpu().numpy()
        if not np.isfinite(soft).all() or soft.sum() < self.model.cfg.min_soft_inliers:
            return EstimatorResult.failure(len(a), f"DSAC: degenerate: {float(np.nansum(soft)):.3g} soft inliers "
                                                   f"(< {self.model.cfg.min_soft_inliers:g})")
        E = out["E"][0].cpu().numpy()
        return finish("DSAC", E, a, b, Km, soft > 0.5, self.model.cfg.inlier_px)
