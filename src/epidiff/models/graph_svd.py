"""GraphDiffSVD: Graph Propagation Transformer + weighted differentiable SVD (paper Sec. III, IV
"Uplifted keypoint Steiner Graph, Graph Transformer and Pose Estimation"; the paper's Sec. III).

Per correspondence the network sees the normalised coordinates ``K^-1 x`` of both images, the
flow between them, the lifted 3-D point of image i (or zeros) with its validity flag, an optional
matcher score and, from the second pass on, the Sampson residual under the previous pass's
selected essential matrix. Two token streams run edge-masked self-attention, one on the 3-D
Steiner graph and one on the 2-D kNN graph (:mod:`epidiff.models.graph_batch`), then
cross-attention between the two streams (each token of one stream attends to all tokens of the
other). A head gives per-correspondence logits for ``M`` hypotheses; weights are
``sigmoid(logit)`` (independent inlier probabilities: the weighted 8-point is invariant to the
scale of the weights, and a sigmoid lets "how many correspondences carry weight" be read off
for the degeneracy check; padding has weight 0).

Per hypothesis (:func:`weighted_svd_hypotheses`): Hartley-normalised weighted 8-point in
float64 (H&Z Alg. 11.1 with weights), projection onto the essential manifold (singular values
(1, 1, 0), H&Z Thm 9.19), both differentiable (``epidiff.geometry.solvers``, guarded SVD
backward). Each hypothesis is scored by its weighted, truncated Sampson residual, weighted by
the consensus weights (mean over the M heads, so a head cannot win by weighting 8 points
only); selection is the hard argmin at inference and a soft-min (softmax of
``-log(score) / select_temperature``) in the losses. Pose: four-solution decomposition with the
chirality test on the weighted inliers; metric translation by weighted least squares of the
lifted points' ray constraints (the last step of ``epidiff.eval.metrics.stereo_scale``).

Passes: the transformer runs ``n_iters`` times with shared weights; pass ``k > 0`` gets the
residuals of pass ``k - 1`` (detached) as input features (residual feedback; an interpretation:
the paper does not describe the internal schedule). Losses are averaged over passes.

Precision: only the transformer runs under ``torch.autocast``; coordinates, the solver, the
scores, the pose and the losses are float64 with autocast off
(:func:`epidiff.geometry.precision.exact_geometry`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F_
from torch import Tensor, nn

from ..errors import ConfigError
from ..geometry.epipolar import fundamental_from_essential, normalize_with_K, sampson_distance
from ..geometry.precision import exact_geometry
from ..geometry.solvers import decompose_essential, triangulate, weighted_eight_point_torch

__all__ = ["GraphSVDConfig", "GraphDiffSVD", "weighted_svd_hypotheses", "metric_scale_torch",
           "graph_svd_losses", "N_FEATURES"]

#: Input features per correspondence (see :func:`_features`).
N_FEATURES = 13
EPI_MODES = ("bce", "residual")


@dataclass(frozen=True)
class GraphSVDConfig:
    """Architecture, solver and loss parameters of :class:`GraphDiffSVD` (stored in checkpoints)."""

    d_model: int = 64  #: width of the tokens of both streams
    n_layers: int = 2  #: blocks of (3-D self-attn, 2-D self-attn, cross-attn both ways, FFN)
    n_heads: int = 4  #: attention heads (must divide d_model)
    ffn_mult: int = 2  #: FFN hidden width = ffn_mult * d_model
    dropout: float = 0.0  #: dropout inside attention and FFN
    k_knn: int = 8  #: kNN edges of the 3-D Steiner graph (MST union kNN)
    k_knn_2d: int = 8  #: neighbours of the 2-D proximity graph over image-i keypoints
    n_hyp: int = 5  #: M, hypotheses (weight heads) per correspondence set
    n_iters: int = 2  #: transformer passes; pass k > 0 gets pass k-1's residuals as input
    use_scores: bool = False  #: feed the matcher score as a feature (else zero)
    w_align: float = 1.0  #: w1, weight of L_align
    w_epi: float = 1.0  #: w2, weight of L_epi
    w_svd: float = 1.0  #: w3, weight of L_svd
    epi_mode: str = "bce"  #: L_epi: "bce" inlier BCE on GT-Sampson labels, or "residual" under E_est
    sampson_clamp_px2: float = 25.0  #: truncation of Sampson distances (px^2) in scores and losses
    label_threshold_px2: float = 4.0  #: GT Sampson (px^2) below which a correspondence is an inlier
    select_temperature: float = 0.2  #: soft-min temperature over log hypothesis scores (training)
    weight_floor: float = 1e-6  #: added to every real weight in the solver (keeps A^T W A non-zero)
    min_weight: float = 0.05  #: a correspondence is "active" when its weight exceeds this
    min_active: int = 8  #: fewer active correspondences: flagged failure (8-point minimum)
    min_flow_px: float = 0.3  #: median flow (px) below this: zero motion, flagged failure
    inlier_weight: float = 0.5  #: weight above which a correspondence is an inlier (pose, scale)

    def __post_init__(self) -> None:
        for f in ("d_model", "n_layers", "n_heads", "ffn_mult", "n_hyp", "n_iters", "min_active"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"GraphSVDConfig.{f}: expected an integer >= 1, got {v!r}")
        for f in ("k_knn", "k_knn_2d"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"GraphSVDConfig.{f}: expected an integer >= 0, got {v!r}")
        if self.d_model % self.n_heads:
            raise ConfigError(f"GraphSVDConfig: n_heads={self.n_heads} must divide d_model={self.d_model}")
        if self.epi_mode not in EPI_MODES:
            raise ConfigError(f"GraphSVDConfig.epi_mode: expected one of {EPI_MODES}, got {self.epi_mode!r}")
        for f in ("sampson_clamp_px2", "label_threshold_px2", "select_temperature", "weight_floor"):
            if not float(getattr(self, f)) > 0:
                raise ConfigError(f"GraphSVDConfig.{f}: expected > 0, got {getattr(self, f)!r}")
        for f in ("w_align", "w_epi", "w_svd", "min_flow_px", "dropout"):
            if float(getattr(self, f)) < 0:
                raise ConfigError(f"GraphSVDConfig.{f}: expected >= 0, got {getattr(self, f)!r}")
        if not 0 < self.min_weight < 1 or not 0 < self.inlier_weight < 1:
            raise ConfigError(f"GraphSVDConfig: min_weight and inlier_weight must lie in (0, 1), got "
                              f"{self.min_weight}, {self.inlier_weight}")


# ----------------------------------------------------------------------------- solver
@exact_geometry()
def weighted_svd_hypotheses(
    x0: torch.Tensor, x1: torch.Tensor, K: torch.Tensor, w: torch.Tensor, mask: torch.Tensor,
    clamp_px2: float, temperature: float, weight_floor: float = 1e-6,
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
        raise ConfigError(f"weighted_svd_hypotheses: expected x0 (B, N, 2) and w (B, M, N), got "
                          f"{tuple(x0.shape)}, {tuple(w.shape)}")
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
    score = (wbar[:, None] * s.clamp(max=clamp_px2)).sum(-1) / wbar.sum(-1).clamp_min(1e-30)[:, None]
    prob = torch.softmax(-torch.log(score + 1e-12) / temperature, dim=1)
    return {"E": E, "sampson": s, "score": score, "prob": prob, "best": score.argmin(1)}


@exact_geometry()
def metric_scale_torch(P: torch.Tensor, x1n: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                       w: torch.Tensor) -> torch.Tensor:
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
def _chirality(E: torch.Tensor, x0n: torch.Tensor, x1n: torch.Tensor, use: torch.Tensor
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


# ----------------------------------------------------------------------------- network
class _Attention(nn.Module):
    """Pre-norm multi-head attention ``x + W_o softmax(q k^T / sqrt(d) | allow) v`` (residual)."""

    def __init__(self, d: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.h, self.p = heads, dropout
        self.nq, self.nk = nn.LayerNorm(d), nn.LayerNorm(d)
        self.q, self.kv, self.o = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, allow: torch.Tensor) -> torch.Tensor:
        B, N, D = x.shape
        q = self.q(self.nq(x)).view(B, N, self.h, -1).transpose(1, 2)
        k, v = self.kv(self.nk(ctx)).view(B, ctx.shape[1], 2, self.h, -1).permute(2, 0, 3, 1, 4)
        y = F_.scaled_dot_product_attention(q, k, v, attn_mask=allow[:, None],
                                            dropout_p=self.p if self.training else 0.0)
        return x + self.o(y.transpose(1, 2).reshape(B, N, D))


class _FFN(nn.Module):
    def __init__(self, d: int, mult: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, mult * d), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(mult * d, d))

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

    def forward(self, h3: Tensor, h2: Tensor, m3: Tensor, m2: Tensor, mc: Tensor) -> tuple[Tensor, Tensor]:
        h3, h2 = self.self3(h3, h3, m3), self.self2(h2, h2, m2)
        h3, h2 = self.cross32(h3, h2, mc), self.cross23(h2, h3, mc)
        return self.ffn3(h3), self.ffn2(h2)


def _masked_median(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Median over the last axis of the entries where ``m`` (NaN where none)."""
    return torch.nanmedian(torch.where(m, v, torch.full_like(v, float("nan"))), dim=-1).values


