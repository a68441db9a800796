"""Sparse Epipolar Matcher, Stage 1 of EpiDiffVO (paper Sec. III-A "Feature Map based Image
Matching" and the Sparse Epipolar Matcher equations; the paper's Sec. III).

Pipeline for an image pair at the network resolution ``H x W`` (default 480 x 640):

1. ResNet-34 trunk (:mod:`epidiff.models.resnet`, stages 1-3: strides 4, 8, 16; the stride-32
   stage is not built, so a torchvision file's ``layer4.*`` and ``fc.*`` are not loaded).
2. Coarse tokens: ``lateral8(layer2) + upsample(lateral16(layer3))`` at stride 8 (``d`` = 256
   channels), average-pooled over non-overlapping ``3 x 4`` windows (stride 8 -> cells of
   ``24 x 32`` pixels), then a 3x3 conv-BN-ReLU-1x1 head. The token grid is exactly
   ``H/24 x W/32`` (20 x 20 = 400 tokens at 480 x 640, paper eq. ``F in R^{H/24 x W/32 x 256}``);
   token ``(r, c)`` covers pixels ``[24 r, 24 r + 24) x [32 c, 32 c + 32)`` and sits at its
   cell centre ``((c + 0.5) 32 - 0.5, (r + 0.5) 24 - 0.5)``.
3. 2-D sinusoidal positional encoding (DETR / LoFTR form, token-grid units) added to the
   tokens, scaled by ``pos_enc_weight``.
4. Score matrix ``S = F0 F1^T / (sqrt(d) * temperature)`` (paper ``S_1 = F^_1 F^_2^T``).
5. Log-domain Sinkhorn (paper ``P_1 = Sinkhorn(S_1)``), optionally with a SuperGlue dustbin.
6. Mutual nearest matches with ``P > tau`` (paper ``M = {(i, j) | P_1(i, j) > tau}``).
7. Patch projection: fine features (stride 4 or 8, ``fine_dim`` channels) are sampled in a
   ``patch_size x patch_size`` window around each token's centre in image 0 and around its
   partner's centre in image 1. The cosine similarity of the fine feature at the image-0 centre
   with every window position of image 1, softmaxed with ``fine_temperature`` (soft-argmax),
   gives the sub-pixel keypoint ``x1``; ``x0`` is the image-0 token centre (LoFTR's fine stage).
8. Cosine similarity of the flattened patch descriptors ``p0`` (around ``x0``) and ``p1``
   (around ``x1``) scores each match (paper ``sim(p1, p2)``); the top-K by this score are kept.

Keypoints are in NETWORK pixels (OpenCV convention: integer coordinates at pixel centres).
Under ``torch.autocast`` the network layers run in reduced precision; the Sinkhorn
normalisation runs in float32, and the keypoint coordinates (soft correspondences, fine
soft-argmax) are float32 products computed with autocast off
(:func:`epidiff.geometry.precision.exact_geometry`).
The wrapper :mod:`epidiff.matchers.epi` maps them to the original image.

Trunk ``"xfeat"`` (``SparseEpiMatcherConfig.trunk``; the paper's architecture is the default
``"resnet34"`` above): the frozen XFeat network of :mod:`epidiff.models.xfeat_trunk` replaces
steps 1, 2, 3 and 7.

1'. XFeat's dense 64-d unit descriptors (stride 8), its keypoint heatmap (full resolution) and
   its reliability map, with the shipped weights, frozen (no gradient, eval mode).
2'. Coarse tokens: the dense descriptors average-pooled over the ``3 x 4`` windows of a token
   cell, plus a learnt residual ``adapter`` (3x3 conv-ReLU-1x1 conv, the last layer
   zero-initialised, so that the untrained matcher uses the pooled XFeat descriptors as they
   are), L2-normalised; no positional encoding (``pos_enc_weight`` and ``feature_dim`` apply to
   the ResNet trunk). Scores ``S = F0 F1^T / xfeat_temperature`` (cosine / temperature).
7'. Patch projection on keypoints: inside every token cell the ``xfeat_keypoints_per_cell``
   strongest XFeat keypoints (5x5 non-maximum suppression, score heatmap x reliability) are
   described by bicubic samples of the dense descriptors. The keypoints of an image-0 cell whose
   token has a mutual match (``P > tau``) are matched to the keypoints of the
   ``(2 xfeat_search_radius + 1)^2`` cells around the partner token in image 1 (mutual nearest
   descriptors, one image-1 keypoint per match), so ``x0`` and ``x1`` are detector keypoints at
   pixel precision, several per matched token. A match's score is the cosine similarity of its
   two descriptors; the top-K by it are kept (rows ``K = min(top_k, M n)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from ..config import from_dict
from ..errors import ConfigError
from ..geometry.precision import exact_float, exact_geometry
from ..paths import resolve
from .resnet import ResNet34, load_torchvision_weights
from .xfeat_trunk import XFEAT_DIM, XFeatTrunk, cell_keypoints, match_in_cells, sample_descriptors

__all__ = [
    "SparseEpiMatcherConfig",
    "SparseEpiMatcher",
    "sinusoidal_pe_2d",
    "log_sinkhorn",
    "mutual_matches",
    "token_centers",
    "sample_points",
]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_COARSE_STRIDE = 8  # the stride at which coarse features are fused before pooling to tokens
_TRUNKS = ("resnet34", "xfeat")


@dataclass(frozen=True)
class SparseEpiMatcherConfig:
    """Parameters of the Sparse Epipolar Matcher (unknown keys are rejected by ``from_dict``)."""

    image_hw: tuple[int, int] = (480, 640)  # network input H x W in px (paper H=480, W=640)
    token_cell_hw: tuple[int, int] = (24, 32)  # px per coarse token: grid H/24 x W/32 (paper)
    feature_dim: int = 256  # d, channels of the coarse tokens (paper d = 256)
    temperature: float = 0.1  # T in S = F0 F1^T / (sqrt(d) T)
    sinkhorn_iters: int = 50  # log-domain Sinkhorn iterations
    dustbin: bool = False  # SuperGlue dustbin row/column with a learnt score, so that a token
    #   can stay unmatched (occluded / out of view); False = the paper's doubly stochastic P
    dustbin_init: float = 1.0  # initial dustbin score (in units of S) when dustbin is True
    pos_enc_weight: float = 1.0  # scale of the 2-D sinusoidal PE added to tokens (0 disables)
    tau: float = 0.65  # keep mutual nearest matches with P_ij > tau (paper tau = 0.65)
    fine_stride: int = 4  # stride of the fine features used in patch projection: 4 or 8
    fine_dim: int = 64  # channels of the fine features
    patch_size: int = 10  # window side in fine pixels (10 x stride 4 = +-18 px around a centre)
    fine_temperature: float = 0.1  # softmax temperature of the fine cosine-similarity soft-argmax
    top_k: int = 400  # keep at most K matches, ranked by patch cosine similarity
    resnet_weights: str | None = None  # torchvision resnet34 state-dict file (relative: to the
    #   repository root); None = random (Kaiming) init
    imagenet_normalize: bool = True  # normalise input with ImageNet mean/std (as torchvision)
    trunk: str = "resnet34"  # "resnet34" (the paper's, trained) | "xfeat" (frozen XFeat, module docstring)
    xfeat_temperature: float = 0.05  # xfeat trunk: S = cosine / this
    xfeat_keypoints_per_cell: int = 4  # xfeat trunk: keypoints matched per token cell
    xfeat_detection_threshold: float = 0.05  # xfeat trunk: keypoint heatmap threshold (XFeat's)
    xfeat_search_radius: int = 1  # xfeat trunk: image-1 cells searched around the partner token

    def __post_init__(self) -> None:
        for name in ("image_hw", "token_cell_hw"):  # YAML / JSON give lists
            v = getattr(self, name)
            try:
                pair = tuple(int(x) for x in v)
            except (TypeError, ValueError):
                raise ConfigError(f"SparseEpiMatcherConfig.{name}: expected (H, W) ints, got {v!r}") from None
            if len(pair) != 2:
                raise ConfigError(f"SparseEpiMatcherConfig.{name}: expected (H, W) ints, got {v!r}")
            object.__setattr__(self, name, pair)
        H, W = self.image_hw
        ch, cw = self.token_cell_hw
        if ch % _COARSE_STRIDE or cw % _COARSE_STRIDE or ch <= 0 or cw <= 0:
            raise ConfigError(
                f"SparseEpiMatcherConfig.token_cell_hw: expected positive multiples of "
                f"{_COARSE_STRIDE}, got {self.token_cell_hw}"
            )
        if H % ch or W % cw or H % 16 or W % 16:
            raise ConfigError(
                f"SparseEpiMatcherConfig.image_hw: expected multiples of token_cell_hw "
                f"{self.token_cell_hw} and of 16, got {self.image_hw}"
            )
        if self.fine_stride not in (4, 8):
            raise ConfigError(f"SparseEpiMatcherConfig.fine_stride: expected 4 or 8, got {self.fine_stride}")
        for name in ("feature_dim", "sinkhorn_iters", "fine_dim", "patch_size", "top_k"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"SparseEpiMatcherConfig.{name}: expected >= 1, got {getattr(self, name)}")
        if self.feature_dim % 4:
            raise ConfigError(f"SparseEpiMatcherConfig.feature_dim: expected a multiple of 4, got {self.feature_dim}")
        for name in ("temperature", "fine_temperature"):
            if not float(getattr(self, name)) > 0:
                raise ConfigError(f"SparseEpiMatcherConfig.{name}: expected > 0, got {getattr(self, name)}")
        if not 0.0 <= self.tau < 1.0:
            raise ConfigError(f"SparseEpiMatcherConfig.tau: expected in [0, 1), got {self.tau}")
        if self.trunk not in _TRUNKS:
            raise ConfigError(f"SparseEpiMatcherConfig.trunk: expected one of {_TRUNKS}, got {self.trunk!r}")
        if self.trunk == "xfeat":
            if self.resnet_weights is not None:
                raise ConfigError("SparseEpiMatcherConfig.resnet_weights: the xfeat trunk takes no ResNet weights")
            if not float(self.xfeat_temperature) > 0:
                raise ConfigError(f"SparseEpiMatcherConfig.xfeat_temperature: expected > 0, got {self.xfeat_temperature}")
            if not 1 <= int(self.xfeat_keypoints_per_cell) <= ch * cw:
                raise ConfigError(f"SparseEpiMatcherConfig.xfeat_keypoints_per_cell: expected in [1, {ch * cw}], "
                                  f"got {self.xfeat_keypoints_per_cell}")
            if not 0.0 <= float(self.xfeat_detection_threshold) < 1.0:
                raise ConfigError(f"SparseEpiMatcherConfig.xfeat_detection_threshold: expected in [0, 1), "
                                  f"got {self.xfeat_detection_threshold}")
            if int(self.xfeat_search_radius) < 0:
                raise ConfigError(f"SparseEpiMatcherConfig.xfeat_search_radius: expected >= 0, "
                                  f"got {self.xfeat_search_radius}")

    @property
    def grid_hw(self) -> tuple[int, int]:
        """Token grid ``(H / cell_h, W / cell_w)``: (20, 20) for the defaults."""
        return self.image_hw[0] // self.token_cell_hw[0], self.image_hw[1] // self.token_cell_hw[1]


# --------------------------------------------------------------------------- pure tensor maths
def sinusoidal_pe_2d(grid_hw: tuple[int, int], dim: int, like: torch.Tensor) -> torch.Tensor:
    """2-D sinusoidal positional encoding of a token grid (Vaswani 2017; DETR / LoFTR 2-D form).

    Channel ``4k..4k+3`` hold ``sin(w_k x), cos(w_k x), sin(w_k y), cos(w_k y)`` with
    ``w_k = 10000^(-4k / dim)`` and ``(x, y)`` the token column/row index.

    Args:
        grid_hw: ``(h, w)`` token grid.
        dim: channels, a multiple of 4.
        like: tensor giving dtype and device (the angles are computed in float32 at least,
            also for a float16 / bfloat16 ``like``).

    Returns:
        ``(h * w, dim)``, row-major over the grid (token ``r * w + c``).
    """
    if dim % 4:
        raise ValueError(f"sinusoidal_pe_2d: dim must be a multiple of 4, got {dim}")
    h, w = grid_hw
    dt = exact_float(like.new_zeros(())).dtype  # angles in float32 at least, cast at the end
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=dt, device=like.device),
        torch.arange(w, dtype=dt, device=like.device),
        indexing="ij",
    )
    k = torch.arange(dim // 4, dtype=dt, device=like.device)
    freq = torch.exp(-math.log(10000.0) * 4.0 * k / dim)  # (dim/4,)
    ax = xs.reshape(-1, 1) * freq
    ay = ys.reshape(-1, 1) * freq
    pe = torch.stack([ax.sin(), ax.cos(), ay.sin(), ay.cos()], dim=-1)  # (hw, dim/4, 4)
    return pe.reshape(h * w, dim).to(like.dtype)


def log_sinkhorn(
    scores: torch.Tensor, iters: int, bin_score: torch.Tensor | None = None
) -> torch.Tensor:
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


def mutual_matches(
    P: torch.Tensor, tau: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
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


def token_centers(
    grid_hw: tuple[int, int], cell_hw: tuple[int, int], like: torch.Tensor
) -> torch.Tensor:
    """Pixel centres of the coarse tokens, ``((c + 0.5) cell_w - 0.5, (r + 0.5) cell_h - 0.5)``.

    Returns:
        ``(h * w, 2)`` ``(x, y)`` in network pixels (integer = pixel centre), row-major.
    """
    h, w = grid_hw
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=like.dtype, device=like.device),
        torch.arange(w, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack([(xs + 0.5) * cell_hw[1] - 0.5, (ys + 0.5) * cell_hw[0] - 0.5], -1).reshape(-1, 2)


def sample_points(fmap: torch.Tensor, xy: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear samples of a feature map that covers an ``image_hw`` image, at pixel points.

    Args:
        fmap: ``(B, C, h, w)`` features of an ``H x W`` image (any stride).
        xy: ``(B, *S, 2)`` points in image pixels (OpenCV centre convention); zeros outside.
        image_hw: ``(H, W)``.

    Returns:
        ``(B, *S, C)``.
    """
    B = fmap.shape[0]
    if xy.shape[0] != B or xy.shape[-1] != 2:
        raise ValueError(f"sample_points: expected xy (B={B}, *, 2), got {tuple(xy.shape)}")
    H, W = image_hw
    size = xy.new_tensor([W, H])
    grid = (2.0 * xy + 1.0) / size - 1.0  # align_corners=False: -1/+1 are the image borders
    lead = xy.shape[1:-1]
    out = F.grid_sample(fmap, grid.reshape(B, -1, 1, 2), mode="bilinear", align_corners=False)
    return out[..., 0].transpose(1, 2).reshape(B, *lead, fmap.shape[1])


