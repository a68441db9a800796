"""The Sparse Epipolar Matcher network: its trunk layers, the coarse matching and the pipeline (package docstring)."""

from __future__ import annotations

import math
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from ...config import from_dict
from ...geometry.precision import exact_float, exact_geometry
from ...paths import resolve
from ...timing import section
from ..resnet import ResNet34, load_torchvision_weights
from ..xfeat_trunk import XFEAT_DIM, XFeatTrunk, cell_keypoints, sample_descriptors
from .config import COARSE_STRIDE, SparseEpiMatcherConfig
from .fine import keypoint_matches, patch_projection
from .grid import sinusoidal_pe_2d, token_centers
from .transport import mutual_matches, sinkhorn

__all__ = ["SparseEpiMatcher"]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def _conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class SparseEpiMatcher(nn.Module):
    """Sparse Epipolar Matcher (the package docstring gives the pipeline).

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
            self.adapter = nn.Sequential(
                nn.Conv2d(XFEAT_DIM, 2 * XFEAT_DIM, 3, padding=1),
                nn.ReLU(inplace=True),
                nn.Conv2d(2 * XFEAT_DIM, XFEAT_DIM, 1),
            )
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
        k = (cfg.token_cell_hw[0] // COARSE_STRIDE, cfg.token_cell_hw[1] // COARSE_STRIDE)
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
        k = (cfg.token_cell_hw[0] // COARSE_STRIDE, cfg.token_cell_hw[1] // COARSE_STRIDE)
        pooled = F.avg_pool2d(t["dense"], kernel_size=k, stride=k)
        tokens = pooled + self.adapter(pooled)
        kp, score = cell_keypoints(
            t["heatmap"],
            t["reliability"],
            cfg.token_cell_hw,
            int(cfg.xfeat_keypoints_per_cell),
            float(cfg.xfeat_detection_threshold),
        )
        return {
            "coarse": F.normalize(tokens.flatten(2).transpose(1, 2), dim=-1),
            "keypoints": kp,
            "keypoint_scores": score,
            "keypoint_descriptors": sample_descriptors(t["dense"], kp, cfg.image_hw),
        }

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
            ``sinkhorn_iterations`` (0-d int64): Sinkhorn iterations run; ``sinkhorn_error
            [B]``: the largest relative marginal error of ``P`` (:func:`.transport.sinkhorn`);
            ``fine_keypoints1 [B x M x 2]``: soft-argmax refinement of the partner of every
            token; ``fine_confidence0 [B x M]``: peak of that softmax;
            ``patch_similarity0 [B x M]``: cosine similarity of the flattened patches;
            ``keypoints0 / keypoints1 [B x K x 2]``, ``scores [B x K]`` (patch similarity),
            ``match_mask [B x K]`` (bool, False for padding when fewer than K matches),
            ``matches_before_top_k [B]``: the valid matches the top-K ranked (mutual with
            ``P > tau``; XFeat trunk: keypoint matches inside them),
            ``match_indices [B x K]`` (image-0 token of each row),
            ``descriptors0 / descriptors1 [B x K x fine_dim]``: unit fine descriptors at the keypoints.

        Trunk ``"xfeat"`` (``n`` keypoints per cell, ``K = min(top_k, M n)``): the fine outputs of
        each token are those of its most similar keypoint match (``fine_keypoints0 [B x M x 2]``
        its image-0 keypoint, ``fine_keypoints1`` its partner; the token centre and the partner
        token's centre, with ``fine_valid0 [B x M]`` False, where it has none);
        ``patch_similarity0`` / ``scores`` are descriptor cosine similarities, ``match_indices``
        the image-0 token of each row, ``descriptors*`` are 64-d. The fine stage is
        :func:`epidiff.models.matcher.fine.patch_projection` (ResNet) or
        :func:`epidiff.models.matcher.fine.keypoint_matches` (XFeat).
        """
        cfg = self.cfg
        F0, F1 = f0["coarse"], f1["coarse"]
        if F0.ndim != 3 or F0.shape != F1.shape:
            raise ValueError(f"match_features: coarse features differ: {list(F0.shape)} vs {list(F1.shape)}")
        B, M, d = F0.shape
        N = F1.shape[1]
        scale = cfg.xfeat_temperature if cfg.trunk == "xfeat" else math.sqrt(d) * cfg.temperature
        with exact_geometry():  # scores and Sinkhorn in float32: the partner argmax and tau decide matches
            T0, T1 = exact_float(F0), exact_float(F1)
            if cfg.trunk != "xfeat" and cfg.token_norm == "sqrt_d":
                T0, T1 = (math.sqrt(d) * F.normalize(t, dim=-1) for t in (T0, T1))
            S = torch.einsum("bmd,bnd->bmn", T0, T1) / scale
            transport = sinkhorn(
                S,
                cfg.sinkhorn_iters,
                self.bin_score if cfg.dustbin else None,
                tol=cfg.sinkhorn_tol,
                grad_iters=cfg.sinkhorn_grad_iters,
            )
        log_assign = transport.log_assignment
        P = log_assign[:, :M, :N].exp()
        matches0, matches1, mscores0 = mutual_matches(P.detach(), cfg.tau)

        c = token_centers(cfg.grid_hw, cfg.token_cell_hw, P)  # (M, 2), same grid in both images
        c0 = c.expand(B, M, 2)
        mass = P.sum(2)
        with exact_geometry():  # keypoint coordinates: a float32 product, also under autocast
            soft1 = (P @ c) / mass.clamp_min(1e-12)[..., None]
        prob, partner = P.max(dim=2)
        common = {
            "scores_matrix": S,
            "log_assignment": log_assign,
            "assignment": P,
            "matches0": matches0,
            "matches1": matches1,
            "matching_scores0": mscores0,
            "coarse_keypoints0": c0,
            "coarse_keypoints1": c.expand(B, N, 2),
            "soft_keypoints1": soft1,
            "soft_mass0": mass,
            "partner0": partner,
            "partner_prob0": prob,
            "sinkhorn_iterations": torch.tensor(transport.iterations),
            "sinkhorn_error": transport.marginal_error,
        }
        with section("fine stage"):
            if cfg.trunk == "xfeat":
                return {**common, **keypoint_matches(cfg, f0, f1, partner, matches0, c)}
            return {**common, **patch_projection(cfg, f0, f1, c, partner, matches0)}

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
