"""The Sparse Epi Matcher as a matcher (the paper's Sec. III), registered as "Sparse Epi Matcher".

Images of any size are resized to the network resolution (``image_hw``, default 480 x 640,
per-axis scale as :func:`epidiff.data.resize.resize_image_and_K`), matched by
:class:`epidiff.models.matcher.SparseEpiMatcher` and the keypoints mapped back to ORIGINAL
pixels with :func:`epidiff.data.resize.keypoints_to_original` (docs/CONVENTIONS.md). Inference runs under
``torch.inference_mode`` on the configured device; :meth:`SparseEpiMatcherRunner.extract_batch`
describes several frames in one forward pass (features reusable by ``match_features``).

Layering: this module sits in ``matchers`` but wraps a model of ``models`` and reads its
checkpoints with :func:`epidiff.models.load_model` (never through ``train``); those imports
happen inside the functions that need them, so that importing :mod:`epidiff.matchers` never
pulls the model code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import cv2
import numpy as np
import torch

from ..config import config_or_default, from_dict
from ..data.resize import keypoints_to_original, resize_image_and_K
from ..devices import check_device_name
from ..errors import ConfigError
from ..paths import resolve
from ..registry import Trained
from .base import Correspondences, check_image, register_matcher

if TYPE_CHECKING:  # pragma: no cover
    from ..models.matcher import SparseEpiMatcher

__all__ = ["EpiMatcherConfig", "EpiFeatures", "SparseEpiMatcherRunner"]


@dataclass(frozen=True)
class EpiMatcherConfig:
    """Parameters of the "Sparse Epi Matcher" matcher.

    Attributes:
        checkpoint: a checkpoint holding a ``"sparse_epi_matcher"`` model (a ``"matcher"`` task
            checkpoint of :mod:`epidiff.train`, read with :func:`epidiff.models.load_model`);
            relative paths are relative to the repository root. ``None``: an untrained model
            (random initialisation with ``seed``), the "untrained" reference.
        model: :class:`SparseEpiMatcherConfig` fields overriding those of the checkpoint (e.g.
            ``tau``, ``top_k``, ``sinkhorn_iters``); with ``checkpoint=None`` the configuration of
            the untrained model. Fields that change the weights' shapes make loading fail.
        device: torch device string the model runs on ("cpu", "cuda", "cuda:1").
        grey: convert RGB input to grey (cv2) before matching, as the KITTI grey cameras.
        min_score: drop matches whose patch cosine similarity is below this (-1 keeps all).
        return_descriptors: put the unit fine descriptors in ``desc0`` / ``desc1``.
        seed: seed of the random initialisation when ``checkpoint`` is None.
    """

    checkpoint: str | None = None
    model: Mapping[str, Any] = field(default_factory=dict)
    device: str = "cpu"
    grey: bool = True
    min_score: float = -1.0
    return_descriptors: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.model, Mapping):
            raise ConfigError(f"EpiMatcherConfig.model: expected a mapping, got {type(self.model).__name__}")
        check_device_name(self.device, "EpiMatcherConfig.device", str_only=False)


def _load_network(
    checkpoint: str | None, overrides: Mapping[str, Any], seed: int, device: torch.device
) -> "SparseEpiMatcher":
    """The network: from ``checkpoint`` by :func:`epidiff.models.load_model` (which must hold a
    ``"sparse_epi_matcher"`` model), or untrained (random initialisation with ``seed``), in
    ``eval()`` mode on ``device``."""
    from ..models.matcher import SparseEpiMatcher, SparseEpiMatcherConfig
    from ..models.registry import load_model

    if checkpoint is None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return SparseEpiMatcher(from_dict(SparseEpiMatcherConfig, dict(overrides))).eval().to(device)
    return load_model(resolve(checkpoint), device, expect="sparse_epi_matcher", overrides=overrides).model  # type: ignore[return-value]


@dataclass(frozen=True)
class EpiFeatures:
    """Network features of one image, reusable for the pair before and after it.

    Attributes:
        feats: :meth:`SparseEpiMatcher.extract` output for a batch of one, on the model device
            (:meth:`SparseEpiMatcherRunner.extract_batch` gives each image its own copy).
        scale_xy: ``(2,)`` ``(W_net / W, H_net / H)`` of the resize.
        shape: ``(H, W)`` of the original image.
    """

    feats: dict[str, torch.Tensor]
    scale_xy: np.ndarray
    shape: tuple[int, int]


@register_matcher("Sparse Epi Matcher")
class SparseEpiMatcherRunner:
    """Stage 1 of EpiDiffVO behind the :class:`~epidiff.matchers.base.Matcher` interface.

    ``Correspondences.scores`` is the patch cosine similarity (paper ``sim(p1, p2)``), matches
    sorted by descending score; at most ``top_k`` per pair.
    """

    name = "Sparse Epi Matcher"
    config_cls = EpiMatcherConfig
    trained = Trained("matcher_ckpt", "notebooks/02_train_matcher.ipynb")
    uses_device = True

    def __init__(self, cfg: EpiMatcherConfig | None = None) -> None:
        self.cfg = config_or_default(cfg, EpiMatcherConfig, "SparseEpiMatcherRunner")
        self.device = torch.device(self.cfg.device)
        self.model = _load_network(self.cfg.checkpoint, self.cfg.model, self.cfg.seed, self.device)

    def _prepare(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
        """``(image (C, H_net, W_net) uint8, scale_xy, original (H, W))`` of one input image."""
        a = check_image(img)
        if self.cfg.grey and a.ndim == 3:
            a = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)
        img_r, _, scale = resize_image_and_K(a, np.eye(3), self.model.cfg.image_hw)
        chw = img_r[None] if img_r.ndim == 2 else np.moveaxis(img_r, 2, 0)
        return np.ascontiguousarray(chw), scale, (int(a.shape[0]), int(a.shape[1]))

    def extract(self, img: np.ndarray) -> EpiFeatures:
        """Resize one image (``(H, W)`` / ``(H, W, 3)`` uint8, ORIGINAL size) and extract features."""
        return self.extract_batch([img])[0]

    def extract_batch(self, images: Sequence[np.ndarray]) -> list[EpiFeatures]:
        """Features of several images (any sizes, each as :meth:`extract`) from ONE forward pass
        of the trunk over the stack of resized images.

        The model is in eval mode (BatchNorm with its running statistics), so an image's features
        do not depend on the others of the batch (equal to :meth:`extract` of it alone up to float
        rounding of the batched convolutions). Each returned feature owns its tensors (copies of
        its batch row), so freeing one frees its memory.
        """
        if not len(images):
            return []
        if self.model.training:
            raise RuntimeError(
                "SparseEpiMatcherRunner.extract_batch: the model must be in eval mode "
                "(BatchNorm would mix the images of the batch)"
            )
        prep = [self._prepare(im) for im in images]
        chans = {p[0].shape[0] for p in prep}
        arrs = [p[0] for p in prep]
        if len(chans) > 1:  # grey and RGB mixed: grey as three equal channels, as extract() does
            arrs = [np.repeat(a, 3, 0) if a.shape[0] == 1 else a for a in arrs]
        x = torch.from_numpy(np.stack(arrs)).to(self.device)
        with torch.inference_mode():
            feats = self.model.extract(x.float() / 255.0)
            rows = [{k: v[b : b + 1].clone() for k, v in feats.items()} for b in range(len(prep))]
        return [EpiFeatures(r, scale, shape) for r, (_, scale, shape) in zip(rows, prep)]

    def match_features(self, f0: EpiFeatures, f1: EpiFeatures) -> Correspondences:
        """Match precomputed features of image i (``f0``) to image j (``f1``)."""
        with torch.inference_mode():
            out = self.model.match_features(f0.feats, f1.feats)
        keep = out["match_mask"][0] & (out["scores"][0] >= self.cfg.min_score)
        k0 = out["keypoints0"][0][keep].double().cpu().numpy()
        k1 = out["keypoints1"][0][keep].double().cpu().numpy()
        ret_d = self.cfg.return_descriptors
        return Correspondences(
            x0=keypoints_to_original(k0, f0.scale_xy),
            x1=keypoints_to_original(k1, f1.scale_xy),
            scores=out["scores"][0][keep].double().cpu().numpy(),
            desc0=out["descriptors0"][0][keep].float().cpu().numpy() if ret_d else None,
            desc1=out["descriptors1"][0][keep].float().cpu().numpy() if ret_d else None,
        )

    def transport_report(self, img0: np.ndarray, img1: np.ndarray) -> dict[str, float]:
        """The assignment and the top-K of one pair: what :meth:`match` does not return.

        Returns:
            ``sinkhorn_iterations``, ``sinkhorn_error`` (the largest relative error of a row or
            column sum of ``P``, dustbin included), ``row_sum_min`` / ``row_sum_max`` and
            ``col_sum_min`` / ``col_sum_max`` of ``P`` over the real tokens (1 for a doubly
            stochastic ``P`` without dustbin; below 1 where a dustbin takes mass),
            ``matches_before_top_k`` and ``matches_after_top_k``.
        """
        f0, f1 = self.extract(img0), self.extract(img1)
        with torch.inference_mode():
            out = self.model.match_features(f0.feats, f1.feats)
        P = out["assignment"][0].double()
        return {
            "sinkhorn_iterations": int(out["sinkhorn_iterations"]),
            "sinkhorn_error": float(out["sinkhorn_error"][0]),
            "row_sum_min": float(P.sum(1).min()),
            "row_sum_max": float(P.sum(1).max()),
            "col_sum_min": float(P.sum(0).min()),
            "col_sum_max": float(P.sum(0).max()),
            "matches_before_top_k": int(out["matches_before_top_k"][0]),
            "matches_after_top_k": int(out["match_mask"][0].sum()),
        }

    def match(self, img0: np.ndarray, img1: np.ndarray) -> Correspondences:
        """Match image i to image j (see :class:`epidiff.matchers.base.Matcher`)."""
        return self.match_features(self.extract(img0), self.extract(img1))
