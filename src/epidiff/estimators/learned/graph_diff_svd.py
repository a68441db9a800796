"""The ``"GraphDiffSVD"`` estimator: a trained :class:`epidiff.models.graph_svd.GraphDiffSVD`
behind the :class:`epidiff.estimators.Estimator` interface (the paper's Sec. III).

Per pair: the keypoints of image i are lifted with ``depth0`` (the depth of frame i, metres;
``lift_keypoints``), the 3-D Steiner and 2-D kNN graphs are built
(:func:`epidiff.models.graph_batch.sample_graph_masks`; without depth every node is connected by
its 2-D kNN edges only), and the network's hard-selected hypothesis gives ``E``, the chirality
test ``R, t`` (unit). Inliers are the correspondences whose weight in the selected hypothesis
exceeds ``inlier_weight``. Degenerate input (fewer than ``min_active`` weighted
correspondences, zero motion, a non-finite solve, chirality failure, a solver exception) is
returned as ``ok=False`` with a readable status, never as NaN or an exception. Malformed inputs
(shapes, a bad K) raise ``ConfigError``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ...checks import is_int
from ...errors import ConfigError
from ...geometry.stereo import lift_keypoints
from ...models.graph_batch import sample_graph_masks
from ...models.graph_svd import GraphDiffSVD
from ...models.registry import load_model
from ...registry import Trained
from ..base import EstimatorResult, checked_input, register_estimator

__all__ = ["GraphDiffSVDEstimatorConfig", "GraphDiffSVDEstimator"]

_FAIL = {
    1: "too few weighted correspondences",
    2: "degenerate: zero motion",
    3: "non-finite solve",
    4: "chirality: too few weighted inliers in front of both cameras",
}


@dataclass(frozen=True)
class GraphDiffSVDEstimatorConfig:
    """Attributes:
    checkpoint: a checkpoint holding a ``"graph_diff_svd"`` model (a ``"graph"`` task
        checkpoint, notebook 04); required (the empty default raises ConfigError).
    device: torch device of the network (``"cpu"``, ``"cuda"``).
    inlier_weight: override of the model's inlier weight threshold (``None``: the model's).
    max_corr: at most this many correspondences go to the network (evenly spaced subset;
        the rest are reported as outliers).
    """

    checkpoint: str = ""
    device: str = "cpu"
    inlier_weight: float | None = None
    max_corr: int = 2048

    def __post_init__(self) -> None:
        if not isinstance(self.checkpoint, str) or not self.checkpoint:
            raise ConfigError(
                f"GraphDiffSVD.checkpoint: required, a 'graph' task checkpoint (written by "
                f"notebooks/04_train_graph_svd.ipynb), got {self.checkpoint!r}"
            )
        if self.inlier_weight is not None and not 0 < self.inlier_weight < 1:
            raise ConfigError(f"GraphDiffSVD.inlier_weight: expected in (0, 1), got {self.inlier_weight!r}")
        if not is_int(self.max_corr) or self.max_corr < 8:
            raise ConfigError(f"GraphDiffSVD.max_corr: expected an integer >= 8, got {self.max_corr!r}")


@register_estimator("GraphDiffSVD")
class GraphDiffSVDEstimator:
    """Trained GraphDiffSVD; ``estimate(x0, x1, K, image_size_hw=None, depth0=None)``."""

    name = "GraphDiffSVD"
    config_cls = GraphDiffSVDEstimatorConfig
    trained = Trained("graph_ckpt", "notebooks/04_train_graph_svd.ipynb")
    uses_device = True
    #: the evaluation passes the depth of frame i as ``depth0`` to estimators with this flag
    uses_depth = True

    def __init__(self, cfg: GraphDiffSVDEstimatorConfig) -> None:
        if not isinstance(cfg, GraphDiffSVDEstimatorConfig):
            raise ConfigError(
                f"GraphDiffSVDEstimator: expected a GraphDiffSVDEstimatorConfig, got {type(cfg).__name__}"
            )
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        self.model: GraphDiffSVD = load_model(cfg.checkpoint, self.device, expect="graph_diff_svd").model  # type: ignore[assignment]
        self.mcfg = self.model.cfg

    def estimate(
        self,
        x0: np.ndarray,
        x1: np.ndarray,
        K: np.ndarray,
        image_size_hw: tuple[int, int] | None = None,
        depth0: np.ndarray | None = None,
        scores: np.ndarray | None = None,
    ) -> EstimatorResult:
        """Relative pose of image j w.r.t. image i (docs/CONVENTIONS.md: ``x1_n^T E x0_n = 0``, ``X_j = R X_i + t``).

        Args:
            x0: ``(N, 2)`` pixels of image i (ORIGINAL resolution); x1: ``(N, 2)`` of image j.
            K: ``(3, 3)`` intrinsics shared by both images.
            image_size_hw: unused (interface).
            depth0: ``(H, W)`` depth of image i in metres (NaN / <= 0 unknown), or None.
            scores: ``(N,)`` matcher scores (used when the model was trained with them).
        """
        # zero motion is the network's own check (fail code 2): no flow floor here
        a, b, Km, failure = checked_input(x0, x1, K, 0.0, self.mcfg.min_active, "GraphDiffSVD.estimate")
        if failure is not None:
            return failure
        n = len(a)
        if depth0 is not None:
            P, valid = lift_keypoints(a, depth0, Km)
        else:
            P, valid = np.zeros((n, 3)), np.zeros(n, bool)
        return self.estimate_lifted(a, b, Km, P, valid, scores)

    @torch.no_grad()
    def estimate_lifted(
        self,
        x0: np.ndarray,
        x1: np.ndarray,
        K: np.ndarray,
        P: np.ndarray,
        valid: np.ndarray,
        scores: np.ndarray | None = None,
    ) -> EstimatorResult:
        """As :meth:`estimate` with the lifted points given: ``P (N, 3)`` metres, ``valid (N,)``."""
        n = len(x0)
        use = np.arange(n) if n <= self.cfg.max_corr else np.linspace(0, n - 1, self.cfg.max_corr).round().astype(int)
        valid = np.asarray(valid, bool) & np.isfinite(P).all(1)
        P = np.where(valid[:, None], P, 0.0)
        try:
            m3, m2, _ = sample_graph_masks(x0[use], P[use], valid[use], self.mcfg.k_knn, self.mcfg.k_knn_2d)
            dev = self.device
            t = lambda v, dt=torch.float64: torch.as_tensor(np.ascontiguousarray(v), dtype=dt, device=dev)[None]  # noqa: E731
            sc = t(scores[use]) if scores is not None else None
            out = self.model(
                t(x0[use]),
                t(x1[use]),
                t(K),
                t(P[use]),
                t(valid[use], torch.bool),
                torch.ones(1, len(use), dtype=torch.bool, device=dev),
                t(m3, torch.bool),
                t(m2, torch.bool),
                scores=sc,
                with_pose=True,
            )
        except (RuntimeError, ValueError, np.linalg.LinAlgError) as exc:
            return EstimatorResult.failure(n, f"GraphDiffSVD: solver failed: {exc}")
        thr = self.cfg.inlier_weight if self.cfg.inlier_weight is not None else self.mcfg.inlier_weight
        w = out["w_sel"][0].cpu().numpy()
        inl = np.zeros(n, bool)
        inl[use] = w > thr
        fail = int(out["fail"][0])
        if fail:
            extra = (
                f" ({int(out['n_active'][0])} active < {self.mcfg.min_active})"
                if fail == 1
                else f" (median flow {float(out['median_flow_px'][0]):.3g} px < {self.mcfg.min_flow_px:g})"
                if fail == 2
                else f" ({int(out['n_front'][0])} in front)"
                if fail == 4
                else ""
            )
            return EstimatorResult.failure(n, f"GraphDiffSVD: {_FAIL.get(fail, 'failed')}{extra}", inl)
        E = out["E"][0].cpu().numpy()
        R = out["R"][0].cpu().numpy()
        tv = out["t"][0].cpu().numpy()
        return EstimatorResult(
            E=E, R=R, t=tv / np.linalg.norm(tv), inliers=inl, ok=True, status="ok", n_in_front=int(out["n_front"][0])
        )
