"""SIFT matcher (OpenCV SIFT, Lowe ratio test, optional mutual check), registered as "SIFT".

The reference rows "SIFT + RANSAC", "SIFT + MAGSAC++", ... (the paper's Sec. III) use this matcher.
Nearest neighbours are found by one vectorised brute-force L2 search (numpy, float32 in row
blocks), so matching is exact and deterministic.

Sequences: :meth:`SiftMatcher.detect` + :meth:`SiftMatcher.match_features` split the two steps, so
a caller detects each frame once and reuses its features for the pair before and the pair after
it (the evaluation does, :func:`epidiff.eval.pipeline.evaluate_sequence`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..checks import require_at_least
from ..errors import ConfigError
from .base import Correspondences, check_image, register_matcher
from ..config import config_or_default

__all__ = ["SiftConfig", "SiftFeatures", "SiftMatcher", "ratio_mutual_match"]


@dataclass(frozen=True)
class SiftConfig:
    """Parameters of :class:`SiftMatcher`.

    Attributes:
        n_features: keypoints kept per image (best by detector response; OpenCV ``nfeatures``).
        ratio: Lowe ratio test, keep a match when ``d1 < ratio * d2`` (L2 descriptor distances).
        mutual: also require that the match is the nearest neighbour in the reverse direction.
        contrast_threshold: OpenCV SIFT ``contrastThreshold``.
        edge_threshold: OpenCV SIFT ``edgeThreshold``.
        sigma: OpenCV SIFT ``sigma`` of the base Gaussian.
        n_octave_layers: OpenCV SIFT ``nOctaveLayers``.
        root_sift: map descriptors to RootSIFT (L1-normalise, square root) before matching.
        return_descriptors: put the matched descriptors in ``Correspondences.desc0/desc1``.
        block_rows: rows of the distance matrix computed at once (bounds memory to
            ``block_rows * n_features * 4`` bytes).
    """

    n_features: int = 4000
    ratio: float = 0.8
    mutual: bool = True
    contrast_threshold: float = 0.04
    edge_threshold: float = 10.0
    sigma: float = 1.6
    n_octave_layers: int = 3
    root_sift: bool = False
    return_descriptors: bool = False
    block_rows: int = 2048

    def __post_init__(self) -> None:
        require_at_least(self, ("n_features",), "SiftConfig.")
        if not 0.0 < self.ratio <= 1.0:
            raise ConfigError(f"SiftConfig.ratio: expected in (0, 1], got {self.ratio}")
        require_at_least(self, ("block_rows", "n_octave_layers"), "SiftConfig.")


@dataclass(frozen=True)
class SiftFeatures:
    """Keypoints and descriptors of one image.

    Attributes:
        kpts: ``(N, 2)`` float64 keypoint positions, ORIGINAL pixels (x right, y down).
        desc: ``(N, 128)`` float32 descriptors (RootSIFT when configured).
        image_size: ``(H, W)`` of the image they come from.
    """

    kpts: np.ndarray
    desc: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.kpts.shape[0])


def ratio_mutual_match(
    desc0: np.ndarray, desc1: np.ndarray, ratio: float, mutual: bool, block_rows: int = 2048
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Brute-force L2 nearest neighbours with Lowe's ratio test and an optional mutual check.

    Args:
        desc0: ``(N0, D)`` descriptors of image i.
        desc1: ``(N1, D)`` descriptors of image j.
        ratio: keep ``i -> nn(i)`` when ``d1 < ratio * d2`` (first / second neighbour distance).
        mutual: also require ``nn_{1->0}(nn_{0->1}(i)) == i``.
        block_rows: rows of the ``(N0, N1)`` distance matrix computed at once.

    Returns:
        ``(idx0 (M,), idx1 (M,), dist_ratio (M,))``: indices into ``desc0`` / ``desc1`` and the
        ratio ``d1 / d2`` of each kept match. Empty when ``N0 == 0`` or ``N1 < 2``.
    """
    d0 = np.ascontiguousarray(desc0, dtype=np.float32)
    d1 = np.ascontiguousarray(desc1, dtype=np.float32)
    if d0.ndim != 2 or d1.ndim != 2 or d0.shape[1] != d1.shape[1]:
        raise ConfigError(f"ratio_mutual_match: expected (N0, D) and (N1, D) descriptors, got {d0.shape}, {d1.shape}")
    n0, n1 = d0.shape[0], d1.shape[0]
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float64))
    if n0 == 0 or n1 < 2:
        return empty
    sq1 = np.einsum("ij,ij->i", d1, d1)
    nn1 = np.empty(n0, np.int64)
    best = np.empty((n0, 2), np.float64)
    col_min = np.full(n1, np.inf, np.float64)
    col_arg = np.zeros(n1, np.int64)
    rows = np.arange(n0)
    for s in range(0, n0, block_rows):
        a = d0[s : s + block_rows]
        dist2 = np.einsum("ij,ij->i", a, a)[:, None] + sq1[None, :] - 2.0 * (a @ d1.T)
        np.maximum(dist2, 0.0, out=dist2)
        top2 = np.argpartition(dist2, 1, axis=1)[:, :2]
        v = np.take_along_axis(dist2, top2, axis=1)
        order = np.argsort(v, axis=1)
        top2 = np.take_along_axis(top2, order, axis=1)
        v = np.take_along_axis(v, order, axis=1)
        nn1[s : s + len(a)] = top2[:, 0]
        best[s : s + len(a)] = v
        if mutual:
            blk_arg = np.argmin(dist2, axis=0)
            blk_min = dist2[blk_arg, np.arange(n1)]
            better = blk_min < col_min
            col_min[better] = blk_min[better]
            col_arg[better] = blk_arg[better] + s
    dist = np.sqrt(best)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(dist[:, 1] > 0, dist[:, 0] / dist[:, 1], 1.0)
    keep = r < ratio
    if mutual:
        keep &= col_arg[nn1] == rows
    return rows[keep], nn1[keep], r[keep]


