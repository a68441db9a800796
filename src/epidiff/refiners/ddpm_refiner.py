"""The "DDPM" refiner: Stage 2 keypoint realignment from a trained ``"ddpm"`` checkpoint (the paper's Sec. III).

Registered at import as ``REFINERS["DDPM"]`` (:mod:`epidiff.refiners.base`); it declares its
checkpoint (``ddpm_ckpt``, notebook 03) and its device. Its sampling options are named after the
``DDPMConfig`` fields they replace (``ddim_steps``, ``ddim_eta``, ``refine_samples``): None
keeps the value the checkpoint was trained with, and changing one needs no retraining.
"""

from __future__ import annotations

import numpy as np
import torch

from epidiff.errors import ConfigError
from epidiff.matchers.base import Correspondences
from epidiff.models.ddpm import KeypointDiffusion, pair_condition
from epidiff.models.registry import load_model
from epidiff.timing import section

from epidiff.registry import Trained

from .base import register_refiner

__all__ = ["DDPMRefiner"]


@register_refiner("DDPM")
class DDPMRefiner:
    """Moves both keypoints of every correspondence by the offsets ``k0 * patch_size``, the mean of
    ``n_samples`` seeded draws of the reverse process (posterior mean, :meth:`KeypointDiffusion.sample_mean`).

    Args:
        checkpoint: a checkpoint holding a ``"ddpm"`` model (a ``"ddpm"`` task checkpoint),
            read with :func:`epidiff.models.load_model`.
        device: where the model runs (``"cpu"``, ``"cuda"``...).
        sampler: ``"ddim"`` (default) or ``"ddpm"`` (ancestral, all T steps).
        ddim_steps: DDIM steps; None: the checkpoint's ``ddim_steps``.
        ddim_eta: DDIM stochasticity; None: the checkpoint's ``ddim_eta``.
        seed: seed of the sampling noise (same seed, same refined keypoints).
        refine_samples: draws averaged into the offset (posterior mean); None: the checkpoint's
            ``refine_samples``.
    """

    name = "DDPM"
    trained = Trained("ddpm_ckpt", "notebooks/03_train_ddpm.ipynb")
    uses_device = True

    def __init__(
        self,
        checkpoint: str,
        device: str = "cpu",
        sampler: str = "ddim",
        ddim_steps: int | None = None,
        ddim_eta: float | None = None,
        seed: int = 0,
        refine_samples: int | None = None,
    ) -> None:
        if sampler not in ("ddim", "ddpm"):
            raise ConfigError(f"DDPM refiner sampler: expected 'ddim' or 'ddpm', got {sampler!r}")
        self.device = torch.device(device)
        model: KeypointDiffusion = load_model(checkpoint, self.device, expect="ddpm").model  # type: ignore[assignment]
        for opt, v in (("ddim_steps", ddim_steps), ("refine_samples", refine_samples)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ConfigError(f"DDPM refiner {opt}: expected None (the checkpoint's) or an integer >= 1, got {v!r}")
        self.model, self.sampler, self.seed = model, sampler, int(seed)
        #: DDIM steps (None: the checkpoint's ``ddim_steps``) and stochasticity (None: its ``ddim_eta``)
        self.steps, self.eta = ddim_steps, ddim_eta
        self.n_samples = model.cfg.refine_samples if refine_samples is None else int(refine_samples)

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
