"""The ``"MAGSAC"`` estimator: original MAGSAC from ``pymagsac`` (the paper's Sec. III).

``pymagsac.findEssentialMatrix(use_magsac_plus_plus=False)``, then the pose recovery of
:func:`epidiff.estimators.base.recover_pose_cv2`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..checks import require_at_least
from ..config import config_or_default
from ..errors import ConfigError, EpidiffError
from .base import CheckedEstimator, EstimatorResult, RobustConfig, recover_pose_cv2, register_estimator

__all__ = ["MagsacConfig", "MagsacEstimator"]


@dataclass(frozen=True)
class MagsacConfig(RobustConfig):
    """Original MAGSAC from ``pymagsac`` (``use_magsac_plus_plus=False``).

    Attributes:
        prob: required confidence (pymagsac ``conf``).
        threshold_px: maximum noise scale sigma_max (pymagsac ``sigma_th``), pixels; pymagsac
            divides it by the mean focal length.
        max_iters: iteration limit.
        min_iters: minimum iterations.
        partition_num: sigma-consensus partitions (pymagsac ``partition_num``).
        sampler: 0 uniform, 1 PROSAC (points sorted by quality), 2 P-NAPSAC (uses the image
            size). 3/4 need per-point probabilities that this interface does not carry.
        min_flow_px: below this median flow (px) the pair is degenerate (ok=False).
    """

    min_iters: int = 50
    partition_num: int = 5
    sampler: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.sampler not in (0, 1, 2):
            raise ConfigError(
                f"MagsacConfig.sampler: expected 0 (uniform), 1 (PROSAC) or 2 (P-NAPSAC), got "
                f"{self.sampler} (3/4 need per-point probabilities)"
            )
        if not 1 <= self.min_iters <= self.max_iters:
            raise ConfigError(
                f"MagsacConfig.min_iters: expected in [1, max_iters={self.max_iters}], got {self.min_iters}"
            )
        require_at_least(self, ("partition_num",), "MagsacConfig.")


@register_estimator("MAGSAC")
class MagsacEstimator(CheckedEstimator):
    """``pymagsac.findEssentialMatrix(use_magsac_plus_plus=False)`` + ``cv2.recoverPose``.

    pymagsac takes ``correspondences (N, 4) = [x0 | x1]`` in pixels of image i then j and
    returns E with ``x1_n^T E x0_n = 0`` (checked in tests/test_estimators.py). Its sampler is
    randomly seeded, so repeated runs may differ slightly.
    """

    name = "MAGSAC"
    config_cls = MagsacConfig
    deterministic = False  #: pymagsac seeds its sampler from std::random_device (no seed parameter)

    def __init__(self, cfg: MagsacConfig | None = None) -> None:
        self.cfg = config_or_default(cfg, MagsacConfig, "MagsacEstimator")
        try:
            import pymagsac
        except ImportError as exc:  # pragma: no cover - pymagsac is a declared dependency
            raise EpidiffError(f"MAGSAC needs the pymagsac package ({exc})") from exc
        self._pymagsac = pymagsac

    def solve(
        self, a: np.ndarray, b: np.ndarray, Km: np.ndarray, image_size_hw: tuple[int, int] | None
    ) -> EstimatorResult:
        """pymagsac then the shared pose recovery; ``image_size_hw`` defaults to ``(2 cy, 2 cx)``."""
        if image_size_hw is None:
            h, w = 2.0 * Km[1, 2], 2.0 * Km[0, 2]
        else:
            h, w = float(image_size_hw[0]), float(image_size_hw[1])
        corr = np.ascontiguousarray(np.hstack([a, b]))
        try:
            out = self._pymagsac.findEssentialMatrix(
                corr, Km, Km.copy(), w, h, w, h, np.zeros(0), sampler=self.cfg.sampler,
                use_magsac_plus_plus=False, sigma_th=self.cfg.threshold_px, conf=self.cfg.prob,
                min_iters=self.cfg.min_iters, max_iters=self.cfg.max_iters,
                partition_num=self.cfg.partition_num,
            )  # fmt: skip
        except (ValueError, RuntimeError) as exc:
            return EstimatorResult.failure(len(a), f"MAGSAC: pymagsac failed: {exc}")
        E, mask = out[0], out[1]
        if E is None or mask is None:
            return EstimatorResult.failure(len(a), "MAGSAC: no essential matrix found")
        inl = np.asarray(mask).reshape(-1).astype(bool)
        if not np.any(np.asarray(E)) or not inl.any():  # pymagsac's "no model": E = 0, no inlier
            return EstimatorResult.failure(len(a), "MAGSAC: no essential matrix found (pymagsac: no model)")
        return recover_pose_cv2(np.asarray(E, np.float64), a, b, Km, inl, self.cfg.threshold_px)
