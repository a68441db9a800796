"""Stage 3 configuration: :class:`GraphSVDConfig`, the architecture, solver and loss parameters of GraphDiffSVD."""

from __future__ import annotations

from dataclasses import dataclass

from ...checks import require_floats, require_ints
from ...errors import ConfigError

__all__ = ["GraphSVDConfig", "EPI_MODES"]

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
    #: pose only (inference): reweighted 8-point steps polishing the selected hypothesis
    #: (:func:`epidiff.models.graph_svd.solver.reweighted_essential`); 0, the paper's single solve
    pose_irls_steps: int = 0
    pose_irls_sigma_px: float = 1.0  #: width of the Cauchy kernel of those steps (px)

    def __post_init__(self) -> None:
        require_ints(
            self, ("d_model", "n_layers", "n_heads", "ffn_mult", "n_hyp", "n_iters", "min_active"), "GraphSVDConfig."
        )
        require_ints(self, ("k_knn", "k_knn_2d", "pose_irls_steps"), "GraphSVDConfig.", minimum=0)
        if self.d_model % self.n_heads:
            raise ConfigError(f"GraphSVDConfig: n_heads={self.n_heads} must divide d_model={self.d_model}")
        if self.epi_mode not in EPI_MODES:
            raise ConfigError(f"GraphSVDConfig.epi_mode: expected one of {EPI_MODES}, got {self.epi_mode!r}")
        require_floats(
            self,
            ("sampson_clamp_px2", "label_threshold_px2", "select_temperature", "weight_floor", "pose_irls_sigma_px"),
            "GraphSVDConfig.",
            expected="> 0",
        )
        for f in ("w_align", "w_epi", "w_svd", "min_flow_px", "dropout"):
            if float(getattr(self, f)) < 0:
                raise ConfigError(f"GraphSVDConfig.{f}: expected >= 0, got {getattr(self, f)!r}")
        if not 0 < self.min_weight < 1 or not 0 < self.inlier_weight < 1:
            raise ConfigError(
                f"GraphSVDConfig: min_weight and inlier_weight must lie in (0, 1), got "
                f"{self.min_weight}, {self.inlier_weight}"
            )
