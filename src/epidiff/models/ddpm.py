"""Stage 2: DDPM realignment of matched keypoints onto their epipolar geometry (the paper's Sec. III).

The diffused quantity is the 4-D correspondence offset of each match,
``k0 = [x0_gt - x0, x1_gt - x1] / patch_size`` (both images, pixels of the ORIGINAL resolution
divided by ``DDPMConfig.patch_size``), where ``(x0_gt, x1_gt)`` is the pseudo ground truth of
paper Sec. III-E. Which pseudo ground truth (``DDPMConfig.target``; the paper's two equations
move each point onto the line of the *other, unmoved* point, so applying both at once is not an
epipolar-consistent pair):

- ``"half"`` (default): half of each of the paper's two steps. Moving ``x1`` by the full step
  removes the algebraic residual ``r = x1^T F x0`` to first order, moving ``x0`` by its full
  step removes it too; half of each removes it exactly once, so the pair is consistent to first
  order (the bilinear remainder ``d0^T F d1`` is second order), symmetric in the two images.
- ``"x1"``: the paper's ``x1_gt`` (projection onto ``l1 = F x0``), ``x0`` unmoved; exactly
  consistent; the first two components of ``k0`` are zero.
- ``"sampson"``: the first-order (Sampson) correction, the least-norm 4-D displacement onto
  the epipolar variety (H&Z eq. 4.11 / 12.4), ``d = -r J^T / (J J^T)``,
  ``J = [(F^T x1)_1, (F^T x1)_2, (F x0)_1, (F x0)_2]``.
- ``"paper"``: both paper equations at once (the literal reading; not consistent, kept for
  comparison).

Forward process (Ho et al. 2020, eq. 4) around a data-dependent prior mean ``mu``
(``DDPMConfig.prior``; PriorGrad, Lee et al. 2022):
``k_t = mu + sqrt(abar_t) (k0 - mu) + sqrt(1 - abar_t) eps``, so the chain ends at ``N(mu, I)``;
the network runs on the residual chain ``k_t - mu`` (the plain process of ``k0 - mu``) and the
samplers add ``mu`` at the end. ``prior="consensus"`` (default): ``mu`` is the
consensus correction of :func:`consensus_features` (the same pseudo-ground-truth step towards a
robust epipolar geometry of the matches themselves, ``DDPMConfig.consensus_model``, clamped to
``+-clip_sample``); ``prior="zero"``: ``mu = 0``, the plain process
``k_t = sqrt(abar_t) k0 + sqrt(1 - abar_t) eps``. Why: on held-out
matches the consensus step alone lowered the ground-truth Sampson distance more than a zero-prior DDPM
trained on CPU with the same step among its inputs (docs/DEVIATIONS.md).
The denoiser is a transformer over the whole SET of correspondences of a pair (self-attention
across correspondences, key padding mask for variable N) whose tokens carry both keypoints
normalised by K (``K^-1 x``, resolution independent), ``k_t``, optional local descriptors (grey
patches around both keypoints) and optional consensus-geometry features (the same correction
towards a robust fundamental matrix estimated from the matches themselves, see
:func:`consensus_features`; it uses only the inputs, never the ground truth), plus the timestep
embedding. It predicts ``eps``. Loss per pair: ``w1 L_samp + w2 L_ddpm + w3 L_rec``.
Sampling: DDPM ancestral (posterior of Ho et al. eq. 7) and DDIM (Song et al. 2021, eq. 12).
Precision: under ``torch.autocast`` only the denoiser runs in reduced precision; ``eps_hat`` is
brought to float32, and ``k0_hat`` and the three losses (the Sampson term in float64) are
computed with autocast off (:func:`epidiff.geometry.precision.exact_geometry`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import nn

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import (epipolar_line_projection, fundamental_from_essential, normalize_with_K,
                                       sampson_distance)
from epidiff.geometry.precision import exact_float, exact_geometry

__all__ = ["DDPMConfig", "KeypointDiffusion", "beta_schedule", "offset_targets", "consensus_offsets",
           "consensus_fundamental", "consensus_features", "patch_descriptors", "pair_condition", "TARGETS", "PRIORS", "CONSENSUS_MODELS"]

TARGETS = ("half", "x1", "sampson", "paper")
SCHEDULES = ("linear", "cosine")
PRIORS = ("consensus", "zero")
CONSENSUS_MODELS = ("E", "F")
# the layout of a pair_condition token: [K0^-1 x0, K1^-1 x1 | consensus offsets / patch_size | log1p d | desc]
POSITIONS = slice(0, 4)
GEO_OFFSETS = slice(4, 8)


def _req(cond: bool, field: str, expected: str, got: object) -> None:
    if not cond:
        raise ConfigError(f"DDPMConfig.{field}: expected {expected}, got {got!r}")


@dataclass(frozen=True)
class DDPMConfig:
    """Parameters of :class:`KeypointDiffusion` (build with ``epidiff.config.from_dict``).

    Attributes:
        num_steps: T, diffusion steps.
        schedule: ``"linear"`` (``beta_start .. beta_end``) or ``"cosine"`` (Nichol & Dhariwal 2021).
        beta_start: first beta of the linear schedule.
        beta_end: last beta of the linear schedule.
        d_model: transformer width.
        n_layers: transformer encoder layers.
        n_heads: attention heads.
        dropout: dropout inside the transformer.
        patch_size: pixels per unit of ``k0`` (the offset normaliser).
        descriptor: ``"patch"`` (grey ``desc_patch x desc_patch`` patches at both keypoints,
            zero-mean, divided by ``std + 1``) or ``"none"``.
        desc_patch: side of the patch descriptor in pixels (odd).
        geo_features: add :func:`consensus_features` to each token.
        geo_threshold_px: inlier threshold (px) of the robust consensus estimate (OpenCV USAC_MAGSAC).
        consensus_model: the model the consensus is estimated with, one of ``CONSENSUS_MODELS``:
            ``"E"`` (default) the calibrated essential matrix (5 DOF, ``findEssentialMat`` on the
            K-normalised matches, ``F = K1^-T E K0^-1``), ``"F"`` the uncalibrated fundamental
            matrix (7 DOF, ``findFundamentalMat``; checkpoints written before this field existed).
            Why E: on Table I (rendered seq 09, 99 pairs) snapping ~50 matches towards the
            looser F estimate raised the RRE of the RANSAC / MAGSAC++ rows by 11 / 46 %, towards
            E it lowered it by 32 / 21 % (README, Interpretations).
        target: pseudo ground truth, one of ``TARGETS`` (module docstring).
        w1: weight of L_samp (robustified ground-truth-F Sampson distance of the moved keypoints).
        w2: weight of L_ddpm (``||eps_hat - eps||^2``).
        w3: weight of L_rec (``||k0_hat - k0||^2``).
        samp_robust: ``"log1p"`` (``log(1 + d)``) or ``"none"``.
        clip_sample: ``|k0|`` bound used when sampling and (soft, ``c tanh(k / c)``) in L_samp/L_rec.
        ddim_steps: default DDIM steps of the refiner.
        ddim_eta: default DDIM stochasticity (0 = deterministic DDIM, 1 = DDPM-like posterior
            noise on the strided steps). Default 1: with the short trainings measured here
            eta = 0 amplified the eps errors (the refined Sampson got worse) while eta = 1 with
            10 steps matched full DDPM ancestral sampling; the result is still fixed by the seed.
        prior: mean of the chain's end, one of ``PRIORS`` (module docstring); ``"consensus"``
            needs ``geo_features``.
        refine_samples: S, samples averaged by the refiner (:meth:`KeypointDiffusion.sample_mean`):
            the mean of S draws estimates the posterior mean of the offset, the estimate with the
            least expected squared error, where one draw carries the posterior's full spread
            (measured on the default profile: one draw made the held-out Sampson worse, the
            mean of 8 lowered it). 1 = a single draw, as in plain DDPM sampling.
    """

    num_steps: int = 50
    schedule: str = "linear"
    beta_start: float = 1e-4
    beta_end: float = 0.2
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    dropout: float = 0.0
    patch_size: float = 2.0
    descriptor: str = "patch"
    desc_patch: int = 5
    geo_features: bool = True
    geo_threshold_px: float = 2.0
    consensus_model: str = "E"
    target: str = "half"
    w1: float = 0.1
    w2: float = 1.0
    w3: float = 1.0
    samp_robust: str = "log1p"
    clip_sample: float = 1.0
    ddim_steps: int = 10
    ddim_eta: float = 1.0
    refine_samples: int = 8
    prior: str = "consensus"

    def __post_init__(self) -> None:
        for f in ("num_steps", "d_model", "n_layers", "n_heads", "desc_patch", "ddim_steps", "refine_samples"):
            v = getattr(self, f)
            _req(isinstance(v, int) and not isinstance(v, bool) and v >= 1, f, "an integer >= 1", v)
        _req(self.schedule in SCHEDULES, "schedule", f"one of {SCHEDULES}", self.schedule)
        _req(0 < self.beta_start < self.beta_end < 1, "beta_start/beta_end", "0 < beta_start < beta_end < 1",
             (self.beta_start, self.beta_end))
        _req(self.d_model % self.n_heads == 0, "d_model", f"a multiple of n_heads={self.n_heads}", self.d_model)
        _req(0 <= self.dropout < 1, "dropout", "a number in [0, 1)", self.dropout)
        for f in ("patch_size", "geo_threshold_px", "clip_sample"):
            _req(float(getattr(self, f)) > 0, f, "a number > 0", getattr(self, f))
        _req(self.descriptor in ("patch", "none"), "descriptor", "'patch' or 'none'", self.descriptor)
        _req(self.desc_patch % 2 == 1, "desc_patch", "an odd integer", self.desc_patch)
        _req(isinstance(self.geo_features, bool), "geo_features", "true or false", self.geo_features)
        _req(self.target in TARGETS, "target", f"one of {TARGETS}", self.target)
        _req(self.consensus_model in CONSENSUS_MODELS, "consensus_model", f"one of {CONSENSUS_MODELS}",
             self.consensus_model)
        for f in ("w1", "w2", "w3"):
            _req(float(getattr(self, f)) >= 0, f, "a weight >= 0", getattr(self, f))
        _req(self.samp_robust in ("log1p", "none"), "samp_robust", "'log1p' or 'none'", self.samp_robust)
        _req(0 <= float(self.ddim_eta) <= 1, "ddim_eta", "a number in [0, 1]", self.ddim_eta)
        _req(self.prior in PRIORS, "prior", f"one of {PRIORS}", self.prior)
        _req(self.prior != "consensus" or self.geo_features, "prior",
             "'zero' when geo_features is false (the consensus prior is read from those features)", self.prior)
        _req(self.ddim_steps <= self.num_steps, "ddim_steps", f"<= num_steps={self.num_steps}", self.ddim_steps)

    @property
    def desc_dim(self) -> int:
        """Descriptor length per correspondence (both images): ``2 desc_patch^2`` or 0."""
        return 2 * self.desc_patch ** 2 if self.descriptor == "patch" else 0

    @property
    def cond_dim(self) -> int:
        """Length of the per-correspondence condition vector of :func:`pair_condition`."""
        return 4 + (5 if self.geo_features else 0) + self.desc_dim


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


# ------------------------------------------------------------------------------ pair features
def _check_pts(name: str, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2), got {x.shape}")
    return x


def offset_targets(x0: np.ndarray, x1: np.ndarray, Fm: np.ndarray, target: str = "half") -> np.ndarray:
    """Pixel offsets from the matches to their pseudo ground truth (paper Sec. III-E).

    Args:
        x0: ``(N, 2)`` pixels in image i.
        x1: ``(N, 2)`` pixels in image j.
        Fm: ``(3, 3)`` fundamental matrix with ``x1^T Fm x0 = 0``.
        target: one of ``TARGETS`` (module docstring).

    Returns:
        ``(N, 4)`` float64 ``[dx0, dy0, dx1, dy1]`` in pixels.
    """
    x0, x1 = _check_pts("x0", x0), _check_pts("x1", x1)
    if target not in TARGETS:
        raise ConfigError(f"target: expected one of {TARGETS}, got {target!r}")
    if target == "sampson":
        Fn = np.asarray(Fm, np.float64) / np.linalg.norm(Fm)
        h0 = np.concatenate([x0, np.ones((len(x0), 1))], 1)
        h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
        l1, l0 = h0 @ Fn.T, h1 @ Fn  # F x0, F^T x1
        r = (h1 * l1).sum(1)
        J = np.concatenate([l0[:, :2], l1[:, :2]], 1)
        return -r[:, None] * J / ((J ** 2).sum(1, keepdims=True) + 1e-15)
    x0_gt, x1_gt = epipolar_line_projection(x0, x1, Fm)
    d = np.concatenate([x0_gt - x0, x1_gt - x1], 1)
    if target == "half":
        return 0.5 * d
    if target == "x1":
        d[:, :2] = 0.0
    return d


def consensus_fundamental(x0: np.ndarray, x1: np.ndarray, K0: np.ndarray | None = None, K1: np.ndarray | None = None,
                          threshold_px: float = 2.0, model: str = "E") -> np.ndarray | None:
    """A robust fundamental matrix of the matches themselves (OpenCV USAC_MAGSAC; no ground truth).

    ``model="E"``: ``findEssentialMat`` on ``K^-1 x`` (threshold ``threshold_px`` over the mean
    focal length), ``F = K1^-T E K0^-1``; of several returned solutions the one with the most
    inliers. ``model="F"``: ``findFundamentalMat(USAC_MAGSAC, threshold_px)`` on the pixels.

    Returns:
        ``(3, 3)`` F, or ``None`` when fewer than 8 matches or no estimate.
    """
    x0, x1 = _check_pts("x0", x0), _check_pts("x1", x1)
    if model not in CONSENSUS_MODELS:
        raise ConfigError(f"consensus_model: expected one of {CONSENSUS_MODELS}, got {model!r}")
    if len(x0) < 8:
        return None
    try:  # OpenCV's USAC asserts on degenerate sets (e.g. near-zero motion): no estimate
        if model == "F":
            F_est, _ = cv2.findFundamentalMat(np.ascontiguousarray(x0), np.ascontiguousarray(x1), cv2.USAC_MAGSAC,
                                              float(threshold_px), 0.999, 1000)
        else:
            if K0 is None or K1 is None:
                raise ConfigError("consensus_model 'E' needs the intrinsics K0 and K1")
            K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
            f = 0.25 * (K0[0, 0] + K0[1, 1] + K1[0, 0] + K1[1, 1])
            n0, n1 = normalize_with_K(x0, K0), normalize_with_K(x1, K1)
            E, _ = cv2.findEssentialMat(np.ascontiguousarray(n0), np.ascontiguousarray(n1), np.eye(3),
                                        cv2.USAC_MAGSAC, 0.999, float(threshold_px) / f)
            if E is None or E.ndim != 2 or E.shape[1] != 3 or E.shape[0] % 3 or not len(E):
                return None
            cands = [fundamental_from_essential(e, K0, K1) for e in E.reshape(-1, 3, 3)]
            F_est = max(cands, key=lambda Fc: int((sampson_distance(x0, x1, Fc) <= threshold_px**2).sum()))
    except cv2.error:
        return None
    if F_est is None or F_est.shape != (3, 3) or not np.isfinite(F_est).all():
        return None
    return F_est


def consensus_offsets(x0: np.ndarray, x1: np.ndarray, threshold_px: float = 2.0, target: str = "half",
                      K0: np.ndarray | None = None, K1: np.ndarray | None = None,
                      model: str = "E") -> tuple[np.ndarray, np.ndarray] | None:
    """The pseudo-ground-truth step towards :func:`consensus_fundamental` of the matches.

    Returns:
        ``(offsets (N, 4) px, sampson (N,) px^2)``: :func:`offset_targets` and the Sampson
        distance under the consensus F; ``None`` when fewer than 8 matches or no estimate.
    """
    x0, x1 = _check_pts("x0", x0), _check_pts("x1", x1)
    F_est = consensus_fundamental(x0, x1, K0, K1, threshold_px, model)
    if F_est is None:
        return None
    return offset_targets(x0, x1, F_est, target), sampson_distance(x0, x1, F_est)


def consensus_features(x0: np.ndarray, x1: np.ndarray, cfg: DDPMConfig, K0: np.ndarray | None = None,
                       K1: np.ndarray | None = None) -> np.ndarray:
    """Per-match geometry w.r.t. a robust F estimated from the matches (no ground truth used).

    :func:`consensus_offsets` (threshold ``geo_threshold_px``, ``cfg.target``,
    ``cfg.consensus_model``; ``K0``, ``K1`` needed for ``"E"``) divided by
    ``patch_size`` (4) and ``log(1 + d_S)`` of the Sampson distance under ``F_est`` (1). Zeros
    when fewer than 8 matches or no estimate.

    Returns:
        ``(N, 5)`` float32.
    """
    out = np.zeros((len(_check_pts("x0", x0)), 5), np.float32)
    est = consensus_offsets(x0, x1, cfg.geo_threshold_px, cfg.target, K0, K1, cfg.consensus_model)
    if est is not None:
        out[:, :4] = est[0] / cfg.patch_size
        out[:, 4] = np.log1p(est[1])
    return out


def patch_descriptors(img: np.ndarray | None, x: np.ndarray, size: int) -> np.ndarray:
    """Bilinear grey ``size x size`` patches centred on keypoints, zero-mean and divided by ``std + 1``.

    Args:
        img: ``(H, W)`` uint8 grey or ``(H, W, 3)`` RGB; ``None`` gives zeros.
        x: ``(N, 2)`` pixel centres (x right, y down; pixel centres at integers).
        size: odd patch side.

    Returns:
        ``(N, size * size)`` float32 (border pixels replicated).
    """
    x = _check_pts("x", x)
    if img is None or len(x) == 0:
        return np.zeros((len(x), size * size), np.float32)
    g = np.asarray(img)
    if g.ndim == 3:
        g = cv2.cvtColor(g, cv2.COLOR_RGB2GRAY)
    if g.ndim != 2:
        raise ValueError(f"img: expected (H, W) or (H, W, 3), got {np.shape(img)}")
    o = np.arange(size, dtype=np.float32) - size // 2
    mx = (x[:, 0, None, None] + o[None, None, :]).astype(np.float32) * np.ones((1, size, 1), np.float32)
    my = (x[:, 1, None, None] + o[None, :, None]).astype(np.float32) * np.ones((1, 1, size), np.float32)
    p = cv2.remap(g.astype(np.float32), mx.reshape(-1, size), my.reshape(-1, size), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE).reshape(len(x), size * size)
    p = p - p.mean(1, keepdims=True)
    return (p / (p.std(1, keepdims=True) + 1.0)).astype(np.float32)


def pair_condition(x0: np.ndarray, x1: np.ndarray, K0: np.ndarray, K1: np.ndarray, cfg: DDPMConfig,
                   img0: np.ndarray | None = None, img1: np.ndarray | None = None) -> np.ndarray:
    """The denoiser's per-correspondence condition: ``[K0^-1 x0, K1^-1 x1, geo, desc0, desc1]``.

    Returns:
        ``(N, cfg.cond_dim)`` float32.
    """
    x0, x1 = _check_pts("x0", x0), _check_pts("x1", x1)
    parts = [normalize_with_K(x0, np.asarray(K0, np.float64)), normalize_with_K(x1, np.asarray(K1, np.float64))]
    if cfg.geo_features:
        parts.append(consensus_features(x0, x1, cfg, K0, K1))
    if cfg.descriptor == "patch":
        parts += [patch_descriptors(img0, x0, cfg.desc_patch), patch_descriptors(img1, x1, cfg.desc_patch)]
    return np.concatenate([np.asarray(p, np.float32) for p in parts], 1)


# ------------------------------------------------------------------------------------ model
def _timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding ``(B,) -> (B, dim)`` (Vaswani et al. 2017)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    a = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.sin(a), torch.cos(a)], 1)
    return torch.nn.functional.pad(emb, (0, dim - 2 * half))


class KeypointDiffusion(nn.Module):
    """Set-transformer eps-predictor over the correspondences of a pair, with the diffusion maths.

    Inputs everywhere: ``cond (B, N, cfg.cond_dim)`` from :func:`pair_condition`, ``mask (B, N)``
    bool, True for real correspondences (False = padding).
    """

    def __init__(self, cfg: DDPMConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or DDPMConfig()
        betas = beta_schedule(cfg)
        abar = torch.cumprod(1 - betas, 0)
        self.register_buffer("betas", betas.float(), persistent=False)
        self.register_buffer("abar", abar.float(), persistent=False)
        d = cfg.d_model
        self.inp = nn.Sequential(nn.Linear(cfg.cond_dim + 4, d), nn.GELU(), nn.Linear(d, d))
        self.t_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        layer = nn.TransformerEncoderLayer(d, cfg.n_heads, 4 * d, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.out = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 4))
        nn.init.zeros_(self.out[1].weight)
        nn.init.zeros_(self.out[1].bias)

    def _check(self, k: torch.Tensor, cond: torch.Tensor, mask: torch.Tensor) -> None:
        B, N = mask.shape if mask.ndim == 2 else (None, None)
        if k.shape != (B, N, 4) or cond.shape != (B, N, self.cfg.cond_dim) or mask.dtype != torch.bool:
            raise ValueError(f"KeypointDiffusion: expected k (B, N, 4), cond (B, N, {self.cfg.cond_dim}), "
                             f"mask (B, N) bool; got {tuple(k.shape)}, {tuple(cond.shape)}, "
                             f"{tuple(mask.shape)} {mask.dtype}")

    def forward(self, k_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Predict the noise.

        Args:
            k_t: ``(B, N, 4)`` noisy normalised offsets.
            t: ``(B,)`` int timesteps in ``[0, T)``.
            cond: ``(B, N, C)`` conditions.
            mask: ``(B, N)`` bool, True = real correspondence.

        Returns:
            ``(B, N, 4)`` eps_hat, zero at padded entries.
        """
        self._check(k_t, cond, mask)
        h = self.inp(torch.cat([k_t, cond], -1)) + self.t_mlp(_timestep_embedding(t, self.cfg.d_model))[:, None]
        h = self.encoder(h, src_key_padding_mask=~mask)
        return self.out(h) * mask[..., None]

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

    def loss(self, batch: dict[str, torch.Tensor], net: nn.Module | None = None,
             generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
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
            d = sampson_distance(batch["x0"].double() + mv[..., :2], batch["x1"].double() + mv[..., 2:],
                                 batch["F"].double())
            rob = torch.log1p(d) if cfg.samp_robust == "log1p" else d
            l_samp = w * (rob * m.double()).sum(1).float() / n
            total = cfg.w1 * l_samp + cfg.w2 * l_ddpm + cfg.w3 * l_rec
        return {"total": total, "samp": l_samp, "ddpm": l_ddpm, "rec": l_rec,
                "sampson_px2": ((d * m.double()).sum(1).float() / n).detach()}

    def _noise(self, shape: tuple[int, ...], like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        dev = generator.device if generator is not None else like.device
        return torch.randn(shape, generator=generator, device=dev, dtype=like.dtype).to(like.device)

    def _x0_eps(self, x: torch.Tensor, t: int, cond: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a = self.abar[t]
        tt = torch.full((x.shape[0],), t, device=x.device, dtype=torch.long)
        eps = self(x, tt, cond, mask)
        x0 = ((x - (1 - a).sqrt() * eps) / a.sqrt()).clamp(-self.cfg.clip_sample, self.cfg.clip_sample)
        return x0, (x - a.sqrt() * x0) / (1 - a).sqrt()

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, mask: torch.Tensor, sampler: str = "ddim", steps: int | None = None,
               eta: float | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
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
            x = ap.sqrt() * x0 + (1 - ap - sigma ** 2).clamp_min(0).sqrt() * eps + sigma * self._noise((B, N, 4), cond, generator)
        return (x + self.prior_mean(cond)) * mask[..., None]

    @torch.no_grad()
    def sample_mean(self, cond: torch.Tensor, mask: torch.Tensor, n_samples: int | None = None,
                    sampler: str = "ddim", steps: int | None = None, eta: float | None = None,
                    generator: torch.Generator | None = None) -> torch.Tensor:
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
        rep = self.sample(cond.repeat(S, 1, 1), mask.repeat(S, 1), sampler=sampler, steps=steps, eta=eta,
                          generator=generator)
        return rep.view(S, B, N, 4).mean(0)

