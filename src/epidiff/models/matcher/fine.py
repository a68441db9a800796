"""Coarse to fine: the keypoints of the matched tokens, and the top-K matches the matcher returns.

Trunk ``"resnet34"`` (:func:`patch_projection`, step 7 of the package docstring): a fine
soft-argmax in a window around the partner token, the matches scored by the cosine similarity of
their patches. Trunk ``"xfeat"`` (:func:`keypoint_matches`, step 7'): mutual nearest XFeat
keypoints inside the matched token cells, scored by their descriptor similarity.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ...geometry.precision import exact_float, exact_geometry
from ..xfeat_trunk import match_in_cells
from .config import SparseEpiMatcherConfig
from .grid import sample_points

__all__ = ["patch_offsets", "patch_projection", "keypoint_matches"]

Feats = dict[str, torch.Tensor]


def patch_offsets(cfg: SparseEpiMatcherConfig, like: torch.Tensor) -> torch.Tensor:
    """``(P, 2)`` window offsets in network pixels, ``(u - (p - 1) / 2) * fine_stride``."""
    p, s = cfg.patch_size, cfg.fine_stride
    r = (torch.arange(p, dtype=like.dtype, device=like.device) - (p - 1) / 2.0) * s
    oy, ox = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([ox, oy], -1).reshape(-1, 2)


@exact_geometry()
def patch_projection(
    cfg: SparseEpiMatcherConfig, f0: Feats, f1: Feats, c: torch.Tensor, partner: torch.Tensor, matches0: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Fine keypoints and the top-K matches of the ResNet trunk.

    Args:
        cfg: the matcher's configuration.
        f0, f1: :meth:`SparseEpiMatcher.extract` features of both images (``fine`` is read).
        c: ``(M, 2)`` token centres (network px).
        partner: ``(B, M)`` ``argmax_j P_ij``; matches0: ``(B, M)`` mutual matches (-1: none).

    Returns:
        The fine entries of :meth:`SparseEpiMatcher.match_features`.

    Everything here is float32 with autocast off, the fine feature maps brought to float32 first:
    the bilinear samples, the similarities and the soft-argmax decide the keypoint positions and
    the top-K, and in bfloat16 they moved the fine keypoints by the rounding of the similarity
    (about 0.4 %, amplified by ``1 / fine_temperature``), differently on CPUs with and without
    native bfloat16 kernels.
    """
    f0, f1 = {"fine": exact_float(f0["fine"])}, {"fine": exact_float(f1["fine"])}
    B, M = partner.shape
    c0 = c.expand(B, M, 2)
    # patch projection: fine soft-argmax around the partner token (batched over B x M)
    off = patch_offsets(cfg, c)  # (Pw, 2)
    hw = cfg.image_hw
    c1 = c[partner]  # (B, M, 2)
    center0 = F.normalize(sample_points(f0["fine"], c0, hw), dim=-1)  # (B, M, C)
    win0 = sample_points(f0["fine"], c0[:, :, None] + off, hw)  # (B, M, Pw, C)
    win1 = sample_points(f1["fine"], c1[:, :, None] + off, hw)
    sim = torch.einsum("bmc,bmpc->bmp", center0, F.normalize(win1, dim=-1))
    weight = torch.softmax(sim / cfg.fine_temperature, dim=-1)
    x1 = c1 + weight @ off
    H, W = hw
    x1 = torch.stack([x1[..., 0].clamp(-0.5, W - 0.5), x1[..., 1].clamp(-0.5, H - 0.5)], -1)
    patch1 = sample_points(f1["fine"], x1[:, :, None] + off, hw)
    psim = F.cosine_similarity(win0.flatten(2), patch1.flatten(2), dim=-1, eps=1e-8)

    # top-K of the valid matches by patch similarity
    K = min(cfg.top_k, M)
    valid = matches0 >= 0
    rank = torch.where(valid, psim.detach(), psim.new_full((), -float("inf")))
    _, idx = rank.topk(K, dim=1)
    g2 = idx[..., None].expand(B, K, 2)
    desc1 = F.normalize(sample_points(f1["fine"], x1, hw), dim=-1)
    gC = idx[..., None].expand(B, K, center0.shape[-1])
    return {
        "fine_keypoints1": x1,
        "fine_confidence0": weight.max(dim=-1).values,
        "patch_similarity0": psim,
        "keypoints0": c0.gather(1, g2),
        "keypoints1": x1.gather(1, g2),
        "scores": psim.gather(1, idx),
        "match_mask": valid.gather(1, idx),
        "matches_before_top_k": valid.sum(1),
        "match_indices": idx,
        "descriptors0": center0.gather(1, gC),
        "descriptors1": desc1.gather(1, gC),
    }


