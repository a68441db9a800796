"""The "DDPM" refiner: Stage 2 keypoint realignment from a trained ``"ddpm"`` checkpoint (the paper's Sec. III).

Registered at import as ``REFINERS["DDPM"]`` (:mod:`epidiff.refiners.base`).
"""

from __future__ import annotations

import numpy as np
import torch

from epidiff.errors import ConfigError
from epidiff.matchers.base import Correspondences
from epidiff.models.ddpm import KeypointDiffusion, pair_condition
from epidiff.models.registry import load_model
from epidiff.timing import section

from .base import register_refiner

__all__ = ["DDPMRefiner", "make_ddpm_refiner"]


class DDPMRefiner:
    """Moves both keypoints of every correspondence by the offsets ``k0 * patch_size``, the mean of
    ``n_samples`` seeded draws of the reverse process (posterior mean, :meth:`KeypointDiffusion.sample_mean`).

    Args:
        checkpoint: a checkpoint holding a ``"ddpm"`` model (a ``"ddpm"`` task checkpoint),
            read with :func:`epidiff.models.load_model`.
        device: where the model runs (``"cpu"``, ``"cuda"``...).
        sampler: ``"ddim"`` (default) or ``"ddpm"`` (ancestral, all T steps).
        steps: DDIM steps; default the checkpoint's ``ddim_steps``.
        eta: DDIM stochasticity; default the checkpoint's ``ddim_eta``.
        seed: seed of the sampling noise (same seed, same refined keypoints).
        n_samples: draws averaged into the offset (posterior mean); default the checkpoint's
            ``refine_samples``.
    """

    name = "DDPM"

    def __init__(
        self,
        checkpoint: str,
        device: str = "cpu",
        sampler: str = "ddim",
        steps: int | None = None,
        eta: float | None = None,
        seed: int = 0,
        n_samples: int | None = None,
    ) -> None:
        if sampler not in ("ddim", "ddpm"):
            raise ConfigError(f"DDPM refiner sampler: expected 'ddim' or 'ddpm', got {sampler!r}")
        self.device = torch.device(device)
        model: KeypointDiffusion = load_model(checkpoint, self.device, expect="ddpm").model  # type: ignore[assignment]
        if n_samples is not None and (isinstance(n_samples, bool) or not isinstance(n_samples, int) or n_samples < 1):
            raise ConfigError(f"DDPM refiner n_samples: expected None or an integer >= 1, got {n_samples!r}")
        self.model, self.sampler, self.steps, self.eta, self.seed = model, sampler, steps, eta, int(seed)
        self.n_samples = model.cfg.refine_samples if n_samples is None else int(n_samples)

    def refine(self, img0: np.ndarray, img1: np.ndarray, corr: Correspondences, K: np.ndarray) -> Correspondences:
        """Realign ``corr`` (ORIGINAL pixels) of images i (``img0``) and j (``img1``), intrinsics ``K (3, 3)``.

        Returns:
            Correspondences with moved ``x0``/``x1``, the same scores and descriptors.
        """
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
        if len(corr) == 0:
            return corr
        cfg = self.model.cfg
        cond = torch.from_numpy(pair_condition(corr.x0, corr.x1, K, K, cfg, img0, img1))[None].to(self.device)
        mask = torch.ones(cond.shape[:2], dtype=torch.bool, device=self.device)
        g = torch.Generator().manual_seed(self.seed)
        with torch.inference_mode(), section("refiner network"):
            k0 = self.model.sample_mean(
                cond, mask, self.n_samples, sampler=self.sampler, steps=self.steps, eta=self.eta, generator=g
            )
        d = k0[0].double().cpu().numpy() * cfg.patch_size
        return Correspondences(
            x0=corr.x0 + d[:, :2], x1=corr.x1 + d[:, 2:], scores=corr.scores, desc0=corr.desc0, desc1=corr.desc1
        )


@register_refiner("DDPM")
def make_ddpm_refiner(checkpoint: str, device: str = "cpu", **kwargs) -> DDPMRefiner:
    """Factory registered as ``REFINERS["DDPM"]``."""
    return DDPMRefiner(checkpoint, device=device, **kwargs)
