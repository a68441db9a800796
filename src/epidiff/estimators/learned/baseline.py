"""What the trained-baseline estimators (DSAC, DFM) share: configuration, model loading, input and finish.

A baseline estimator (a :class:`BaselineEstimator` subclass registered with
:func:`baseline_estimator`) rebuilds its network from a checkpoint (:func:`epidiff.models.load_model`), checks its
input with :func:`epidiff.estimators.base.checked_input` (the 8-point minimum, :data:`MIN_POINTS`),
runs the network on one batch (:func:`to_batch`) and hands the network's E and inliers to
:func:`finish` (checks, then the shared pose recovery ``recover_pose_cv2``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch

from ...checks import is_number
from ...config import config_or_default
from ...errors import ConfigError
from ...models.registry import load_model
from ...paths import resolve
from ...registry import Trained
from ..base import CheckedEstimator, EstimatorResult, recover_pose_cv2, register_estimator

__all__ = ["MIN_POINTS", "BaselineEstimatorConfig", "BaselineEstimator", "baseline_estimator", "to_batch", "finish"]

#: Correspondences the 8-point needs (``precheck_motion(..., min_points=MIN_POINTS)``).
MIN_POINTS = 8


def to_batch(x0: np.ndarray, x1: np.ndarray, K: np.ndarray, device: torch.device) -> tuple[torch.Tensor, ...]:
    """``(1, N, 2)``, ``(1, N, 2)``, ``(1, 3, 3)`` float64 and an all-True ``(1, N)`` mask on ``device``."""
    t = lambda a: torch.from_numpy(a)[None].to(device)  # noqa: E731
    return t(x0), t(x1), t(K), torch.ones(1, len(x0), dtype=torch.bool, device=device)


def finish(
    name: str, E: np.ndarray, x0: np.ndarray, x1: np.ndarray, K: np.ndarray, inliers: np.ndarray, threshold_px: float
) -> EstimatorResult:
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
        if not is_number(self.min_flow_px) or self.min_flow_px < 0:
            raise ConfigError(f"{type(self).__name__}.min_flow_px: expected a number >= 0, got {self.min_flow_px!r}")


class BaselineEstimator(CheckedEstimator):
    """Shared construction of a trained-baseline estimator: its configuration, network and device.

    Subclasses get ``name`` and ``model_name`` (the checkpoint's model) from
    :func:`baseline_estimator`, set ``config_cls`` and ``override_fields``, implement
    :meth:`judge` (the estimate from the network's output) and may call the network differently
    in :meth:`run`. :meth:`solve` runs the network without gradient and turns its failures into
    ``ok=False``. Input checks use the 8-point minimum.
    """

    name = ""
    config_cls: type = BaselineEstimatorConfig
    model_name = ""
    #: the checkpoint parameter and the notebook that trains it (set by :func:`baseline_estimator`)
    trained: Trained
    #: Fields of ``cfg`` that, when not None, replace the stored model configuration's field of
    #: the same name (inference-only fields, :meth:`model_overrides`).
    override_fields: tuple[str, ...] = ()
    min_points = MIN_POINTS
    uses_device = True  #: the network runs on ``cfg.device``

    def __init__(self, cfg: BaselineEstimatorConfig | None = None) -> None:
        self.cfg = config_or_default(cfg, self.config_cls, type(self).__name__)
        if not self.cfg.checkpoint:
            raise ConfigError(
                f"{self.name} estimator: 'checkpoint' is required (train it with "
                f"`python -m epidiff.train {self.model_name}` or {self.trained.notebook})"
            )
        # the architecture comes from the stored configuration, plus overrides of inference-only fields
        self.model = load_model(
            resolve(self.cfg.checkpoint), self.cfg.device, expect=self.model_name, overrides=self.model_overrides()
        ).model
        self.device = torch.device(self.cfg.device)

    def model_overrides(self) -> dict:
        """Inference-only fields of the stored model configuration replaced from ``cfg``: those of
        :attr:`override_fields` that are not None."""
        return {f: v for f in self.override_fields if (v := getattr(self.cfg, f)) is not None}

    @property
    def checkpoint(self) -> Path | None:
        """The checkpoint the model came from."""
        return Path(self.cfg.checkpoint) if self.cfg.checkpoint else None

    def solve(
        self, a: np.ndarray, b: np.ndarray, Km: np.ndarray, image_size_hw: tuple[int, int] | None
    ) -> EstimatorResult:
        """The network on the pair (:meth:`run`, no gradient), then :meth:`judge` of its output;
        a network failure gives ``ok=False``; ``image_size_hw`` is unused."""
        try:
            with torch.no_grad():
                out = self.run(*to_batch(a, b, Km, self.device))
        except (RuntimeError, ValueError) as exc:  # LinAlgError is a RuntimeError
            return EstimatorResult.failure(len(a), f"{self.name}: model failed: {type(exc).__name__}: {exc}")
        return self.judge(out, a, b, Km)

    def run(self, x0: torch.Tensor, x1: torch.Tensor, K: torch.Tensor, mask: torch.Tensor) -> dict:
        """The network's output on one batch (:func:`to_batch`)."""
        return self.model(x0, x1, K, mask)

    def judge(self, out: dict, a: np.ndarray, b: np.ndarray, Km: np.ndarray) -> EstimatorResult:  # pragma: no cover
        """The estimate from the network's output ``out`` on the pair ``a, b`` (usually via :func:`finish`)."""
        raise NotImplementedError


B_ = TypeVar("B_", bound=type[BaselineEstimator])


def baseline_estimator(name: str, model_name: str, param: str) -> Callable[[B_], B_]:
    """Class decorator of a :class:`BaselineEstimator` subclass: sets its ``name``, ``model_name``
    (the model its checkpoints hold) and ``trained`` (its checkpoint parameter ``param``, written
    by notebook 04) and registers it as estimator ``name``."""

    def deco(cls: B_) -> B_:
        cls.name, cls.model_name = name, model_name
        cls.trained = Trained(param, "notebooks/04_train_graph_svd.ipynb")
        return register_estimator(name)(cls)

    return deco
