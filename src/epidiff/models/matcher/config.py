"""Stage 1 configuration: :class:`SparseEpiMatcherConfig`, the parameters of the Sparse Epipolar Matcher."""

from __future__ import annotations

from dataclasses import dataclass

from ...errors import ConfigError

__all__ = ["SparseEpiMatcherConfig", "COARSE_STRIDE", "TRUNKS"]

COARSE_STRIDE = 8  # the stride at which coarse features are fused before pooling to tokens
TRUNKS = ("resnet34", "xfeat")
TOKEN_NORMS = ("sqrt_d", "none")


@dataclass(frozen=True)
class SparseEpiMatcherConfig:
    """Parameters of the Sparse Epipolar Matcher (unknown keys are rejected by ``from_dict``)."""

    image_hw: tuple[int, int] = (480, 640)  # network input H x W in px (paper H=480, W=640)
    token_cell_hw: tuple[int, int] = (24, 32)  # px per coarse token: grid H/24 x W/32 (paper)
    feature_dim: int = 256  # d, channels of the coarse tokens (paper d = 256)
    temperature: float = 0.1  # T in S = F0 F1^T / (sqrt(d) T)
    sinkhorn_iters: int = 3000  # the most log-domain Sinkhorn iterations (a run that reaches it
    #   before sinkhorn_tol warns and reports the pair's marginal error)
    sinkhorn_tol: float | None = 1e-3  # iterate until every row and column sum of P is within
    #   this relative error of its marginal (the paper's doubly stochastic P); None = exactly
    #   sinkhorn_iters iterations, all differentiated
    sinkhorn_grad_iters: int = 20  # training: iterations differentiated, run from the converged
    #   (detached) potentials, so memory does not grow with the iteration count
    token_norm: str = "sqrt_d"  # resnet34 trunk: "sqrt_d" scales every coarse token to norm
    #   sqrt(d), the unit-variance features the score's 1/sqrt(d) assumes; "none" = raw tokens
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
    trunk: str = "resnet34"  # "resnet34" (the paper's, trained) | "xfeat" (frozen XFeat, package docstring)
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
        if ch % COARSE_STRIDE or cw % COARSE_STRIDE or ch <= 0 or cw <= 0:
            raise ConfigError(
                f"SparseEpiMatcherConfig.token_cell_hw: expected positive multiples of "
                f"{COARSE_STRIDE}, got {self.token_cell_hw}"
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
        if int(self.sinkhorn_grad_iters) < 0:
            raise ConfigError(
                f"SparseEpiMatcherConfig.sinkhorn_grad_iters: expected >= 0, got {self.sinkhorn_grad_iters}"
            )
        if self.sinkhorn_tol is not None and not float(self.sinkhorn_tol) > 0:
            raise ConfigError(f"SparseEpiMatcherConfig.sinkhorn_tol: expected > 0 or null, got {self.sinkhorn_tol}")
        if self.token_norm not in TOKEN_NORMS:
            raise ConfigError(
                f"SparseEpiMatcherConfig.token_norm: expected one of {TOKEN_NORMS}, got {self.token_norm!r}"
            )
        if self.feature_dim % 4:
            raise ConfigError(f"SparseEpiMatcherConfig.feature_dim: expected a multiple of 4, got {self.feature_dim}")
        for name in ("temperature", "fine_temperature"):
            if not float(getattr(self, name)) > 0:
                raise ConfigError(f"SparseEpiMatcherConfig.{name}: expected > 0, got {getattr(self, name)}")
        if not 0.0 <= self.tau < 1.0:
            raise ConfigError(f"SparseEpiMatcherConfig.tau: expected in [0, 1), got {self.tau}")
        if self.trunk not in TRUNKS:
            raise ConfigError(f"SparseEpiMatcherConfig.trunk: expected one of {TRUNKS}, got {self.trunk!r}")
        if self.trunk == "xfeat":
            if self.resnet_weights is not None:
                raise ConfigError("SparseEpiMatcherConfig.resnet_weights: the xfeat trunk takes no ResNet weights")
            if not float(self.xfeat_temperature) > 0:
                raise ConfigError(
                    f"SparseEpiMatcherConfig.xfeat_temperature: expected > 0, got {self.xfeat_temperature}"
                )
            if not 1 <= int(self.xfeat_keypoints_per_cell) <= ch * cw:
                raise ConfigError(
                    f"SparseEpiMatcherConfig.xfeat_keypoints_per_cell: expected in [1, {ch * cw}], "
                    f"got {self.xfeat_keypoints_per_cell}"
                )
            if not 0.0 <= float(self.xfeat_detection_threshold) < 1.0:
                raise ConfigError(
                    f"SparseEpiMatcherConfig.xfeat_detection_threshold: expected in [0, 1), "
                    f"got {self.xfeat_detection_threshold}"
                )
            if int(self.xfeat_search_radius) < 0:
                raise ConfigError(
                    f"SparseEpiMatcherConfig.xfeat_search_radius: expected >= 0, got {self.xfeat_search_radius}"
                )

    @property
    def grid_hw(self) -> tuple[int, int]:
        """Token grid ``(H / cell_h, W / cell_w)``: (20, 20) for the defaults."""
        return self.image_hw[0] // self.token_cell_hw[0], self.image_hw[1] // self.token_cell_hw[1]