@register_matcher("SIFT")
class SiftMatcher:
    """OpenCV SIFT keypoints, brute-force L2 matching, ratio test and mutual check.

    ``Correspondences.scores`` is ``1 - d1/d2`` (in ``[0, 1]``, higher is better); matches are
    returned sorted by descending score (the order PROSAC-type samplers expect).
    """

    name = "SIFT"
    config_cls = SiftConfig

    def __init__(self, cfg: SiftConfig | None = None) -> None:
        self.cfg = config_or_default(cfg, SiftConfig, "SiftMatcher")
        self._sift = cv2.SIFT_create(
            nfeatures=self.cfg.n_features,
            nOctaveLayers=self.cfg.n_octave_layers,
            contrastThreshold=self.cfg.contrast_threshold,
            edgeThreshold=self.cfg.edge_threshold,
            sigma=self.cfg.sigma,
        )

    def detect(self, img: np.ndarray) -> SiftFeatures:
        """Detect and describe SIFT keypoints of one image.

        Args:
            img: ``(H, W)`` uint8 grey or ``(H, W, 3)`` uint8 RGB, ORIGINAL resolution.

        Returns:
            :class:`SiftFeatures` with at most ``cfg.n_features`` keypoints.
        """
        a = check_image(img)
        grey = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) if a.ndim == 3 else np.ascontiguousarray(a)
        kps, desc = self._sift.detectAndCompute(grey, None)
        if not kps or desc is None:
            return SiftFeatures(np.zeros((0, 2)), np.zeros((0, 128), np.float32), grey.shape[:2])
        kpts = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
        desc = np.asarray(desc, np.float32)
        if self.cfg.root_sift:
            desc = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12))
        return SiftFeatures(kpts, desc, (int(grey.shape[0]), int(grey.shape[1])))

    def match_features(self, f0: SiftFeatures, f1: SiftFeatures) -> Correspondences:
        """Match precomputed features of image i (``f0``) to image j (``f1``)."""
        i0, i1, r = ratio_mutual_match(f0.desc, f1.desc, self.cfg.ratio, self.cfg.mutual, self.cfg.block_rows)
        order = np.argsort(r, kind="stable")
        i0, i1, r = i0[order], i1[order], r[order]
        ret_d = self.cfg.return_descriptors
        return Correspondences(
            x0=f0.kpts[i0],
            x1=f1.kpts[i1],
            scores=1.0 - r,
            desc0=f0.desc[i0] if ret_d else None,
            desc1=f1.desc[i1] if ret_d else None,
        )

    def match(self, img0: np.ndarray, img1: np.ndarray) -> Correspondences:
        """Match image i to image j (see :class:`epidiff.matchers.base.Matcher`)."""
        return self.match_features(self.detect(img0), self.detect(img1))
