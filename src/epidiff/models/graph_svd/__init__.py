"""GraphDiffSVD: Graph Propagation Transformer + weighted differentiable SVD (paper Sec. III, IV
"Uplifted keypoint Steiner Graph, Graph Transformer and Pose Estimation"; the paper's Sec. III).

A graph transformer over the correspondences of a pair gives per-correspondence weights for
``M`` hypotheses; each hypothesis is a weighted 8-point essential matrix, the best is selected
by its weighted Sampson residual, and its pose is recovered with the chirality test and a
metric scale from the lifted points. Modules:

- :mod:`.config`: :class:`GraphSVDConfig`.
- :mod:`.network`: :class:`GraphDiffSVD`, the transformer (inputs, attention blocks, passes).
- :mod:`.solver`: :func:`weighted_svd_hypotheses` (hypotheses, scores, selection),
  :func:`metric_scale_torch` and the pose of the selected hypothesis.
- :mod:`.losses`: :func:`graph_svd_losses`.
"""

from .config import GraphSVDConfig
from .losses import graph_svd_losses
from .network import N_FEATURES, GraphDiffSVD
from .solver import metric_scale_torch, weighted_svd_hypotheses

__all__ = [
    "GraphSVDConfig",
    "GraphDiffSVD",
    "weighted_svd_hypotheses",
    "metric_scale_torch",
    "graph_svd_losses",
    "N_FEATURES",
]
