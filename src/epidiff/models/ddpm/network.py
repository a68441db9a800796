"""The Stage 2 denoiser: a set transformer that predicts the noise of the keypoint offsets of a pair.

The denoiser is a transformer over the whole SET of correspondences of a pair (self-attention
across correspondences, key padding mask for variable N) whose tokens carry the condition of
:func:`epidiff.models.ddpm.pair_condition` (both keypoints normalised by K, optional
consensus-geometry features and patch descriptors) and the noisy offsets ``k_t``, plus the
timestep embedding. It predicts ``eps``. :class:`epidiff.models.ddpm.KeypointDiffusion` adds the
diffusion maths around it.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .config import DDPMConfig

__all__ = ["KeypointDenoiser"]


def _timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding ``(B,) -> (B, dim)`` (Vaswani et al. 2017)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    a = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.sin(a), torch.cos(a)], 1)
    return torch.nn.functional.pad(emb, (0, dim - 2 * half))


class KeypointDenoiser(nn.Module):
    """Set-transformer eps-predictor over the correspondences of a pair.

    Inputs everywhere: ``cond (B, N, cfg.cond_dim)`` from :func:`epidiff.models.ddpm.pair_condition`,
    ``mask (B, N)`` bool, True for real correspondences (False = padding).
    """

    def __init__(self, cfg: DDPMConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or DDPMConfig()
        d = cfg.d_model
        self.inp = nn.Sequential(nn.Linear(cfg.cond_dim + 4, d), nn.GELU(), nn.Linear(d, d))
        self.t_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        layer = nn.TransformerEncoderLayer(
            d, cfg.n_heads, 4 * d, cfg.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.out = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 4))
        nn.init.zeros_(self.out[1].weight)
        nn.init.zeros_(self.out[1].bias)

    def _check(self, k: torch.Tensor, cond: torch.Tensor, mask: torch.Tensor) -> None:
        B, N = mask.shape if mask.ndim == 2 else (None, None)
        if k.shape != (B, N, 4) or cond.shape != (B, N, self.cfg.cond_dim) or mask.dtype != torch.bool:
            raise ValueError(
                f"{type(self).__name__}: expected k (B, N, 4), cond (B, N, {self.cfg.cond_dim}), "
                f"mask (B, N) bool; got {tuple(k.shape)}, {tuple(cond.shape)}, "
                f"{tuple(mask.shape)} {mask.dtype}"
            )

    def forward(self, k_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Predict the noise.

        Args:
            k_t: ``(B, N, 4)`` noisy normalised offsets.
            t: ``(B,)`` int timesteps in ``[0, T)``.
            cond: ``(B, N, C)`` conditions.
            mask: ``(B, N)`` bool, True = real correspondence.

        Returns:
            ``(B, N, 4)`` eps_hat, zero at padded entries.
        """
        self._check(k_t, cond, mask)
        h = self.inp(torch.cat([k_t, cond], -1)) + self.t_mlp(_timestep_embedding(t, self.cfg.d_model))[:, None]
        # no padding (one pair, or a batch of equal sizes): no mask. Measured on 2 CPU cores, 4
        # layers over 2 x 512 tokens: 36 ms, against 106 ms with an all-False padding mask (the
        # masked kernel of the inference fast path); the result is the same up to rounding.
        h = self.encoder(h, src_key_padding_mask=None if bool(mask.all()) else ~mask)
        return self.out(h) * mask[..., None]
