"""Optimal transport of the coarse scores: log-domain Sinkhorn (optionally with a dustbin) and mutual matches."""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import torch

__all__ = ["SinkhornResult", "log_sinkhorn", "mutual_matches", "sinkhorn"]

CHECK_EVERY = 10  # iterations between two marginal checks of :func:`sinkhorn`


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
    Z, log_mu, log_nu = _augment(scores, bin_score)
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(iters):
        u, v = _step(Z, u, v, log_mu, log_nu)
    return Z + u[:, :, None] + v[:, None, :]


class SinkhornResult(NamedTuple):
    """What :func:`sinkhorn` returns.

    Attributes:
        log_assignment: ``(B, M, N)`` (``(B, M + 1, N + 1)`` with a dustbin) ``log P``.
        iterations: row/column updates of the pair that took the most (those differentiated
            included); every pair of a batch stops at its own first check within ``tol``.
        marginal_error: ``(B,)`` the largest relative error of a row or column sum of ``P``
            against its marginal, ``max |P 1 / mu - 1|, |P^T 1 / nu - 1|``.
        converged: ``marginal_error <= tol`` for every pair (True with ``tol=None``).
    """

    log_assignment: torch.Tensor
    iterations: int
    marginal_error: torch.Tensor
    converged: bool


def sinkhorn(
    scores: torch.Tensor,
    max_iters: int,
    bin_score: torch.Tensor | None = None,
    tol: float | None = 1e-3,
    grad_iters: int = 20,
) -> SinkhornResult:
    """Log-domain Sinkhorn iterated until ``P`` meets its marginals (the paper's doubly stochastic ``P``).

    The marginals are those of :func:`log_sinkhorn`. With ``tol`` the iterations run without
    gradient until every row and column sum is within relative error ``tol`` of its marginal
    (checked every ``CHECK_EVERY`` iterations; each pair of a batch stops at its own check) or
    ``max_iters - grad_iters`` iterations are spent, in Sinkhorn's scaling form in float64 where
    the pair's score range allows (two matrix-vector products an iteration,
    :func:`_scaling_iterations`), else in the log domain; when gradients are recorded, ``grad_iters`` more iterations from those (detached)
    potentials are differentiated, so that the gradient is that of the converged plan at a
    memory cost independent of the iteration count. Reaching ``max_iters`` before ``tol``
    issues a warning and returns ``converged=False``. With ``tol=None`` exactly ``max_iters``
    iterations run, all differentiated (:func:`log_sinkhorn`).

    Args:
        scores: ``(B, M, N)`` scores ``S``.
        max_iters: the most row/column updates.
        bin_score: scalar tensor, the dustbin score; ``None`` for no dustbin.
        tol: relative marginal tolerance, or ``None`` for a fixed count.
        grad_iters: differentiated iterations after convergence (``tol`` given, gradient mode on).

    Returns:
        a :class:`SinkhornResult`.
    """
    if scores.ndim != 3:
        raise ValueError(f"sinkhorn: expected scores (B, M, N), got {tuple(scores.shape)}")
    if int(max_iters) < 1 or int(grad_iters) < 0:
        raise ValueError(f"sinkhorn: expected max_iters >= 1 and grad_iters >= 0, got {max_iters}, {grad_iters}")
    if tol is not None and not float(tol) > 0:
        raise ValueError(f"sinkhorn: expected tol > 0 or None, got {tol}")
    Z, log_mu, log_nu = _augment(scores, bin_score)
    if tol is None:
        u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
        for _ in range(max_iters):
            u, v = _step(Z, u, v, log_mu, log_nu)
        it = int(max_iters)
    else:
        tail = min(int(grad_iters), int(max_iters)) if torch.is_grad_enabled() and Z.requires_grad else 0
        it = 0
        with torch.no_grad():
            if _scaling_form_is_exact(Z):
                u, v, it = _scaling_iterations(Z.detach(), log_mu, log_nu, tol, max_iters - tail)
            else:
                u, v, it = _log_iterations(Z.detach(), log_mu, log_nu, tol, max_iters - tail)
        u, v = u.detach(), v.detach()
        for _ in range(tail):
            u, v = _step(Z, u, v, log_mu, log_nu)
        it += tail
    log_assign = Z + u[:, :, None] + v[:, None, :]
    with torch.no_grad():
        err = marginal_error(log_assign, log_mu, log_nu)
    converged = tol is None or bool((err <= tol).all())
    if not converged:
        warnings.warn(
            f"Sinkhorn reached its cap of {max_iters} iterations with a marginal error above {tol}; "
            "raise SparseEpiMatcherConfig.sinkhorn_iters (the outputs hold 'sinkhorn_error')",
            RuntimeWarning,
            stacklevel=2,
        )
    return SinkhornResult(log_assign, it, err, converged)


#: Largest score range (max - min of one pair) of the float64 scaling form: exp(-range) stays
#: a normal float64 far above its underflow at exp(-708).
SCALING_RANGE = 600.0