def _conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


# ------------------------------------------------------------------------------------- model
class SparseEpiMatcher(nn.Module):
    """Sparse Epipolar Matcher (module docstring gives the pipeline).

    Args:
        cfg: a :class:`SparseEpiMatcherConfig`, a mapping of its fields, or ``None`` (defaults).

    Raises:
        ConfigError: a bad parameter. CheckpointError: ``resnet_weights`` cannot be loaded.
    """

    def __init__(self, cfg: SparseEpiMatcherConfig | Mapping[str, Any] | None = None) -> None:
        super().__init__()
        if not isinstance(cfg, SparseEpiMatcherConfig):
            cfg = from_dict(SparseEpiMatcherConfig, cfg)
        self.cfg = cfg
        if cfg.dustbin:
            self.bin_score = nn.Parameter(torch.tensor(float(cfg.dustbin_init)))
        if cfg.trunk == "xfeat":
            self.trunk = XFeatTrunk()
            self.adapter = nn.Sequential(nn.Conv2d(XFEAT_DIM, 2 * XFEAT_DIM, 3, padding=1), nn.ReLU(inplace=True),
                                         nn.Conv2d(2 * XFEAT_DIM, XFEAT_DIM, 1))
            nn.init.zeros_(self.adapter[2].weight)
            nn.init.zeros_(self.adapter[2].bias)
            return
        d, fd = cfg.feature_dim, cfg.fine_dim
        self.backbone = ResNet34(num_stages=3)
        if cfg.resnet_weights is not None:
            load_torchvision_weights(self.backbone, resolve(cfg.resnet_weights))
        ch = self.backbone.channels
        self.lateral8 = nn.Conv2d(ch[8], d, 1)
        self.lateral16 = nn.Conv2d(ch[16], d, 1)
        self.token_head = nn.Sequential(_conv_bn_relu(d, d), nn.Conv2d(d, d, 1))
        fine_in = ch[4] if cfg.fine_stride == 4 else ch[8]
        self.fine_lateral = nn.Conv2d(fine_in, fd, 1)
        self.fine_top = nn.Conv2d(d, fd, 1)
        self.fine_head = nn.Sequential(_conv_bn_relu(fd, fd), nn.Conv2d(fd, fd, 1))
        self.register_buffer("_mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    # ---------------------------------------------------------------------------- features
    def extract(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """Features of a batch of images, reusable for every pair the images take part in.

        Args:
            image: ``[B x 1 x H x W]`` grey or ``[B x 3 x H x W]`` RGB, float in [0, 1], at the
                network resolution ``cfg.image_hw``.

        Returns:
            ``coarse``: ``[B x M x d]`` tokens with positional encoding (``M = h * w``);
            ``fine``: ``[B x fine_dim x H/s x W/s]`` fine features (``s = fine_stride``).
            Trunk ``"xfeat"``: ``coarse`` ``[B x M x 64]`` unit tokens, ``keypoints``
            ``[B x M x n x 2]`` (network px), ``keypoint_scores`` ``[B x M x n]`` (0: no
            keypoint), ``keypoint_descriptors`` ``[B x M x n x 64]`` (``n =
            xfeat_keypoints_per_cell``).

        Raises:
            ValueError: wrong shape or resolution.
        """
        cfg = self.cfg
        if image.ndim != 4 or image.shape[1] not in (1, 3) or tuple(image.shape[2:]) != cfg.image_hw:
            raise ValueError(
                f"SparseEpiMatcher.extract: expected [B x 1|3 x {cfg.image_hw[0]} x {cfg.image_hw[1]}], "
                f"got {list(image.shape)} (resize with epidiff.data.resize first)"
            )
        if cfg.trunk == "xfeat":
            return self._extract_xfeat(image)
        x = image.expand(-1, 3, -1, -1) if image.shape[1] == 1 else image
        if cfg.imagenet_normalize:
            x = (x - self._mean.to(x)) / self._std.to(x)
        feats = self.backbone(x)
        m8 = self.lateral8(feats[8]) + F.interpolate(
            self.lateral16(feats[16]), size=feats[8].shape[-2:], mode="bilinear", align_corners=False
        )
        k = (cfg.token_cell_hw[0] // _COARSE_STRIDE, cfg.token_cell_hw[1] // _COARSE_STRIDE)
        tokens = self.token_head(F.avg_pool2d(m8, kernel_size=k, stride=k))  # (B, d, h, w)
        coarse = tokens.flatten(2).transpose(1, 2)
        if cfg.pos_enc_weight:
            coarse = coarse + cfg.pos_enc_weight * sinusoidal_pe_2d(cfg.grid_hw, cfg.feature_dim, coarse)
        base = feats[4] if cfg.fine_stride == 4 else feats[8]
        fine = self.fine_lateral(base) + F.interpolate(
            self.fine_top(m8), size=base.shape[-2:], mode="bilinear", align_corners=False
        )
        return {"coarse": coarse, "fine": self.fine_head(fine)}

    def _extract_xfeat(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        t = self.trunk(image)
        k = (cfg.token_cell_hw[0] // _COARSE_STRIDE, cfg.token_cell_hw[1] // _COARSE_STRIDE)
        pooled = F.avg_pool2d(t["dense"], kernel_size=k, stride=k)
        tokens = pooled + self.adapter(pooled)
        kp, score = cell_keypoints(t["heatmap"], t["reliability"], cfg.token_cell_hw,
                                   int(cfg.xfeat_keypoints_per_cell), float(cfg.xfeat_detection_threshold))
        return {"coarse": F.normalize(tokens.flatten(2).transpose(1, 2), dim=-1), "keypoints": kp,
                "keypoint_scores": score, "keypoint_descriptors": sample_descriptors(t["dense"], kp, cfg.image_hw)}

    def _patch_offsets(self, like: torch.Tensor) -> torch.Tensor:
        """``(P, 2)`` window offsets in network pixels, ``(u - (p - 1) / 2) * fine_stride``."""
        p, s = self.cfg.patch_size, self.cfg.fine_stride
        r = (torch.arange(p, dtype=like.dtype, device=like.device) - (p - 1) / 2.0) * s
        oy, ox = torch.meshgrid(r, r, indexing="ij")
        return torch.stack([ox, oy], -1).reshape(-1, 2)

    # ---------------------------------------------------------------------------- matching
    def match_features(self, f0: dict[str, torch.Tensor], f1: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Match two images from their :meth:`extract` features.

        Returns (``M = N`` tokens, ``K = min(top_k, M)``, pixels are network pixels):
            ``scores_matrix [B x M x N]``: ``S``;
            ``log_assignment [B x M+1 x N+1]`` with dustbin, ``[B x M x N]`` without;
            ``assignment [B x M x N]``: ``P`` (real tokens only);
            ``matches0 [B x M]``, ``matches1 [B x N]``: mutual matches with ``P > tau`` (-1: none);
            ``matching_scores0 [B x M]``: ``P`` of the match (0: none);
            ``coarse_keypoints0 [B x M x 2]``, ``coarse_keypoints1 [B x N x 2]``: token centres;
            ``soft_keypoints1 [B x M x 2]``: ``sum_j P_ij q_j / sum_j P_ij``, the soft match of
            every image-0 token (for the loss); ``soft_mass0 [B x M]``: ``sum_j P_ij``;
            ``partner0 [B x M]``: ``argmax_j P_ij``; ``partner_prob0 [B x M]``: its ``P``;
            ``fine_keypoints1 [B x M x 2]``: soft-argmax refinement of the partner of every
            token; ``fine_confidence0 [B x M]``: peak of that softmax;
            ``patch_similarity0 [B x M]``: cosine similarity of the flattened patches;
            ``keypoints0 / keypoints1 [B x K x 2]``, ``scores [B x K]`` (patch similarity),
            ``match_mask [B x K]`` (bool, False for padding when fewer than K matches),
            ``match_indices [B x K]`` (image-0 token of each row),
            ``descriptors0 / descriptors1 [B x K x fine_dim]``: unit fine descriptors at the keypoints.

        Trunk ``"xfeat"`` (``n`` keypoints per cell, ``K = min(top_k, M n)``): the fine outputs of
        each token are those of its most similar keypoint match (``fine_keypoints0 [B x M x 2]``
        its image-0 keypoint, ``fine_keypoints1`` its partner; the token centre and the partner
        token's centre, with ``fine_valid0 [B x M]`` False, where it has none);
        ``patch_similarity0`` / ``scores`` are descriptor cosine similarities, ``match_indices``
        the image-0 token of each row, ``descriptors*`` are 64-d.
        """
        cfg = self.cfg
        F0, F1 = f0["coarse"], f1["coarse"]
        if F0.ndim != 3 or F0.shape != F1.shape:
            raise ValueError(f"match_features: coarse features differ: {list(F0.shape)} vs {list(F1.shape)}")
        B, M, d = F0.shape
        N = F1.shape[1]
        scale = cfg.xfeat_temperature if cfg.trunk == "xfeat" else math.sqrt(d) * cfg.temperature
        S = torch.einsum("bmd,bnd->bmn", F0, F1) / scale
        if S.dtype in (torch.float16, torch.bfloat16):  # Sinkhorn needs float32 under autocast
            S = S.float()
        log_assign = log_sinkhorn(S, cfg.sinkhorn_iters, self.bin_score if cfg.dustbin else None)
        P = log_assign[:, :M, :N].exp()
        matches0, matches1, mscores0 = mutual_matches(P.detach(), cfg.tau)

        c = token_centers(cfg.grid_hw, cfg.token_cell_hw, P)  # (M, 2), same grid in both images
        c0 = c.expand(B, M, 2)
        mass = P.sum(2)
        with exact_geometry():  # keypoint coordinates: a float32 product, also under autocast
            soft1 = (P @ c) / mass.clamp_min(1e-12)[..., None]
        prob, partner = P.max(dim=2)
        common = {"scores_matrix": S, "log_assignment": log_assign, "assignment": P, "matches0": matches0,
                  "matches1": matches1, "matching_scores0": mscores0, "coarse_keypoints0": c0,
                  "coarse_keypoints1": c.expand(B, N, 2), "soft_keypoints1": soft1, "soft_mass0": mass,
                  "partner0": partner, "partner_prob0": prob}
        if cfg.trunk == "xfeat":
            return {**common, **self._match_keypoints(f0, f1, partner, matches0, c)}

        # patch projection: fine soft-argmax around the partner token (batched over B x M)
        off = self._patch_offsets(P)  # (Pw, 2)
        hw = cfg.image_hw
        c1 = c[partner]  # (B, M, 2)
        center0 = F.normalize(sample_points(f0["fine"], c0, hw), dim=-1)  # (B, M, C)
        win0 = sample_points(f0["fine"], c0[:, :, None] + off, hw)  # (B, M, Pw, C)
        win1 = sample_points(f1["fine"], c1[:, :, None] + off, hw)
        sim = torch.einsum("bmc,bmpc->bmp", center0, F.normalize(win1, dim=-1))
        with exact_geometry():  # the soft-argmax position in float32, also under autocast
            weight = torch.softmax(exact_float(sim) / cfg.fine_temperature, dim=-1)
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
            **common,
            "fine_keypoints1": x1,
            "fine_confidence0": weight.max(dim=-1).values,
            "patch_similarity0": psim,
            "keypoints0": c0.gather(1, g2),
            "keypoints1": x1.gather(1, g2),
            "scores": psim.gather(1, idx),
            "match_mask": valid.gather(1, idx),
            "match_indices": idx,
            "descriptors0": center0.gather(1, gC),
            "descriptors1": desc1.gather(1, gC),
        }

    def _match_keypoints(self, f0: dict[str, torch.Tensor], f1: dict[str, torch.Tensor], partner: torch.Tensor,
                         matches0: torch.Tensor, c: torch.Tensor) -> dict[str, torch.Tensor]:
        """Keypoint matches inside the matched token cells (trunk ``"xfeat"``, module docstring 7')."""
        cfg = self.cfg
        kp0, kp1 = f0["keypoints"], f1["keypoints"]
        B, M, n, _ = kp0.shape
        target, sim, matched = match_in_cells(partner, cfg.grid_hw, f0["keypoint_descriptors"],
                                              f0["keypoint_scores"] > 0, f1["keypoint_descriptors"],
                                              f1["keypoint_scores"] > 0, int(cfg.xfeat_search_radius))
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
            "match_indices": torch.div(idx, n, rounding_mode="floor"),
            "descriptors0": f0["keypoint_descriptors"].reshape(B, R, C).gather(1, gC),
            "descriptors1": d1.reshape(B, R, C).gather(1, gC),
        }

    def forward(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Match ``data["image0"]`` to ``data["image1"]`` (both ``[B x 1|3 x H x W]``, [0, 1]).

        Both images go through the trunk as one batch of ``2B``. Returns the dict of
        :meth:`match_features`.
        """
        for key in ("image0", "image1"):
            if key not in data:
                raise KeyError(f"SparseEpiMatcher.forward: data has no {key!r} (keys: {sorted(data)})")
        im0, im1 = data["image0"], data["image1"]
        if im0.shape != im1.shape:
            raise ValueError(f"SparseEpiMatcher.forward: image0 {list(im0.shape)} vs image1 {list(im1.shape)}")
        feats = self.extract(torch.cat([im0, im1], 0))
        B = im0.shape[0]
        f0 = {k: v[:B] for k, v in feats.items()}
        f1 = {k: v[B:] for k, v in feats.items()}
        return self.match_features(f0, f1)