def _features(x0n: Tensor, x1n: Tensor, P: Tensor, valid: Tensor, mask: Tensor, scores: Tensor | None,
              res: Tensor | None, c: GraphSVDConfig) -> torch.Tensor:
    """``(B, N, 13)`` float32: x0n, x1n, flow / median |flow|, P / median z, valid, score,
    log1p(residual / clamp), has-residual flag; zero on padding."""
    flow = x1n - x0n
    fs = _masked_median(flow.norm(dim=-1), mask).nan_to_num(1.0).clamp_min(1e-6)
    v = valid & mask
    zs = _masked_median(P[..., 2], v).nan_to_num(1.0).clamp_min(1e-6)
    Pn = torch.where(v[..., None], P / zs[:, None, None], torch.zeros_like(P))
    sc = scores if (scores is not None and c.use_scores) else torch.zeros_like(flow[..., 0])
    if res is None:
        r, has = torch.zeros_like(sc), torch.zeros_like(sc)
    else:
        r, has = torch.log1p(res / c.sampson_clamp_px2), torch.ones_like(sc)
    f = torch.cat([x0n, x1n, flow / fs[:, None, None], Pn, v[..., None].to(flow.dtype), sc[..., None],
                   r[..., None], has[..., None]], -1)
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

    def _pass(self, feats: torch.Tensor, m3: torch.Tensor, m2: torch.Tensor, mc: torch.Tensor) -> torch.Tensor:
        h3, h2 = self.emb3(feats), self.emb2(feats)
        for blk in self.blocks:
            h3, h2 = blk(h3, h2, m3, m2, mc)
        return self.head(torch.cat([h3, h2], -1)).transpose(1, 2)  # (B, M, N)

    def forward(self, x0: torch.Tensor, x1: torch.Tensor, K: torch.Tensor, P: torch.Tensor,
                valid: torch.Tensor, mask: torch.Tensor, mask3d: torch.Tensor, mask2d: torch.Tensor,
                scores: torch.Tensor | None = None, with_pose: bool | None = None) -> dict[str, Any]:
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
            ``prob``, ``best``, ``E (B, 3, 3)`` of the selected hypothesis and ``w_sel (B, N)`` its
            weights; with pose also ``R (B, 3, 3)``, unit ``t (B, 3)``, ``scale (B,)`` metres
            (NaN when undetermined), ``t_metric (B, 3)``, ``n_active``, ``n_front``,
            ``median_flow_px``, ``ok (B,)`` bool and ``fail (B,)`` int code (0 ok, 1 too few
            active, 2 zero motion, 3 non-finite, 4 chirality).
        """
        c = self.cfg
        if x0.ndim != 3 or x0.shape[-1] != 2 or x1.shape != x0.shape:
            raise ConfigError(f"GraphDiffSVD: x0, x1 must be (B, N, 2) of one shape, got {tuple(x0.shape)}, "
                              f"{tuple(x1.shape)}")
        B, N = x0.shape[:2]
        for name, t_, shp in (("K", K, (B, 3, 3)), ("P", P, (B, N, 3)), ("valid", valid, (B, N)),
                              ("mask", mask, (B, N)), ("mask3d", mask3d, (B, N, N)), ("mask2d", mask2d, (B, N, N))):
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
        mc = mask[:, None, :] | eye
        passes: list[dict[str, torch.Tensor]] = []
        res = None
        for _ in range(c.n_iters):
            logits = self._pass(_features(x0n, x1n, P, valid, mask, scores, res, c), m3, m2, mc)
            w = torch.sigmoid(logits.double()) * mask[:, None]
            hyp = weighted_svd_hypotheses(x0, x1, K, w, mask, c.sampson_clamp_px2, c.select_temperature,
                                          c.weight_floor)
            hyp.update(logits=logits, weights=w)
            passes.append(hyp)
            ar = torch.arange(B, device=x0.device)
            res = hyp["sampson"][ar, hyp["best"]].detach().nan_to_num(c.sampson_clamp_px2)
        last = passes[-1]
        ar = torch.arange(B, device=x0.device)
        out: dict[str, Any] = {"passes": passes, "weights": last["weights"], "E_hyp": last["E"],
                               "score": last["score"], "prob": last["prob"], "best": last["best"],
                               "E": last["E"][ar, last["best"]], "w_sel": last["weights"][ar, last["best"]]}
        if with_pose is None:
            with_pose = not self.training
        if with_pose:
            out.update(self._pose(out, x0, x1, x0n, x1n, P, valid, mask))
        return out

    @exact_geometry()
    def _pose(self, out: dict[str, Any], x0: Tensor, x1: Tensor, x0n: Tensor, x1n: Tensor, P: Tensor,
              valid: Tensor, mask: Tensor) -> dict[str, Tensor]:
        """R, t (chirality on the weighted inliers), metric scale and the failure flags."""
        c = self.cfg
        E, w = out["E"], out["w_sel"]
        inl = (w > c.inlier_weight) & mask
        R, t, n_front = _chirality(E, x0n, x1n, inl)
        ws = torch.where(inl & valid & (P[..., 2] > 0), w, torch.zeros_like(w))
        scale = metric_scale_torch(P, x1n, R, t, ws)
        n_active = ((w > c.min_weight) & mask).sum(-1)
        flow = _masked_median((x1 - x0).norm(dim=-1), mask).nan_to_num(0.0)
        finite = torch.isfinite(E).flatten(1).all(1) & torch.isfinite(w).all(1)
        fail = torch.zeros_like(n_active)
        fail = torch.where(n_front < 5, torch.full_like(fail, 4), fail)
        fail = torch.where(~finite, torch.full_like(fail, 3), fail)
        fail = torch.where(flow < c.min_flow_px, torch.full_like(fail, 2), fail)
        fail = torch.where(n_active < c.min_active, torch.full_like(fail, 1), fail)
        return {"R": R, "t": t, "scale": scale, "t_metric": scale[:, None] * t, "n_active": n_active,
                "n_front": n_front, "median_flow_px": flow, "ok": fail == 0, "fail": fail}


# ----------------------------------------------------------------------------- losses
@exact_geometry()
def graph_svd_losses(out: dict[str, Any], x0: torch.Tensor, x1: torch.Tensor, mask: torch.Tensor,
                     F_gt: torch.Tensor, E_gt: torch.Tensor, cfg: GraphSVDConfig) -> dict[str, torch.Tensor]:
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
