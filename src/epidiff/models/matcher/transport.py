"""Optimal transport of the coarse scores: log-domain Sinkhorn (optionally with a dustbin) and mutual matches."""

from __future__ import annotations

import math

import torch

__all__ = ["log_sinkhorn", "mutual_matches"]


def log_sinkhorn(scores: torch.Tensor, iters: int, bin_score: torch.Tensor | None = None) -> torch.Tensor:
    """Log-domain Sinkhorn normalisation (Cuturi 2013; SuperGlue's optimal transport).

    Without a dustbin the result is ``log P`` with ``P 1 = 1`` and ``P^T 1 = M / N`` (doubly
    stochastic for ``M = N``, paper ``P_1 1 = 1, P_1^T 1 = 1``). With ``bin_score`` the score
    matrix is augmented by a dustbin row and column of that score; real rows and columns have
    marginal 1, the dustbin row ``N`` and the dustbin column ``M`` (SuperGlue eq. 8).

    Args:
        scores: ``(B, M, N)`` scores ``S``.
        iters: number of alternating row/column updates (the last one fixes the columns).
        bin_score: scalar tensor, the dustbin score; ``None`` for no dustbin.

    Returns:
        ``(B, M, N)`` or, with a dustbin, ``(B, M + 1, N + 1)`` log assignment.
    """
    if scores.ndim != 3:
        raise ValueError(f"log_sinkhorn: expected scores (B, M, N), got {tuple(scores.shape)}")
    B, M, N = scores.shape
    log_mu = scores.new_zeros(B, M)
    log_nu = scores.new_full((B, N), math.log(M / N))
    Z = scores
    if bin_score is not None:
        b = bin_score.to(scores).expand(B, 1, 1)
        Z = torch.cat([torch.cat([scores, b.expand(B, M, 1)], 2), b.expand(B, 1, N + 1)], 1)
        log_mu = torch.cat([scores.new_zeros(B, M), scores.new_full((B, 1), math.log(N))], 1)
        log_nu = torch.cat([scores.new_zeros(B, N), scores.new_full((B, 1), math.log(M))], 1)
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - _logsumexp(Z + v[:, None, :], dim=2)
        v = log_nu - _logsumexp(Z + u[:, :, None], dim=1)
    return Z + u[:, :, None] + v[:, None, :]


def _logsumexp(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``log sum exp`` over ``dim`` with terms below ``e^-80`` of the maximum flushed to ``e^-80``.

    Sharp score matrices (small temperature) put most terms far below the maximum, where
    ``exp`` underflows through denormal numbers, which are very slow on CPUs; the flush changes
    the sum by less than ``N e^-80`` relative. The gradient is the softmax, as for
    ``torch.logsumexp``.
    """
    m = x.detach().amax(dim=dim, keepdim=True)
    return (m + torch.log(torch.exp((x - m).clamp_min(-80.0)).sum(dim=dim, keepdim=True))).squeeze(dim)


def mutual_matches(P: torch.Tensor, tau: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mutual nearest neighbours of an assignment matrix above a threshold.

    ``(i, j)`` is a match when ``j = argmax_j' P[i, j']``, ``i = argmax_i' P[i', j]`` and
    ``P[i, j] > tau``.

    Args:
        P: ``(B, M, N)`` assignment probabilities (without dustbin).
        tau: threshold.

    Returns:
        ``matches0 (B, M)`` int64 partner in image 1 or -1, ``matches1 (B, N)`` likewise,
        ``scores0 (B, M)`` ``P[i, matches0[i]]`` (0 where unmatched).
    """
    if P.ndim != 3:
        raise ValueError(f"mutual_matches: expected P (B, M, N), got {tuple(P.shape)}")
    max0, idx0 = P.max(dim=2)
    _, idx1 = P.max(dim=1)
    ar0 = torch.arange(P.shape[1], device=P.device)
    ar1 = torch.arange(P.shape[2], device=P.device)
    mutual0 = idx1.gather(1, idx0) == ar0
    mutual1 = idx0.gather(1, idx1) == ar1
    valid0 = mutual0 & (max0 > tau)
    valid1 = mutual1 & (valid0.gather(1, idx1))
    matches0 = torch.where(valid0, idx0, idx0.new_full((), -1))
    matches1 = torch.where(valid1, idx1, idx1.new_full((), -1))
    return matches0, matches1, torch.where(valid0, max0, max0.new_zeros(()))