def _scaling_form_is_exact(Z: torch.Tensor) -> bool:
    Zd = Z.detach()
    rng = Zd.flatten(1).amax(1) - Zd.flatten(1).amin(1)
    return bool(torch.isfinite(rng).all() and (rng <= SCALING_RANGE).all())


def _log_iterations(
    Z: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor, tol: float, cap: int
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Log-domain iterations from zero potentials until every pair meets ``tol`` (at most ``cap``)."""
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    done = torch.zeros(Z.shape[0], dtype=torch.bool, device=Z.device)
    some, it = False, 0
    while it < cap:
        # a pair that met the tolerance keeps its potentials: each pair of a batch ends where
        # it would alone
        u_new, v_new = _step(Z, u, v, log_mu, log_nu)
        u, v = (torch.where(done[:, None], u, u_new), torch.where(done[:, None], v, v_new)) if some else (u_new, v_new)
        it += 1
        if it % CHECK_EVERY == 0:
            done = _plan_error(Z, u, v, log_mu, log_nu) <= tol
            some = bool(done.any())
            if bool(done.all()):
                break
    return u, v, it


def _scaling_iterations(
    Z: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor, tol: float, cap: int
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """The same iterations as :func:`_log_iterations` in Sinkhorn's scaling form, in float64.

    With ``K = exp(S - c)`` (``c`` the pair's largest score), ``a = mu / (K b)`` and
    ``b = nu / (K^T a)`` are the log-domain updates ``u = log a - c``, ``v = log b`` started from
    the same zero potentials: two matrix-vector products per iteration instead of two
    log-sum-exps over the matrix. Exact while ``exp(-range)`` is a normal float64 (the caller
    checks :data:`SCALING_RANGE`).
    """
    dtype = Z.dtype
    Z64 = Z.double()
    c = Z64.flatten(1).amax(1)[:, None, None]
    K = torch.exp(Z64 - c)
    Kt = K.transpose(1, 2).contiguous()
    mu, nu = log_mu.double().exp(), log_nu.double().exp()
    a, b = torch.ones_like(mu), torch.ones_like(nu)
    done = torch.zeros(Z.shape[0], dtype=torch.bool, device=Z.device)
    some, it = False, 0
    while it < cap:
        a_new = mu / (K @ b[..., None])[..., 0]
        b_new = nu / (Kt @ a_new[..., None])[..., 0]
        a, b = (torch.where(done[:, None], a, a_new), torch.where(done[:, None], b, b_new)) if some else (a_new, b_new)
        it += 1
        if it % CHECK_EVERY == 0:
            rows = (a * (K @ b[..., None])[..., 0] / mu).sub(1).abs().amax(1)
            cols = (b * (Kt @ a[..., None])[..., 0] / nu).sub(1).abs().amax(1)
            # a margin for the float32 log P this returns (its rounding: about 1e-5 relative)
            done = torch.maximum(rows, cols) <= 0.9 * tol
            some = bool(done.any())
            if bool(done.all()):
                break
    return (a.log() - c[:, :, 0]).to(dtype), b.log().to(dtype), it


def marginal_error(log_assign: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor) -> torch.Tensor:
    """``(B,)`` the largest relative error of a row or column sum of ``exp(log_assign)`` against ``mu`` / ``nu``."""
    rows = (torch.logsumexp(log_assign, dim=2) - log_mu).exp().sub(1).abs().amax(dim=1)
    cols = (torch.logsumexp(log_assign, dim=1) - log_nu).exp().sub(1).abs().amax(dim=1)
    return torch.maximum(rows, cols)


def _plan_error(
    Z: torch.Tensor, u: torch.Tensor, v: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor
) -> torch.Tensor:
    return marginal_error(Z + u[:, :, None] + v[:, None, :], log_mu, log_nu)


def _augment(scores: torch.Tensor, bin_score: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The (dustbin-augmented) score matrix and the log marginals ``log mu``, ``log nu``."""
    B, M, N = scores.shape
    if bin_score is None:
        return scores, scores.new_zeros(B, M), scores.new_full((B, N), math.log(M / N))
    b = bin_score.to(scores).expand(B, 1, 1)
    Z = torch.cat([torch.cat([scores, b.expand(B, M, 1)], 2), b.expand(B, 1, N + 1)], 1)
    log_mu = torch.cat([scores.new_zeros(B, M), scores.new_full((B, 1), math.log(N))], 1)
    log_nu = torch.cat([scores.new_zeros(B, N), scores.new_full((B, 1), math.log(M))], 1)
    return Z, log_mu, log_nu


def _step(
    Z: torch.Tensor, u: torch.Tensor, v: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """One row update then one column update (the columns are exact after it)."""
    u = log_mu - _logsumexp(Z + v[:, None, :], dim=2)
    return u, log_nu - _logsumexp(Z + u[:, :, None], dim=1)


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
