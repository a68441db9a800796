"""Stage 2 diffusion: the noise schedule, the forward process, the training losses and the DDPM / DDIM samplers.

Forward process (Ho et al. 2020, eq. 4) of the offsets ``k0`` (:mod:`epidiff.models.ddpm.targets`)
around a data-dependent prior mean ``mu`` (``DDPMConfig.prior``; PriorGrad, Lee et al. 2022):
``k_t = mu + sqrt(abar_t) (k0 - mu) + sqrt(1 - abar_t) eps``, so the chain ends at ``N(mu, I)``;
the network runs on the residual chain ``k_t - mu`` (the plain process of ``k0 - mu``) and the
samplers add ``mu`` at the end. ``prior="consensus"`` (default): ``mu`` is the
consensus correction of :func:`epidiff.models.ddpm.consensus_features` (the same pseudo-ground-truth
step towards a robust epipolar geometry of the matches themselves, ``DDPMConfig.consensus_model``,
clamped to ``+-clip_sample``); ``prior="zero"``: ``mu = 0``, the plain process
``k_t = sqrt(abar_t) k0 + sqrt(1 - abar_t) eps``. Why: on held-out
matches the consensus step alone lowered the ground-truth Sampson distance more than a zero-prior DDPM
trained on CPU with the same step among its inputs (docs/DEVIATIONS.md).
The denoiser (:class:`epidiff.models.ddpm.KeypointDenoiser`) predicts ``eps``.
Loss per pair: ``w1 L_samp + w2 L_ddpm + w3 L_rec``.
Sampling: DDPM ancestral (posterior of Ho et al. eq. 7) and DDIM (Song et al. 2021, eq. 12).
Precision: under ``torch.autocast`` only the denoiser runs in reduced precision; ``eps_hat`` is
brought to float32, and ``k0_hat`` and the three losses (the Sampson term in float64) are
computed with autocast off (:func:`epidiff.geometry.precision.exact_geometry`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import sampson_distance
from epidiff.geometry.precision import exact_float, exact_geometry

from .conditioning import GEO_OFFSETS
from .config import DDPMConfig
from .network import KeypointDenoiser

__all__ = ["KeypointDiffusion", "beta_schedule"]


def beta_schedule(cfg: DDPMConfig) -> torch.Tensor:
    """``(T,)`` float64 betas: linear, or cosine ``abar(t) = cos^2((t/T + s)/(1 + s) pi/2)``, s = 0.008
    (Nichol & Dhariwal 2021, eq. 17), betas clipped to 0.999."""
    T = cfg.num_steps
    if cfg.schedule == "linear":
        return torch.linspace(cfg.beta_start, cfg.beta_end, T, dtype=torch.float64)
    s = 0.008
    u = torch.arange(T + 1, dtype=torch.float64) / T
    f = torch.cos((u + s) / (1 + s) * math.pi / 2) ** 2
    return (1 - f[1:] / f[:-1]).clamp(max=0.999)


class KeypointDiffusion(KeypointDenoiser):
    """The denoiser (:class:`epidiff.models.ddpm.KeypointDenoiser`) with the diffusion maths.

    Inputs everywhere: ``cond (B, N, cfg.cond_dim)`` from :func:`epidiff.models.ddpm.pair_condition`,
    ``mask (B, N)`` bool, True for real correspondences (False = padding).
    """

    def __init__(self, cfg: DDPMConfig | None = None) -> None:
        super().__init__(cfg)
        betas = beta_schedule(self.cfg)
        abar = torch.cumprod(1 - betas, 0)
        self.register_buffer("betas", betas.float(), persistent=False)
        self.register_buffer("abar", abar.float(), persistent=False)

    def prior_mean(self, cond: torch.Tensor) -> torch.Tensor:
        """``mu (B, N, 4)``, the mean the chain ends at (``DDPMConfig.prior``): the consensus offsets
        of the tokens clamped to ``+-clip_sample``, or zeros."""
        if self.cfg.prior == "zero":
            return cond.new_zeros(*cond.shape[:-1], 4)
        c = float(self.cfg.clip_sample)
        return cond[..., GEO_OFFSETS].clamp(-c, c)

    def q_sample(self, k0: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Forward process ``k_t = sqrt(abar_t) k0 + sqrt(1 - abar_t) eps`` (Ho et al. eq. 4); t ``(B,)``."""
        a = self.abar[t].view(-1, *([1] * (k0.ndim - 1))).to(k0.dtype)
        return a.sqrt() * k0 + (1 - a).sqrt() * eps

    def _soft_clip(self, k: torch.Tensor) -> torch.Tensor:
        c = float(self.cfg.clip_sample)
        return c * torch.tanh(k / c)

    def loss(
        self, batch: dict[str, torch.Tensor], net: nn.Module | None = None, generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """Per-pair losses ``(B,)``: ``total = w1 L_samp + w2 L_ddpm + w3 L_rec`` (the paper's Sec. III).

        Args:
            batch: ``cond (B, N, C)``, ``k0 (B, N, 4)`` target offsets / patch_size, ``mask (B, N)``,
                ``x0, x1 (B, N, 2)`` matched pixels (ORIGINAL resolution), ``F (B, 3, 3)`` ground truth.
            net: the module whose call runs the forward pass (a DDP wrapper of ``self``); default self.
            generator: CPU generator of the timesteps and the noise (validation: fixed draws, so
                that epochs are compared on the same draws); ``None``: torch's global RNG.

        The network sees ``k_t`` of the residual ``k0 - mu`` (:meth:`prior_mean`); ``k0_hat`` adds
        ``mu`` back. L_rec and L_samp of a pair are weighted by its ``abar_t`` (``k0_hat`` from a nearly pure
        noise ``k_t`` is meaningless and would dominate); t is uniform in ``[0, T)``.

        Returns:
            ``total``, ``samp`` (mean log1p Sampson, px^2 inside), ``ddpm``, ``rec``,
            ``sampson_px2`` (mean plain Sampson of the moved keypoints, not weighted).
        """
        cfg, k0, mask = self.cfg, batch["k0"], batch["mask"]
        B = k0.shape[0]
        if generator is None:
            t = torch.randint(0, cfg.num_steps, (B,), device=k0.device)
            eps = torch.randn_like(k0)
        else:
            t = torch.randint(0, cfg.num_steps, (B,), generator=generator).to(k0.device)
            eps = torch.randn(k0.shape, generator=generator, dtype=k0.dtype).to(k0.device)
        mu = self.prior_mean(batch["cond"])
        k_t = self.q_sample(k0 - mu, t, eps)  # the chain runs on the residual k0 - mu
        eps_hat = (self if net is None else net)(k_t, t, batch["cond"], mask)
        with exact_geometry():  # the network alone runs under autocast; k0_hat and the losses do not
            eps_hat = exact_float(eps_hat)
            a = self.abar[t].view(B, 1, 1)
            k0_hat = mu + self._soft_clip((k_t - (1 - a).sqrt() * eps_hat) / a.sqrt())
            m = mask.to(k0.dtype)
            n = m.sum(1).clamp_min(1)
            l_ddpm = ((eps_hat - eps) ** 2).sum(-1).mul(m).sum(1) / n
            w = a.view(B)  # abar_t: k0_hat is only informative at low noise (its error is eps's / sqrt(abar))
            l_rec = w * ((k0_hat - k0) ** 2).sum(-1).mul(m).sum(1) / n
            mv = k0_hat.double() * cfg.patch_size
            d = sampson_distance(
                batch["x0"].double() + mv[..., :2], batch["x1"].double() + mv[..., 2:], batch["F"].double()
            )
            rob = torch.log1p(d) if cfg.samp_robust == "log1p" else d
            l_samp = w * (rob * m.double()).sum(1).float() / n
            total = cfg.w1 * l_samp + cfg.w2 * l_ddpm + cfg.w3 * l_rec
        return {
            "total": total,
            "samp": l_samp,
            "ddpm": l_ddpm,
            "rec": l_rec,
            "sampson_px2": ((d * m.double()).sum(1).float() / n).detach(),
        }

    def _noise(self, shape: tuple[int, ...], like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        dev = generator.device if generator is not None else like.device
        return torch.randn(shape, generator=generator, device=dev, dtype=like.dtype).to(like.device)

    def _x0_eps(
        self, x: torch.Tensor, t: int, cond: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        a = self.abar[t]
        tt = torch.full((x.shape[0],), t, device=x.device, dtype=torch.long)
        eps = self(x, tt, cond, mask)
        x0 = ((x - (1 - a).sqrt() * eps) / a.sqrt()).clamp(-self.cfg.clip_sample, self.cfg.clip_sample)
        return x0, (x - a.sqrt() * x0) / (1 - a).sqrt()

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        mask: torch.Tensor,
        sampler: str = "ddim",
        steps: int | None = None,
        eta: float | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Reverse process: sampled normalised offsets ``k0``.

        ``"ddpm"``: ancestral sampling over all T steps with the posterior
        ``q(k_{t-1} | k_t, k0_hat)`` of Ho et al. eq. 6-7 (variance beta_tilde). ``"ddim"``:
        Song et al. eq. 12 over ``steps`` (default ``cfg.ddim_steps``) evenly spaced timesteps,
        stochasticity ``eta`` (default ``cfg.ddim_eta``; 0 = deterministic; 1 with all T steps
        equals ``"ddpm"``).
        The chain runs on the residual ``k0 - mu`` (:meth:`prior_mean`), whose estimate is clamped
        to ``+-clip_sample`` at every step; ``mu`` is added at the end. The noise comes from
        ``generator`` (x_T first, then one draw per step), so a seeded generator gives the same
        result.

        Returns:
            ``(B, N, 4)`` (zero at padded entries).
        """
        T = self.cfg.num_steps
        B, N = mask.shape
        x = self._noise((B, N, 4), cond, generator)
        if sampler == "ddpm":
            for t in range(T - 1, -1, -1):
                x0, _ = self._x0_eps(x, t, cond, mask)
                a, ap, beta = self.abar[t], (self.abar[t - 1] if t > 0 else self.abar.new_tensor(1.0)), self.betas[t]
                mean = ap.sqrt() * beta / (1 - a) * x0 + (1 - beta).sqrt() * (1 - ap) / (1 - a) * x
                var = beta * (1 - ap) / (1 - a)
                x = mean + var.sqrt() * self._noise((B, N, 4), cond, generator)
            return (x + self.prior_mean(cond)) * mask[..., None]
        if sampler != "ddim":
            raise ConfigError(f"sampler: expected 'ddpm' or 'ddim', got {sampler!r}")
        steps = self.cfg.ddim_steps if steps is None else int(steps)
        eta = float(self.cfg.ddim_eta if eta is None else eta)
        if not 1 <= steps <= T:
            raise ConfigError(f"steps: expected 1..{T}, got {steps}")
        ts = sorted({int(round(v)) for v in np.linspace(0, T - 1, steps)}, reverse=True)
        for i, t in enumerate(ts):
            x0, eps = self._x0_eps(x, t, cond, mask)
            a = self.abar[t]
            ap = self.abar[ts[i + 1]] if i + 1 < len(ts) else self.abar.new_tensor(1.0)
            sigma = eta * ((1 - ap) / (1 - a)).sqrt() * (1 - a / ap).clamp_min(0).sqrt()
            x = (
                ap.sqrt() * x0
                + (1 - ap - sigma**2).clamp_min(0).sqrt() * eps
                + sigma * self._noise((B, N, 4), cond, generator)
            )
        return (x + self.prior_mean(cond)) * mask[..., None]

    @torch.no_grad()
    def sample_mean(
        self,
        cond: torch.Tensor,
        mask: torch.Tensor,
        n_samples: int | None = None,
        sampler: str = "ddim",
        steps: int | None = None,
        eta: float | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Mean of ``n_samples`` (default ``cfg.refine_samples``) draws of :meth:`sample`, run as
        one batch of ``n_samples * B`` sets (the same noise stream as one :meth:`sample` call on
        that batch, so a seeded generator gives the same result).

        Returns:
            ``(B, N, 4)`` (zero at padded entries).
        """
        S = self.cfg.refine_samples if n_samples is None else int(n_samples)
        if S < 1:
            raise ConfigError(f"n_samples: expected an integer >= 1, got {n_samples!r}")
        B, N = mask.shape
        rep = self.sample(
            cond.repeat(S, 1, 1), mask.repeat(S, 1), sampler=sampler, steps=steps, eta=eta, generator=generator
        )
        return rep.view(S, B, N, 4).mean(0)
