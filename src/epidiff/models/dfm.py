"""Deep Fundamental Matrix baseline (Ranftl & Koltun, ECCV 2018), in essential-matrix form (the paper's Sec. III).

Iteratively reweighted least squares with learned weights: iteration 0 weighs the
correspondences with a PointNet-style network on their normalised coordinates; each later
iteration ``d`` feeds a second network the points, the previous weights and the previous
residuals (Sampson distance in pixels^2 under ``E_{d-1}``) and gets new weights; every
iteration solves the Hartley-normalised weighted 8-point in float64 on ``K^-1``-normalised
points and projects onto the essential manifold (``geometry.solvers.weighted_eight_point`` with
K, differentiable). Weights are ``sigmoid`` of the network output (in (0, 1), 0 on padding).
Interpretation: the paper normalises the weights with a softmax over the points; a softmax
weighting trained here concentrated most of the mass on a handful of inliers (max weight ~50x
the inlier mean), which makes the 8-point noise-sensitive and near degenerate, so bounded
per-point weights are used (the 8-point is invariant to a common scale of the weights anyway).

Loss (per pair, mean over the ``D`` iterations, each iteration supervised as in the paper):
``e_weight * d_E(E_d, E_gt) + virt_weight * L_virt(E_d)`` with

- ``d_E(E, E_gt) = min(||E^ - E_gt^||_F, ||E^ + E_gt^||_F)``, ``^`` = unit Frobenius norm (the
  sign and scale of E are arbitrary), in ``[0, sqrt(2)]``;
- ``L_virt``: the paper's virtual-correspondence loss: for each correspondence ``x0`` the point
  ``x1_v`` on its ground-truth epipolar line (``epipolar_line_projection``; ``(x0, x1_v)`` is
  exactly consistent with ``E_gt``), ``mean_i min(sqrt(d_S(x0_i, x1v_i; F_d)), gamma) / gamma``
  with ``d_S`` the pixel Sampson distance under ``F_d = K^-T E_d K^-1`` (``gamma = virt_clip_px``).

The module also holds the pieces DSAC (:mod:`epidiff.models.dsac`) shares: the weight network
with masked context normalisation, :func:`essential_distance`, :func:`pixel_sampson`.
Shapes: ``B`` pairs, ``N`` (padded) correspondences, ``mask (B, N)`` True for real ones.
Precision: only the weight networks run under ``torch.autocast``; the solves, residuals and
losses are float64 with autocast off (:func:`epidiff.geometry.precision.exact_geometry`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import epipolar_line_projection, fundamental_from_essential, normalize_with_K
from epidiff.geometry.epipolar import sampson_distance
from epidiff.geometry.precision import exact_geometry
from epidiff.geometry.solvers import weighted_eight_point_torch
from epidiff.config import config_or_default

__all__ = ["DFMConfig", "DeepFundamentalMatrix", "WeightNet", "masked_context_norm", "essential_distance",
           "pixel_sampson", "virtual_loss", "check_batch", "weighted_count"]


def _pos_int(name: str, v: Any) -> None:
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise ConfigError(f"{name}: expected an integer >= 1, got {v!r}")


def _pos_num(name: str, v: Any, zero_ok: bool = False) -> None:
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (v >= 0 if zero_ok else v > 0)
    if not ok:
        raise ConfigError(f"{name}: expected a number {'>=' if zero_ok else '>'} 0, got {v!r}")


@dataclass(frozen=True)
class DFMConfig:
    """Deep Fundamental Matrix hyper-parameters (stored in checkpoints as the task's ``model``).

    Attributes:
        iterations: D, number of reweighting iterations (each one weighted 8-point solve).
        hidden: channels of the per-point MLPs.
        blocks: residual blocks (Linear + context norm + ReLU, twice) per weight network.
        residual_scale_px2: residual feature is ``log1p(d_S / residual_scale_px2)`` (px^2).
        detach_residuals: feed the residuals and weights of the previous iteration without
            gradient (stable IRLS-style training); False backpropagates through all iterations.
        e_weight: weight of the sign-invariant Frobenius distance ``d_E`` in the loss.
        virt_weight: weight of the virtual-correspondence Sampson loss.
        virt_clip_px: gamma, saturation of the virtual-correspondence error (pixels).
        inlier_px: inference only: correspondences with Sampson distance below
            ``inlier_px^2`` under the final E are its inliers (used by the pose recovery).
        weight_floor: inference only: a correspondence counts as weighted when its final weight
            (in (0, 1)) is at least ``weight_floor``; fewer than 8 weighted correspondences
            (e.g. all weights ~0) flag a degenerate estimate.
    """

    iterations: int = 3
    hidden: int = 64
    blocks: int = 3
    residual_scale_px2: float = 1.0
    detach_residuals: bool = True
    e_weight: float = 1.0
    virt_weight: float = 0.5
    virt_clip_px: float = 10.0
    inlier_px: float = 2.0
    weight_floor: float = 1e-3

    def __post_init__(self) -> None:
        for f in ("iterations", "hidden", "blocks"):
            _pos_int(f"DFMConfig.{f}", getattr(self, f))
        for f in ("residual_scale_px2", "virt_clip_px", "inlier_px", "weight_floor"):
            _pos_num(f"DFMConfig.{f}", getattr(self, f))
        for f in ("e_weight", "virt_weight"):
            _pos_num(f"DFMConfig.{f}", getattr(self, f), zero_ok=True)
        if not isinstance(self.detach_residuals, bool):
            raise ConfigError(f"DFMConfig.detach_residuals: expected true or false, got {self.detach_residuals!r}")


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
        raise ConfigError(f"{fn}: mask must be a bool (B, N) = {tuple(x0.shape[:2])} tensor, got "
                          f"{mask.dtype} {tuple(mask.shape)}")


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


@exact_geometry()
def virtual_loss(x0: torch.Tensor, x1: torch.Tensor, mask: torch.Tensor, E: torch.Tensor, E_gt: torch.Tensor,
                 K: torch.Tensor, clip_px: float) -> torch.Tensor:
    """Virtual-correspondence loss (Ranftl & Koltun 2018, eq. 10, clipped Sampson form), ``(B,)``.

    ``x1_v`` = ``x1`` projected onto the ground-truth epipolar line of ``x0``; the loss is the
    masked mean of ``min(sqrt(d_S(x0, x1_v; F(E))), clip_px) / clip_px`` (unitless, in [0, 1]).
    """
    F_gt = fundamental_from_essential(E_gt.double(), K.double())
    _, x1v = epipolar_line_projection(x0.double(), x1.double(), F_gt)
    d = torch.sqrt(pixel_sampson(x0, x1v.detach(), E, K) + 1e-12).clamp(max=clip_px) / clip_px
    m = mask.double()
    return (d * m).sum(-1) / m.sum(-1).clamp(min=1.0)


def weighted_count(w: torch.Tensor, floor: float) -> torch.Tensor:
    """Number of correspondences with a finite weight ``w_i >= floor``: ``(B, N) -> (B,)`` int64."""
    return (torch.isfinite(w) & (w >= floor)).sum(-1)


class DeepFundamentalMatrix(nn.Module):
    """D-iteration learned IRLS for the essential matrix (see the module docstring).

    Args:
        cfg: :class:`DFMConfig`.
    """

    def __init__(self, cfg: DFMConfig | None = None) -> None:
        super().__init__()
        self.cfg = config_or_default(cfg, DFMConfig, "DeepFundamentalMatrix")
        c = self.cfg
        # network 0: points only; networks 1..D-1: points + previous weight + log residual
        self.nets = nn.ModuleList([WeightNet(4 if d == 0 else 6, c.hidden, c.blocks) for d in range(c.iterations)])

    def forward(self, x0: torch.Tensor, x1: torch.Tensor, K: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """Run the D iterations.

        Args:
            x0, x1: ``(B, N, 2)`` pixel correspondences (image i, image j).
            K: ``(B, 3, 3)`` intrinsics.
            mask: ``(B, N)`` bool, True for real correspondences (at least 8 per pair).

        Returns:
            ``E (D, B, 3, 3)`` float64 essential matrices per iteration, ``w (D, B, N)`` float64
            weights in (0, 1) (0 on padding), ``residual (D, B, N)`` float64
            Sampson distances (px^2) under each iteration's E.
        """
        check_batch("DeepFundamentalMatrix", x0, x1, K, mask)
        if int(mask.sum(-1).min()) < 8:
            raise ConfigError(f"DeepFundamentalMatrix: every pair needs >= 8 valid correspondences, got "
                              f"{mask.sum(-1).tolist()}")
        x0, x1, K = x0.double(), x1.double(), K.double()
        feat = point_features(x0, x1, K)
        Es, ws, rs = [], [], []
        w_prev = r_prev = None
        for d, net in enumerate(self.nets):
            if d == 0:
                f = feat
            else:
                wf, rf = (w_prev.detach(), r_prev.detach()) if self.cfg.detach_residuals else (w_prev, r_prev)
                f = torch.cat([feat, wf.float()[..., None],
                               torch.log1p(rf / self.cfg.residual_scale_px2).float()[..., None]], -1)
            logits = net(f, mask)  # the only part that runs under autocast
            with exact_geometry():
                w = torch.sigmoid(logits.double()) * mask.double()
                E = weighted_eight_point_torch(x0, x1, w, K0=K)
                r = pixel_sampson(x0, x1, E, K).masked_fill(~mask, 0.0)
            Es.append(E)
            ws.append(w)
            rs.append(r)
            w_prev, r_prev = w, r
        return {"E": torch.stack(Es), "w": torch.stack(ws), "residual": torch.stack(rs)}

    @exact_geometry()
    def loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Per-pair losses ``(B,)``: ``total``, ``e_dist`` and ``virt`` (means over iterations) and
        ``e_dist_last`` (final iteration). ``batch`` needs ``x0, x1, K, mask, E_gt``."""
        c = self.cfg
        E_gt = batch["E_gt"]
        ed = torch.stack([essential_distance(E, E_gt) for E in out["E"]])  # (D, B)
        vl = torch.stack([virtual_loss(batch["x0"], batch["x1"], batch["mask"], E, E_gt, batch["K"], c.virt_clip_px)
                          for E in out["E"]])
        total = (c.e_weight * ed + c.virt_weight * vl).mean(0)
        return {"total": total, "e_dist": ed.mean(0), "virt": vl.mean(0), "e_dist_last": ed[-1]}