@exact_geometry()
def keypoint_matches(
    cfg: SparseEpiMatcherConfig, f0: Feats, f1: Feats, partner: torch.Tensor, matches0: torch.Tensor, c: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Keypoint matches inside the matched token cells (trunk ``"xfeat"``, package docstring 7').

    Args: as :func:`patch_projection` (``keypoints``, ``keypoint_scores`` and ``keypoint_descriptors``
    of ``f0``, ``f1`` are read).

    Returns:
        The fine entries of :meth:`SparseEpiMatcher.match_features` for this trunk (float32 with
        autocast off, as :func:`patch_projection`).
    """
    f0, f1 = ({k: exact_float(v) for k, v in f.items()} for f in (f0, f1))
    kp0, kp1 = f0["keypoints"], f1["keypoints"]
    B, M, n, _ = kp0.shape
    target, sim, matched = match_in_cells(
        partner,
        cfg.grid_hw,
        f0["keypoint_descriptors"],
        f0["keypoint_scores"] > 0,
        f1["keypoint_descriptors"],
        f1["keypoint_scores"] > 0,
        int(cfg.xfeat_search_radius),
    )
    matched = matched & (matches0 >= 0)[..., None]
    C = f0["keypoint_descriptors"].shape[-1]
    flat1 = kp1.reshape(B, M * n, 2)
    x1 = flat1.gather(1, target.clamp_min(0).reshape(B, -1, 1).expand(-1, -1, 2)).reshape(B, M, n, 2)
    d1 = f1["keypoint_descriptors"].reshape(B, M * n, C)
    d1 = d1.gather(1, target.clamp_min(0).reshape(B, -1, 1).expand(-1, -1, C)).reshape(B, M, n, C)
    neg = sim.new_full((), -float("inf"))
    sim = torch.where(matched, sim, neg)
    # per token: its most similar keypoint match (for the loss and the diagnostics)
    best, slot = sim.max(dim=2)
    has = torch.isfinite(best)
    g = slot[..., None, None].expand(B, M, 1, 2)
    fine0 = torch.where(has[..., None], kp0.gather(2, g)[:, :, 0], c.expand(B, M, 2))
    fine1 = torch.where(has[..., None], x1.gather(2, g)[:, :, 0], c[partner])
    # rows: every (cell, slot), top-K by similarity
    R = M * n
    K = min(cfg.top_k, R)
    flat_sim = sim.reshape(B, R)
    _, idx = flat_sim.topk(K, dim=1)
    g2 = idx[..., None].expand(B, K, 2)
    gC = idx[..., None].expand(B, K, C)
    return {
        "fine_keypoints0": fine0,
        "fine_keypoints1": fine1,
        "fine_valid0": has,
        "fine_confidence0": torch.where(has, best, best.new_zeros(())),
        "patch_similarity0": torch.where(has, best, best.new_full((), -1.0)),
        "keypoints0": kp0.reshape(B, R, 2).gather(1, g2),
        "keypoints1": x1.reshape(B, R, 2).gather(1, g2),
        "scores": torch.where(matched.reshape(B, R), flat_sim, flat_sim.new_full((), -1.0)).gather(1, idx),
        "match_mask": matched.reshape(B, R).gather(1, idx),
        "matches_before_top_k": matched.reshape(B, R).sum(1),
        "match_indices": torch.div(idx, n, rounding_mode="floor"),
        "descriptors0": f0["keypoint_descriptors"].reshape(B, R, C).gather(1, gC),
        "descriptors1": d1.reshape(B, R, C).gather(1, gC),
    }
