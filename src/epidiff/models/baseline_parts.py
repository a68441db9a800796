"""What the learned baselines DSAC and Deep Fundamental Matrix share: the weight network, the input contract, distances.

:class:`PointSetModel` is the base of both networks (built from their configuration, both take
``x0, x1 (B, N, 2)`` pixels, ``K (B, 3, 3)`` and ``mask (B, N)``, True for real correspondences,
at least 8 per pair). :class:`WeightNet` is the per-correspondence network with masked context
normalisation, fed :func:`point_features`; :func:`pixel_sampson` and :func:`essential_distance`
are the residual and the pose error both use. Geometry is float64 with autocast off
(:func:`epidiff.geometry.precision.exact_geometry`).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import nn

from epidiff.config import config_or_default
from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import fundamental_from_essential, normalize_with_K, sampson_distance
from epidiff.geometry.precision import exact_geometry

__all__ = [
    "masked_context_norm",
    "WeightNet",
    "check_batch",
    "point_features",
    "pixel_sampson",
    "essential_distance",
    "PointSetModel",
]


def masked_context_norm(h: torch.Tensor, mask: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """Context normalisation (Yi et al. 2018): per pair and channel, zero mean / unit variance
    over the valid points. ``h (B, N, C)``, ``mask (B, N)`` bool -> ``(B, N, C)``."""
    m = mask[..., None].to(h.dtype)
    n = m.sum(1, keepdim=True).clamp(min=1.0)
    mu = (h * m).sum(1, keepdim=True) / n
    var = (((h - mu) ** 2) * m).sum(1, keepdim=True) / n
    return (h - mu) / torch.sqrt(var + eps)


class _Block(nn.Module):
    """``h + ReLU(CN(W2 ReLU(CN(W1 h))))`` on ``(B, N, C)``."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.l1, self.l2 = nn.Linear(c, c), nn.Linear(c, c)

    def forward(self, h: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        y = torch.relu(masked_context_norm(self.l1(h), mask))
        return h + torch.relu(masked_context_norm(self.l2(y), mask))


class WeightNet(nn.Module):
    """PointNet-style per-correspondence network with context normalisation (global context).

    Args:
        in_dim: features per correspondence.
        hidden: channels.
        blocks: residual blocks.

    ``forward(f (B, N, in_dim), mask (B, N)) -> logits (B, N)`` (float32; padded entries are
    returned as ``-inf``-free finite numbers, callers mask them).
    """

    def __init__(self, in_dim: int, hidden: int, blocks: int) -> None:
        super().__init__()
        self.inp = nn.Linear(in_dim, hidden)
        self.blocks = nn.ModuleList([_Block(hidden) for _ in range(blocks)])
        self.out = nn.Linear(hidden, 1)

    def forward(self, f: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.inp(f)
        for b in self.blocks:
            h = b(h, mask)
        return self.out(h)[..., 0]


def check_batch(fn: str, x0: Any, x1: Any, K: Any, mask: Any) -> None:
    """Raise ConfigError unless ``x0, x1 (B, N, 2)``, ``K (B, 3, 3)``, ``mask (B, N)`` bool tensors."""
    for name, v in (("x0", x0), ("x1", x1), ("K", K), ("mask", mask)):
        if not isinstance(v, torch.Tensor):
            raise ConfigError(f"{fn}: {name} must be a torch.Tensor, got {type(v).__name__}")
    if x0.ndim != 3 or x0.shape[-1] != 2 or x1.shape != x0.shape:
        raise ConfigError(f"{fn}: x0, x1 must both be (B, N, 2), got {tuple(x0.shape)} and {tuple(x1.shape)}")
    if K.shape != (x0.shape[0], 3, 3):
        raise ConfigError(f"{fn}: K must be (B, 3, 3) = {(x0.shape[0], 3, 3)}, got {tuple(K.shape)}")
    if mask.shape != x0.shape[:2] or mask.dtype != torch.bool:
        raise ConfigError(
            f"{fn}: mask must be a bool (B, N) = {tuple(x0.shape[:2])} tensor, got {mask.dtype} {tuple(mask.shape)}"
        )


@exact_geometry()
def point_features(x0: torch.Tensor, x1: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Network input ``(B, N, 4)`` float32: both points in ``K^-1``-normalised coordinates."""
    x0n = normalize_with_K(x0.double(), K.double())
    x1n = normalize_with_K(x1.double(), K.double())
    return torch.cat([x0n, x1n], -1).float()


@exact_geometry()
def pixel_sampson(x0: torch.Tensor, x1: torch.Tensor, E: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Sampson distance (px^2) of pixel correspondences under ``F = K^-T E K^-1``.

    Args:
        x0, x1: ``(*, N, 2)`` pixels (float64).
        E: ``(*, 3, 3)`` essential matrices, ``x1n^T E x0n = 0``.
        K: ``(*, 3, 3)`` intrinsics (both images).

    Returns:
        ``(*, N)`` float64.
    """
    Fm = fundamental_from_essential(E.double(), K.double())
    return sampson_distance(x0.double(), x1.double(), Fm)


@exact_geometry()
def essential_distance(E: torch.Tensor, E_gt: torch.Tensor) -> torch.Tensor:
    """``min(||E^ - G^||_F, ||E^ + G^||_F)`` of unit-Frobenius ``E^, G^``: ``(*, 3, 3) -> (*)``."""

    def unit(M: torch.Tensor) -> torch.Tensor:
        return M / M.flatten(-2).norm(dim=-1).clamp(min=1e-12)[..., None, None]

    a, b = unit(E.double()), unit(E_gt.double())
    dm = (a - b).flatten(-2).norm(dim=-1)
    dp = (a + b).flatten(-2).norm(dim=-1)
    return torch.minimum(dm, dp)


class PointSetModel(nn.Module):
    """Base of the learned baselines: ``self.cfg`` from the configuration, and the input contract.

    Subclasses name their configuration class in ``config_cls``; ``cfg=None`` builds its defaults.
    """

    config_cls: ClassVar[type]

    def __init__(self, cfg: Any = None) -> None:
        super().__init__()
        self.cfg = config_or_default(cfg, self.config_cls, type(self).__name__)

    def check_inputs(self, x0: Any, x1: Any, K: Any, mask: Any) -> None:
        """:func:`check_batch`, and ConfigError unless every pair has at least 8 valid correspondences."""
        name = type(self).__name__
        check_batch(name, x0, x1, K, mask)
        n_valid = mask.sum(-1)
        if int(n_valid.min()) < 8:
            raise ConfigError(f"{name}: every pair needs >= 8 valid correspondences, got {n_valid.tolist()}")
