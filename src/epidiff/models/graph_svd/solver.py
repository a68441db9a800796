"""Stage 3 solver: weighted SVD hypotheses, their selection, the pose with chirality and the metric scale.

Per hypothesis (:func:`weighted_svd_hypotheses`): Hartley-normalised weighted 8-point in
float64 (H&Z Alg. 11.1 with weights), projection onto the essential manifold (singular values
(1, 1, 0), H&Z Thm 9.19), both differentiable (``epidiff.geometry.solvers``, guarded SVD
backward). Each hypothesis is scored by its weighted, truncated Sampson residual, weighted by
the consensus weights (mean over the M heads, so a head cannot win by weighting 8 points
only); selection is the hard argmin at inference and a soft-min (softmax of
``-log(score) / select_temperature``) in the losses. Pose (:func:`selected_pose`): four-solution
decomposition with the chirality test on the weighted inliers; metric translation by weighted
least squares of the lifted points' ray constraints (:func:`metric_scale_torch`, the last step
of ``epidiff.eval.metrics.stereo_scale``). Everything here is float64 with autocast off
(:func:`epidiff.geometry.precision.exact_geometry`).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ...errors import ConfigError
from ...geometry.epipolar import DEFAULT_EPS, fundamental_from_essential, sampson_distance, sampson_terms
from ...geometry.precision import exact_geometry
from ...geometry.solvers import decompose_essential, triangulate, weighted_eight_point_torch
from .config import GraphSVDConfig

__all__ = [
    "truncated_score",
    "weighted_svd_hypotheses",
    "reweighted_essential",
    "metric_scale_torch",
    "masked_median",
    "selected_pose",
]


def truncated_score(w: Tensor, s: Tensor, clamp_px2: float) -> Tensor:
    """Score of a hypothesis: the ``w``-weighted mean of the Sampson distances ``s`` truncated at ``clamp_px2``
    (over the last axis; ``w`` broadcasts against ``s``)."""
    return (w * s.clamp(max=clamp_px2)).sum(-1) / w.sum(-1).clamp_min(1e-30)


@exact_geometry()
def weighted_svd_hypotheses(
    x0: torch.Tensor,
    x1: torch.Tensor,
    K: torch.Tensor,
    w: torch.Tensor,
    mask: torch.Tensor,
    clamp_px2: float,
    temperature: float,
    weight_floor: float = 1e-6,
) -> dict[str, torch.Tensor]:
    """M weighted 8-point essential matrices, their scores and the soft-min selection (float64).

    ``E_m = proj_E(8pt(x0, x1; w_m + floor))`` (K-normalised, Hartley-normalised, weighted);
    ``s_mi`` = Sampson distance (px^2) of correspondence i under ``F_m = K^-T E_m K^-1``;
    ``score_m = sum_i wbar_i min(s_mi, c) / sum_i wbar_i`` with the consensus weights
    ``wbar = mean_m w_m``; ``p = softmax_m(-log(score_m) / temperature)``.

    Args:
        x0, x1: ``(B, N, 2)`` pixels of images i and j (padding arbitrary, finite).
        K: ``(B, 3, 3)`` intrinsics.
        w: ``(B, M, N)`` non-negative weights.
        mask: ``(B, N)`` bool real correspondences.
        clamp_px2: truncation ``c`` of the Sampson distances.
        temperature: soft-min temperature.
        weight_floor: added to real weights inside the solve.

    Returns:
        dict ``E (B, M, 3, 3)`` essential (singular values (1, 1, 0)), ``sampson (B, M, N)`` px^2,
        ``score (B, M)`` px^2, ``prob (B, M)``, ``best (B,)`` argmin index.
    """
    if w.ndim != 3 or x0.ndim != 3 or w.shape[0] != x0.shape[0] or w.shape[2] != x0.shape[1]:
        raise ConfigError(
            f"weighted_svd_hypotheses: expected x0 (B, N, 2) and w (B, M, N), got {tuple(x0.shape)}, {tuple(w.shape)}"
        )
    B, M, N = w.shape
    dt = torch.float64
    x0, x1, K, w = x0.to(dt), x1.to(dt), K.to(dt), w.to(dt)
    m = mask.to(dt)
    wf = (w + weight_floor) * m[:, None]
    xa = x0[:, None].expand(B, M, N, 2).reshape(B * M, N, 2)
    xb = x1[:, None].expand(B, M, N, 2).reshape(B * M, N, 2)
    Kb = K[:, None].expand(B, M, 3, 3).reshape(B * M, 3, 3)
    E = weighted_eight_point_torch(xa, xb, wf.reshape(B * M, N), Kb).reshape(B, M, 3, 3)
    Fm = fundamental_from_essential(E, K[:, None])
    s = sampson_distance(x0[:, None], x1[:, None], Fm)  # (B, M, N)
    wbar = w.mean(1) * m + weight_floor * m
    score = truncated_score(wbar[:, None], s, clamp_px2)
    prob = torch.softmax(-torch.log(score + 1e-12) / temperature, dim=1)
    return {"E": E, "sampson": s, "score": score, "prob": prob, "best": score.argmin(1)}


@exact_geometry()
def reweighted_essential(
    E: Tensor, x0: Tensor, x1: Tensor, K: Tensor, w: Tensor, mask: Tensor, steps: int, sigma_px: float, clamp_px2: float
) -> Tensor:
    """The selected hypothesis polished by iteratively reweighted 8-point solves (float64).

    Step k solves the weighted 8-point with ``w_i / ((1 + s_i / sigma^2) g_i)`` under the previous
    iterate: a Cauchy kernel on the Sampson distance ``s_i = r_i^2 / g_i`` (px^2; ``r_i`` the
    algebraic residual, ``g_i`` its squared gradient), the ``1 / g_i`` turning the algebraic error
    that the 8-point minimises into the Sampson error (H&Z Sec. 11.4.3); of ``E`` and its ``steps``
    iterates the one with the lowest score of :func:`weighted_svd_hypotheses` (``w``-weighted mean
    truncated Sampson) is returned, so the polish never scores worse than the network's solve.

    Args:
        E: ``(B, 3, 3)`` essential matrices; x0, x1: ``(B, N, 2)`` pixels; K: ``(B, 3, 3)``.
        w: ``(B, N)`` the selected hypothesis' weights; mask: ``(B, N)`` real correspondences.
        steps: reweighting steps (0 returns ``E``); sigma_px: kernel width (px).
        clamp_px2: truncation of the Sampson distances in the score.

    Returns:
        ``(B, 3, 3)`` essential matrices.
    """
    if steps == 0:
        return E
    dt = torch.float64
    x0, x1, K, E = x0.to(dt), x1.to(dt), K.to(dt), E.to(dt)
    wm = w.to(dt) * mask.to(dt)

    def sampson(E_: Tensor) -> tuple[Tensor, Tensor]:
        """Sampson distances (px^2) and the squared gradients of the algebraic residuals."""
        num, g = sampson_terms(x0, x1, fundamental_from_essential(E_, K))
        return num / (g + DEFAULT_EPS), g

    best, (s, g) = E, sampson(E)
    best_score = truncated_score(wm, s, clamp_px2)
    for _ in range(steps):
        wk = wm / ((1.0 + s / sigma_px**2) * g.clamp_min(1e-30))
        E = weighted_eight_point_torch(x0, x1, wk / wk.amax(-1, keepdim=True).clamp_min(1e-300), K)
        s, g = sampson(E)
        sc = truncated_score(wm, s, clamp_px2)
        better = (sc < best_score) & torch.isfinite(E).flatten(1).all(1)
        best = torch.where(better[:, None, None], E, best)
        best_score = torch.where(better, sc, best_score)
    return best


@exact_geometry()
def metric_scale_torch(
    P: torch.Tensor, x1n: torch.Tensor, R: torch.Tensor, t: torch.Tensor, w: torch.Tensor
) -> torch.Tensor:
    """Weighted least-squares metric scale of a unit translation from lifted points (differentiable).

    With ``u = [x1n, 1]``, ``a = u x (R P)``, ``b = u x t`` and ``n = |u| |P|``, the point
    ``R P + s t`` lies on the ray ``u`` when ``a + s b = 0``; ``s = -sum w a.b / n^2 /
    sum w b.b / n^2`` (step 3 of ``epidiff.eval.metrics.stereo_scale``, with the network's
    weights in place of the median-based inlier set).

    Args:
        P: ``(B, N, 3)`` points in camera i (metres; rows with zero weight are ignored).
        x1n: ``(B, N, 2)`` normalised coordinates in image j.
        R: ``(B, 3, 3)``, t: ``(B, 3)`` unit, of ``X_j = R X_i + t``.
        w: ``(B, N)`` non-negative weights (0 for invalid depth / outliers).

    Returns:
        ``(B,)`` scale in metres, NaN where no weighted point constrains it.
    """
    u = torch.cat([x1n, torch.ones_like(x1n[..., :1])], -1)
    a = torch.linalg.cross(u, P @ R.transpose(-1, -2))
    b = torch.linalg.cross(u, t[:, None].expand_as(u))
    n2 = ((u * u).sum(-1) * (P * P).sum(-1)).clamp_min(1e-30)
    num = (w * (a * b).sum(-1) / n2).sum(-1)
    den = (w * (b * b).sum(-1) / n2).sum(-1)
    ok = den > 1e-12
    return torch.where(ok, -num / den.clamp_min(1e-12), torch.full_like(den, float("nan")))


@exact_geometry()
def _chirality(
    E: torch.Tensor, x0n: torch.Tensor, x1n: torch.Tensor, use: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(R, t, n_front)`` of the decomposition with most ``use`` points in front of both cameras."""
    Rs, ts = decompose_essential(E)  # (B, 4, 3, 3), (B, 4, 3)
    eye = torch.eye(3, 4, dtype=E.dtype, device=E.device).expand(Rs.shape[:2] + (3, 4))
    P1 = torch.cat([Rs, ts[..., None]], -1).detach()
    X = triangulate(eye, P1, x0n[:, None].detach(), x1n[:, None].detach())  # (B, 4, N, 3)
    z0 = X[..., 2]
    z1 = (X @ Rs.detach().transpose(-1, -2))[..., 2] + ts.detach()[..., None, 2]
    good = (z0 > 0) & (z1 > 0) & torch.isfinite(z0) & torch.isfinite(z1) & use[:, None]
    cnt = good.sum(-1)
    k = cnt.argmax(-1)
    ar = torch.arange(E.shape[0], device=E.device)
    return Rs[ar, k], ts[ar, k], cnt[ar, k]


