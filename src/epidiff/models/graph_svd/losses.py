"""Stage 3 training losses: ``F3 = w1 L_align + w2 L_epi + w3 L_svd`` of a GraphDiffSVD output (paper Sec. IV)."""

from __future__ import annotations

from typing import Any

import torch

from ...geometry.epipolar import sampson_distance
from ...geometry.precision import exact_geometry
from .config import GraphSVDConfig

__all__ = ["graph_svd_losses"]


@exact_geometry()
def graph_svd_losses(
    out: dict[str, Any],
    x0: torch.Tensor,
    x1: torch.Tensor,
    mask: torch.Tensor,
    F_gt: torch.Tensor,
    E_gt: torch.Tensor,
    cfg: GraphSVDConfig,
) -> dict[str, torch.Tensor]:
    """Per-sample losses ``F3 = w1 L_align + w2 L_epi + w3 L_svd`` (paper Sec. IV), averaged over passes.

    With ``s_i`` the ground-truth Sampson distance (px^2, ``F_gt``) of correspondence i,
    ``c = sampson_clamp_px2``, ``w_mi`` the weights of hypothesis m and ``p_m`` the soft-min
    selection probabilities:

    - ``L_align = mean_m sum_i w_mi min(s_i, c) / c / sum_i w_mi``: the weighted mean truncated
      GT-Sampson distance, in [0, 1]; low when the weights concentrate on true inliers.
    - ``L_epi`` (``epi_mode="bce"``, default): binary cross-entropy of the consensus weights
      ``wbar_i = mean_m w_mi`` against labels ``y_i = [s_i < label_threshold_px2]``, mean over the
      real correspondences (the epipolar residual under the true geometry made a per-point
      target). ``epi_mode="residual"``: ``sum_m p_m sum_i w_mi min(s^est_mi, c) / c / sum_i w_mi``,
      the weighted truncated Sampson residual under each ESTIMATED ``E_m``, soft-selected.
    - ``L_svd = sum_m p_m min(||E_m - E_gt||_F, ||E_m + E_gt||_F)`` with both unit-Frobenius
      (E is defined up to sign), in [0, sqrt(2)].

    Args:
        out: :meth:`GraphDiffSVD.forward` output.
        x0, x1: ``(B, N, 2)`` pixels; mask: ``(B, N)`` bool.
        F_gt: ``(B, 3, 3)`` ground-truth fundamental matrix (pixels).
        E_gt: ``(B, 3, 3)`` ground-truth essential matrix.
        cfg: the weights and thresholds.

    Returns:
        dict of ``(B,)`` tensors: ``total``, ``align``, ``epi``, ``svd``.
    """
    dt = torch.float64
    m = mask.to(dt)
    s_gt = sampson_distance(x0.to(dt), x1.to(dt), F_gt.to(dt))
    c = cfg.sampson_clamp_px2
    sc = s_gt.clamp(max=c) / c * m
    y = (s_gt < cfg.label_threshold_px2).to(dt)
    Eg = E_gt.to(dt)
    Eg = Eg / Eg.flatten(1).norm(dim=1).clamp_min(1e-30)[:, None, None]
    nreal = m.sum(-1).clamp_min(1.0)
    acc = {"align": 0.0, "epi": 0.0, "svd": 0.0}
    for p in out["passes"]:
        w, prob, E = p["weights"], p["prob"], p["E"]
        wsum = w.sum(-1).clamp_min(1e-12)
        acc["align"] = acc["align"] + ((w * sc[:, None]).sum(-1) / wsum).mean(1)
        if cfg.epi_mode == "bce":
            wbar = w.mean(1).clamp(1e-6, 1 - 1e-6)
            bce = -(y * torch.log(wbar) + (1 - y) * torch.log1p(-wbar))
            acc["epi"] = acc["epi"] + (bce * m).sum(-1) / nreal
        else:
            se = p["sampson"].clamp(max=c) / c * m[:, None]
            acc["epi"] = acc["epi"] + (prob * (w * se).sum(-1) / wsum).sum(1)
        En = E / E.flatten(2).norm(dim=2).clamp_min(1e-30)[..., None, None]
        d = torch.minimum((En - Eg[:, None]).flatten(2).norm(dim=2), (En + Eg[:, None]).flatten(2).norm(dim=2))
        acc["svd"] = acc["svd"] + (prob * d).sum(1)
    n = len(out["passes"])
    res = {k: v / n for k, v in acc.items()}
    res["total"] = cfg.w_align * res["align"] + cfg.w_epi * res["epi"] + cfg.w_svd * res["svd"]
    return res
