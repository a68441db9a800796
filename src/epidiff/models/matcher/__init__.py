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
4. Score matrix ``S = F0 F1^T / (sqrt(d) * temperature)`` (paper ``S_1 = F^_1 F^_2^T``), with
   every token scaled to norm ``sqrt(d)`` first (``token_norm="sqrt_d"``: the unit-variance
   features that the ``1/sqrt(d)`` scale assumes; raw ResNet tokens have squared norms of
   about 2,000, for which Sinkhorn does not converge in thousands of iterations).
5. Log-domain Sinkhorn (paper ``P_1 = Sinkhorn(S_1)``), optionally with a SuperGlue dustbin,
   iterated until every row and column sum is within ``sinkhorn_tol`` of its marginal (the
   paper's doubly stochastic ``P``), at most ``sinkhorn_iters`` iterations (a warning when the
   cap is hit); :func:`epidiff.models.matcher.transport.sinkhorn`.
6. Mutual nearest matches with ``P > tau`` (paper ``M = {(i, j) | P_1(i, j) > tau}``).
7. Patch projection: fine features (stride 4 or 8, ``fine_dim`` channels) are sampled in a
   ``patch_size x patch_size`` window around each token's centre in image 0 and around its
   partner's centre in image 1. The cosine similarity of the fine feature at the image-0 centre
   with every window position of image 1, softmaxed with ``fine_temperature`` (soft-argmax),
   gives the sub-pixel keypoint ``x1``; ``x0`` is the image-0 token centre (LoFTR's fine stage).
8. Cosine similarity of the flattened patch descriptors ``p0`` (around ``x0``) and ``p1``
   (around ``x1``) scores each match (paper ``sim(p1, p2)``); the top-K by this score are kept.

Keypoints are in NETWORK pixels (OpenCV convention: integer coordinates at pixel centres).
Under ``torch.autocast`` the network layers (trunk, token and fine heads) run in reduced
precision; everything after their feature maps runs in float32 with autocast off
(:func:`epidiff.geometry.precision.exact_geometry`): the score matrix and the Sinkhorn
normalisation, the soft correspondences, and the whole fine stage (bilinear samples,
similarities, soft-argmax, patch scores), so the keypoints are the float32 function of the
network's features on every CPU and GPU.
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

Modules: :mod:`.config` (:class:`SparseEpiMatcherConfig`), :mod:`.grid` (steps 2-3: token
centres, positional encoding, point sampling), :mod:`.transport` (steps 5-6), :mod:`.fine`
(steps 7-8 and 7'), :mod:`.model` (:class:`SparseEpiMatcher`: the trunk layers, steps 1-4 and
the pipeline).
"""

from .config import SparseEpiMatcherConfig
from .grid import sample_points, sinusoidal_pe_2d, token_centers
from .model import SparseEpiMatcher
from .transport import SinkhornResult, log_sinkhorn, mutual_matches, sinkhorn

__all__ = [
    "SparseEpiMatcherConfig",
    "SparseEpiMatcher",
    "sinusoidal_pe_2d",
    "log_sinkhorn",
    "sinkhorn",
    "SinkhornResult",
    "mutual_matches",
    "token_centers",
    "sample_points",
]