def masked_median(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Median over the last axis of the entries where ``m`` (NaN where none)."""
    return torch.nanmedian(torch.where(m, v, torch.full_like(v, float("nan"))), dim=-1).values


@exact_geometry()
def selected_pose(
    cfg: GraphSVDConfig,
    out: dict[str, Any],
    x0: Tensor,
    x1: Tensor,
    x0n: Tensor,
    x1n: Tensor,
    P: Tensor,
    valid: Tensor,
    mask: Tensor,
) -> dict[str, Tensor]:
    """R, t (chirality on the weighted inliers), metric scale and the failure flags of the selected hypothesis.

    ``out`` holds ``E (B, 3, 3)`` and its weights ``w_sel (B, N)``; the entries returned are those
    :meth:`epidiff.models.graph_svd.GraphDiffSVD.forward` adds with its pose.
    """
    E, w = out["E"], out["w_sel"]
    inl = (w > cfg.inlier_weight) & mask
    R, t, n_front = _chirality(E, x0n, x1n, inl)
    ws = torch.where(inl & valid & (P[..., 2] > 0), w, torch.zeros_like(w))
    scale = metric_scale_torch(P, x1n, R, t, ws)
    n_active = ((w > cfg.min_weight) & mask).sum(-1)
    flow = masked_median((x1 - x0).norm(dim=-1), mask).nan_to_num(0.0)
    finite = torch.isfinite(E).flatten(1).all(1) & torch.isfinite(w).all(1)
    fail = torch.zeros_like(n_active)
    fail = torch.where(n_front < 5, torch.full_like(fail, 4), fail)
    fail = torch.where(~finite, torch.full_like(fail, 3), fail)
    fail = torch.where(flow < cfg.min_flow_px, torch.full_like(fail, 2), fail)
    fail = torch.where(n_active < cfg.min_active, torch.full_like(fail, 1), fail)
    return {
        "R": R,
        "t": t,
        "scale": scale,
        "t_metric": scale[:, None] * t,
        "n_active": n_active,
        "n_front": n_front,
        "median_flow_px": flow,
        "ok": fail == 0,
        "fail": fail,
    }
