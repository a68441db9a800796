"""The Stage 3 network: Graph Propagation Transformer whose weight heads feed the weighted SVD solver.

Per correspondence the network sees the normalised coordinates ``K^-1 x`` of both images, the
flow between them, the lifted 3-D point of image i (or zeros) with its validity flag, an optional
matcher score and, from the second pass on, the Sampson residual under the previous pass's
selected essential matrix. Two token streams run edge-masked self-attention, one on the 3-D
Steiner graph and one on the 2-D kNN graph (:mod:`epidiff.models.graph_batch`), then
cross-attention between the two streams (each token of one stream attends to all tokens of the
other). A head gives per-correspondence logits for ``M`` hypotheses; weights are
``sigmoid(logit)`` (independent inlier probabilities: the weighted 8-point is invariant to the
scale of the weights, and a sigmoid lets "how many correspondences carry weight" be read off
for the degeneracy check; padding has weight 0). The hypotheses, their selection and the pose
are :mod:`epidiff.models.graph_svd.solver`'s.

Passes: the transformer runs ``n_iters`` times with shared weights; pass ``k > 0`` gets the
residuals of pass ``k - 1`` (detached) as input features (residual feedback; an interpretation:
the paper does not describe the internal schedule).

Precision: only the transformer runs under ``torch.autocast``; coordinates, the solver, the
scores and the pose are float64 with autocast off
(:func:`epidiff.geometry.precision.exact_geometry`).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F_
from torch import Tensor, nn

from ...errors import ConfigError
from ...geometry.epipolar import normalize_with_K
from .config import GraphSVDConfig
from .solver import masked_median, reweighted_essential, selected_pose, weighted_svd_hypotheses

__all__ = ["GraphDiffSVD", "N_FEATURES"]

#: Input features per correspondence (see :func:`_features`).
N_FEATURES = 13


class _Attention(nn.Module):
    """Pre-norm multi-head attention ``x + W_o softmax(q k^T / sqrt(d) | allow) v`` (residual)."""

    def __init__(self, d: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.h, self.p = heads, dropout
        self.nq, self.nk = nn.LayerNorm(d), nn.LayerNorm(d)
        self.q, self.kv, self.o = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, allow: torch.Tensor | None) -> torch.Tensor:
        B, N, D = x.shape
        q = self.q(self.nq(x)).view(B, N, self.h, -1).transpose(1, 2)
        k, v = self.kv(self.nk(ctx)).view(B, ctx.shape[1], 2, self.h, -1).permute(2, 0, 3, 1, 4)
        y = F_.scaled_dot_product_attention(
            q, k, v, attn_mask=None if allow is None else allow[:, None], dropout_p=self.p if self.training else 0.0
        )
        return x + self.o(y.transpose(1, 2).reshape(B, N, D))


class _FFN(nn.Module):
    def __init__(self, d: int, mult: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(d), nn.Linear(d, mult * d), nn.GELU(), nn.Dropout(dropout), nn.Linear(mult * d, d)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class _Block(nn.Module):
    """Self-attention on the 3-D Steiner graph and on the 2-D kNN graph, cross-attention, FFNs."""

    def __init__(self, c: GraphSVDConfig) -> None:
        super().__init__()
        d, h, p = c.d_model, c.n_heads, c.dropout
        self.self3, self.self2 = _Attention(d, h, p), _Attention(d, h, p)
        self.cross32, self.cross23 = _Attention(d, h, p), _Attention(d, h, p)
        self.ffn3, self.ffn2 = _FFN(d, c.ffn_mult, p), _FFN(d, c.ffn_mult, p)

    def forward(self, h3: Tensor, h2: Tensor, m3: Tensor, m2: Tensor, mc: Tensor | None) -> tuple[Tensor, Tensor]:
        h3, h2 = self.self3(h3, h3, m3), self.self2(h2, h2, m2)
        h3, h2 = self.cross32(h3, h2, mc), self.cross23(h2, h3, mc)
        return self.ffn3(h3), self.ffn2(h2)


def _features(
    x0n: Tensor,
    x1n: Tensor,
    P: Tensor,
    valid: Tensor,
    mask: Tensor,
    scores: Tensor | None,
    res: Tensor | None,
    c: GraphSVDConfig,
) -> torch.Tensor:
    """``(B, N, 13)`` float32: x0n, x1n, flow / median |flow|, P / median z, valid, score,
    log1p(residual / clamp), has-residual flag; zero on padding."""
    flow = x1n - x0n
    fs = masked_median(flow.norm(dim=-1), mask).nan_to_num(1.0).clamp_min(1e-6)
    v = valid & mask
    zs = masked_median(P[..., 2], v).nan_to_num(1.0).clamp_min(1e-6)
    Pn = torch.where(v[..., None], P / zs[:, None, None], torch.zeros_like(P))
    sc = scores if (scores is not None and c.use_scores) else torch.zeros_like(flow[..., 0])
    if res is None:
        r, has = torch.zeros_like(sc), torch.zeros_like(sc)
    else:
        r, has = torch.log1p(res / c.sampson_clamp_px2), torch.ones_like(sc)
    f = torch.cat(
        [
            x0n,
            x1n,
            flow / fs[:, None, None],
            Pn,
            v[..., None].to(flow.dtype),
            sc[..., None],
            r[..., None],
            has[..., None],
        ],
        -1,
    )
    return (f * mask[..., None]).float()


class GraphDiffSVD(nn.Module):
    """Graph Propagation Transformer + weighted differentiable SVD (module docstring)."""

    def __init__(self, cfg: GraphSVDConfig | None = None) -> None:
        super().__init__()
        self.cfg = c = cfg or GraphSVDConfig()
        d = c.d_model
        self.emb3 = nn.Sequential(nn.Linear(N_FEATURES, d), nn.GELU(), nn.Linear(d, d))
        self.emb2 = nn.Sequential(nn.Linear(N_FEATURES, d), nn.GELU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList(_Block(c) for _ in range(c.n_layers))
        self.head = nn.Sequential(nn.LayerNorm(2 * d), nn.Linear(2 * d, d), nn.GELU(), nn.Linear(d, c.n_hyp))

    def _pass(self, feats: torch.Tensor, m3: torch.Tensor, m2: torch.Tensor, mc: torch.Tensor | None) -> torch.Tensor:
        h3, h2 = self.emb3(feats), self.emb2(feats)
        for blk in self.blocks:
            h3, h2 = blk(h3, h2, m3, m2, mc)
        return self.head(torch.cat([h3, h2], -1)).transpose(1, 2)  # (B, M, N)

    def forward(
        self,
        x0: torch.Tensor,
        x1: torch.Tensor,
        K: torch.Tensor,
        P: torch.Tensor,
        valid: torch.Tensor,
        mask: torch.Tensor,
        mask3d: torch.Tensor,
        mask2d: torch.Tensor,
        scores: torch.Tensor | None = None,
        with_pose: bool | None = None,
    ) -> dict[str, Any]:
        """Weights, hypotheses, selection and (optionally) pose of a padded batch.

        Args:
            x0, x1: ``(B, N, 2)`` pixels of images i and j (ORIGINAL resolution).
            K: ``(B, 3, 3)`` intrinsics (shared by both images).
            P: ``(B, N, 3)`` lifted points of image i, metres (any value where not valid).
            valid: ``(B, N)`` bool depth known; mask: ``(B, N)`` bool real correspondences.
            mask3d, mask2d: ``(B, N, N)`` bool graph masks (:mod:`epidiff.models.graph_batch`).
            scores: ``(B, N)`` matcher scores (used when ``cfg.use_scores``).
            with_pose: compute R, t, scale and the failure flags (default: in eval mode).

        Returns:
            dict: ``passes`` (list per pass of ``logits (B, M, N)``, ``weights``, and the entries of
            :func:`weighted_svd_hypotheses`), the last pass's ``weights``, ``E_hyp``, ``score``,
            ``prob``, ``best``, ``E (B, 3, 3)`` of the selected hypothesis (with pose: polished by
            ``cfg.pose_irls_steps`` reweighted solves) and ``w_sel (B, N)`` its
            weights; with pose also ``R (B, 3, 3)``, unit ``t (B, 3)``, ``scale (B,)`` metres
            (NaN when undetermined), ``t_metric (B, 3)``, ``n_active``, ``n_front``,
            ``median_flow_px``, ``ok (B,)`` bool and ``fail (B,)`` int code (0 ok, 1 too few
            active, 2 zero motion, 3 non-finite, 4 chirality).
        """
        c = self.cfg
        if x0.ndim != 3 or x0.shape[-1] != 2 or x1.shape != x0.shape:
            raise ConfigError(
                f"GraphDiffSVD: x0, x1 must be (B, N, 2) of one shape, got {tuple(x0.shape)}, {tuple(x1.shape)}"
            )
        B, N = x0.shape[:2]
        for name, t_, shp in (
            ("K", K, (B, 3, 3)),
            ("P", P, (B, N, 3)),
            ("valid", valid, (B, N)),
            ("mask", mask, (B, N)),
            ("mask3d", mask3d, (B, N, N)),
            ("mask2d", mask2d, (B, N, N)),
        ):
            if tuple(t_.shape) != shp:
                raise ConfigError(f"GraphDiffSVD: {name} must have shape {shp}, got {tuple(t_.shape)}")
        mask, valid = mask.bool(), valid.bool()
        dt = torch.float64
        x0, x1, K, P = x0.to(dt), x1.to(dt), K.to(dt), P.to(dt).nan_to_num(0.0)
        x0 = torch.where(mask[..., None], x0, torch.zeros_like(x0))
        x1 = torch.where(mask[..., None], x1, torch.zeros_like(x1))
        x0n, x1n = normalize_with_K(x0, K), normalize_with_K(x1, K)
        eye = torch.eye(N, dtype=torch.bool, device=x0.device)
        m3, m2 = mask3d.bool() | eye, mask2d.bool() | eye
        # cross-attention: every real token of the other stream (None without padding: SDPA's
        # unmasked kernel, the same result)
        mc = None if bool(mask.all()) else mask[:, None, :] | eye
        passes: list[dict[str, torch.Tensor]] = []
        res = None
        for _ in range(c.n_iters):
            logits = self._pass(_features(x0n, x1n, P, valid, mask, scores, res, c), m3, m2, mc)
            w = torch.sigmoid(logits.double()) * mask[:, None]
            hyp = weighted_svd_hypotheses(x0, x1, K, w, mask, c.sampson_clamp_px2, c.select_temperature, c.weight_floor)
            hyp.update(logits=logits, weights=w)
            passes.append(hyp)
            ar = torch.arange(B, device=x0.device)
            res = hyp["sampson"][ar, hyp["best"]].detach().nan_to_num(c.sampson_clamp_px2)
        last = passes[-1]
        ar = torch.arange(B, device=x0.device)
        out: dict[str, Any] = {
            "passes": passes,
            "weights": last["weights"],
            "E_hyp": last["E"],
            "score": last["score"],
            "prob": last["prob"],
            "best": last["best"],
            "E": last["E"][ar, last["best"]],
            "w_sel": last["weights"][ar, last["best"]],
        }
        if with_pose is None:
            with_pose = not self.training
        if with_pose:
            out["E"] = reweighted_essential(
                out["E"], x0, x1, K, out["w_sel"], mask, c.pose_irls_steps, c.pose_irls_sigma_px, c.sampson_clamp_px2
            )
            out.update(selected_pose(c, out, x0, x1, x0n, x1n, P, valid, mask))
        return out
