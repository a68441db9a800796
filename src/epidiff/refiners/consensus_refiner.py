"""The "Consensus" refiner: the non-learned step the DDPM starts from (a reference beyond the paper).

Every correspondence moves by the pseudo-ground-truth step (:func:`epidiff.models.ddpm.offset_targets`)
towards a robust epipolar geometry estimated from the matches themselves
(:func:`epidiff.models.ddpm.consensus.consensus_offsets`: OpenCV USAC_MAGSAC on the calibrated
essential matrix by default, or on F), clamped per coordinate.
With the defaults this is exactly the prior mean of the default DDPM (``DDPMConfig.prior``), so a
row "X + Consensus + E" beside "X + DDPM + E" shows what the learned denoiser adds to its prior.

Registered at import as ``REFINERS["Consensus"]`` (:mod:`epidiff.refiners.base`); it needs no
checkpoint and no device (it runs in OpenCV).
"""

from __future__ import annotations

import numpy as np

from epidiff.errors import ConfigError
from epidiff.matchers.base import Correspondences
from epidiff.models.ddpm.config import CONSENSUS_MODELS, TARGETS, DDPMConfig
from epidiff.models.ddpm.consensus import consensus_offsets

from .base import register_refiner

__all__ = ["ConsensusRefiner"]

_D = DDPMConfig()


@register_refiner("Consensus")
class ConsensusRefiner:
    """Moves both keypoints of every match by the consensus step, clamped to ``+-clip_px``.

    Args:
        threshold_px: inlier threshold of the robust F (default the DDPM's ``geo_threshold_px``).
        clip_px: per-coordinate bound of the step in pixels (default the DDPM's
            ``clip_sample * patch_size``, the bound of its prior mean).
        target: pseudo ground truth, one of ``epidiff.models.ddpm.TARGETS``.
        model: ``"E"`` (calibrated, default) or ``"F"``: ``epidiff.models.ddpm.CONSENSUS_MODELS``.
        polish_evals: evaluations of the polish of the ``"E"`` estimate on the pixels (default
            the DDPM's ``consensus_polish_evals``; 0: none).

    Fewer than 8 matches or no robust estimate: the matches are returned unmoved (the DDPM's
    prior is zero there too).
    """

    name = "Consensus"

    def __init__(
        self,
        threshold_px: float = _D.geo_threshold_px,
        clip_px: float = _D.clip_sample * _D.patch_size,
        target: str = _D.target,
        model: str = _D.consensus_model,
        polish_evals: int = _D.consensus_polish_evals,
    ) -> None:
        if not float(threshold_px) > 0:
            raise ConfigError(f"Consensus refiner threshold_px: expected a number > 0, got {threshold_px!r}")
        if not float(clip_px) > 0:
            raise ConfigError(f"Consensus refiner clip_px: expected a number > 0, got {clip_px!r}")
        if target not in TARGETS:
            raise ConfigError(f"Consensus refiner target: expected one of {TARGETS}, got {target!r}")
        if model not in CONSENSUS_MODELS:
            raise ConfigError(f"Consensus refiner model: expected one of {CONSENSUS_MODELS}, got {model!r}")
        if isinstance(polish_evals, bool) or not isinstance(polish_evals, int) or polish_evals < 0:
            raise ConfigError(f"Consensus refiner polish_evals: expected an integer >= 0, got {polish_evals!r}")
        self.threshold_px, self.clip_px, self.target, self.model = float(threshold_px), float(clip_px), target, model
        self.polish_evals = polish_evals

    def refine(self, img0: np.ndarray, img1: np.ndarray, corr: Correspondences, K: np.ndarray) -> Correspondences:
        """Move ``corr`` (pixels of images with intrinsics ``K (3, 3)``); the images are not needed."""
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
        est = (
            consensus_offsets(corr.x0, corr.x1, self.threshold_px, self.target, K, K, self.model, self.polish_evals)
            if len(corr)
            else None
        )
        if est is None:
            return corr
        d = np.clip(est[0], -self.clip_px, self.clip_px)
        return Correspondences(
            x0=corr.x0 + d[:, :2], x1=corr.x1 + d[:, 2:], scores=corr.scores, desc0=corr.desc0, desc1=corr.desc1
        )
