"""Training tasks ``"dsac"`` and ``"dfm"``: the learned robust-estimator baselines (the paper's Sec. III).

Data: the matched training pairs of :mod:`epidiff.train.tasks.matched_pairs` (frame pairs
``(i, j)``, ``1 <= j - i <= max_baseline``, of the training sequences, matched once by
``matcher``, default SIFT, kept top ``max_corr`` by score; optionally realigned by the DDPM
refiner, ``refiner_ckpt``), or ``data="synthetic"`` two-view scenes with exact projections (no
images). Ground truth from the poses (docs/CONVENTIONS.md): ``(R, t) = inv(T_i_j)``, ``E_gt = [t]x R`` scaled
to unit Frobenius norm; pairs without motion (``|t| < 1e-6``) or with fewer than ``min_corr``
matches are dropped. Items are padded to ``max_corr`` with a ``mask``.

Optional synthetic corruption (for robustness training and the tests): isotropic Gaussian noise
of ``sigma_px`` on both points, then a share ``outlier_fraction`` of the correspondences gets a
uniformly random ``x1`` inside the image (``is_outlier`` marks them). Training pairs draw fresh
corruption at every access from torch's global RNG (the trainer's seeding and resumption cover
it); validation corruption is fixed per pair by ``data_seed``.

Run: ``python -m epidiff.train --import epidiff.train.tasks.baselines_task dsac --set data=render
--set root=outputs/data --set train.ckpt_out=...`` (``dfm`` likewise).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import essential_from_Rt
from epidiff.models.dfm import DeepFundamentalMatrix, DFMConfig
from epidiff.models.dsac import DSAC, DSACConfig

from ..task_registry import register_task
from .corruption import corrupt, item_rng
from .matched_pairs import MatchedPairsConfig, build_matched_pairs
from .pair_task import MatchedPairsTask
from .synthetic import BoxScene, two_view_set

__all__ = [
    "BaselineTaskConfig",
    "BaselinePair",
    "BaselinePairDataset",
    "synthetic_pairs",
    "DSACTask",
    "DFMTask",
    "make_dsac_task",
    "make_dfm_task",
    "baseline_params",
]

#: Parameters of the ``"graph"`` task that the baseline tasks do not take (the refiner, the
#: depth for the graph, the model; ``outlier_ratio`` is named ``outlier_fraction`` here).
GRAPH_ONLY = ("refiner_ckpt", "depth_cache", "outlier_ratio", "model")


@dataclass(frozen=True)
class BaselineTaskConfig(MatchedPairsConfig):
    """Parameters of the ``"dsac"`` and ``"dfm"`` tasks (stored in checkpoints).

    The data fields are those of :class:`epidiff.train.tasks.matched_pairs.MatchedPairsConfig`,
    with ``min_corr`` in ``[8, max_corr]``.

    Attributes:
        model: :class:`DSACConfig` (task ``"dsac"``) or :class:`DFMConfig` (``"dfm"``) fields.
        outlier_fraction: share of correspondences whose ``x1`` is replaced by a random pixel.
    """

    label = "baseline task"
    min_corr_floor = 8

    outlier_fraction: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.min_corr > self.max_corr:
            raise ConfigError(
                f"baseline task min_corr: expected an integer in [8, max_corr={self.max_corr}], got {self.min_corr!r}"
            )
        if not isinstance(self.outlier_fraction, (int, float)) or not 0 <= self.outlier_fraction < 1:
            raise ConfigError(
                f"baseline task outlier_fraction: expected a number in [0, 1), got {self.outlier_fraction!r}"
            )


@dataclass
class BaselinePair:
    """One pair: ``x0, x1 (N, 2)`` float64 pixels (best first), ``K (3, 3)``, ground truth
    ``R (3, 3)``, ``t (3,)`` (``X_j = R X_i + t``), ``image_hw`` (H, W), ``name``."""

    x0: np.ndarray
    x1: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image_hw: tuple[int, int]
    name: str


def synthetic_pairs(n_pairs: int, n_points: int, seed: int) -> list[BaselinePair]:
    """Two-view scenes with exact projections (:func:`~epidiff.train.tasks.synthetic.two_view`,
    :class:`~epidiff.train.tasks.synthetic.BoxScene`): 640x480, f = 500 px, points 4-40 m ahead of
    camera i, ``|y| < 6`` m, camera j ~1 m forward with a few degrees of rotation (``R = exp(w)``,
    ``w ~ N(0, 0.05^2)``, ``t_sigma = 0.3``)."""
    return [
        BaselinePair(v.x0, v.x1, v.K, v.R, v.t, v.image_hw, v.name)
        for v in two_view_set(seed, n_pairs, n_points, BoxScene(y_half=6.0), rot_sigma=0.05, t_sigma=0.3)
    ]


class BaselinePairDataset(Dataset):
    """Fixed-size items for the estimator baselines (``M = max_corr``)::

        x0, x1 (M, 2) float64 pixels (zero padding), mask (M,) bool, is_outlier (M,) bool,
        K (3, 3) float64, E_gt (3, 3) unit Frobenius, R_gt (3, 3), t_gt (3,) unit.

    Args:
        pairs: the pairs (already capped to ``max_corr``).
        max_corr: M.
        sigma_px, outlier_fraction: corruption (see the module docstring).
        train: fresh corruption per access (torch global RNG) if True, else fixed per index.
        seed: seed of the fixed validation corruption.
    """

    def __init__(
        self, pairs: list[BaselinePair], max_corr: int, sigma_px: float, outlier_fraction: float, train: bool, seed: int
    ) -> None:
        self.pairs, self.M = pairs, int(max_corr)
        self.sigma, self.outl, self.train, self.seed = float(sigma_px), float(outlier_fraction), train, int(seed)
        self._E = []
        for p in pairs:
            E = essential_from_Rt(p.R, p.t)
            self._E.append(E / np.linalg.norm(E))

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        p = self.pairs[idx]
        x0, x1, out = corrupt(p.x0, p.x1, p.image_hw, self.sigma, self.outl, item_rng(self.train, self.seed, idx))
        n = min(len(x0), self.M)
        pad = np.zeros((self.M, 2))
        a, b = pad.copy(), pad.copy()
        a[:n], b[:n] = x0[:n], x1[:n]
        mask, is_out = np.zeros(self.M, bool), np.zeros(self.M, bool)
        mask[:n], is_out[:n] = True, out[:n]
        return {
            "x0": torch.from_numpy(a),
            "x1": torch.from_numpy(b),
            "mask": torch.from_numpy(mask),
            "is_outlier": torch.from_numpy(is_out),
            "K": torch.from_numpy(p.K.copy()),
            "E_gt": torch.from_numpy(self._E[idx].copy()),
            "R_gt": torch.from_numpy(p.R.copy()),
            "t_gt": torch.from_numpy(p.t / np.linalg.norm(p.t)),
        }


class _BaselineTask(MatchedPairsTask):
    """Shared data handling of the two baseline tasks (:class:`MatchedPairsTask`)."""

    name = "baseline"
    config_cls = BaselineTaskConfig
    usable = " and non-zero motion"

    def _records(self) -> list[BaselinePair]:
        c = self.cfg
        if c.data == "synthetic":
            return synthetic_pairs(c.synthetic_pairs, c.synthetic_points, c.data_seed)
        pairs, self._desc = build_matched_pairs(c, need_depth=False, label=self.name)
        out = []
        for r in pairs:
            R, t = r.Rt
            if np.linalg.norm(t) >= 1e-6:
                out.append(BaselinePair(r.x0, r.x1, r.K, R, t, r.image_hw, r.name))
        return out

    def _dataset(self, train: bool) -> BaselinePairDataset:
        c = self.cfg
        return BaselinePairDataset(
            self.split()[0 if train else 1], c.max_corr, c.sigma_px, c.outlier_fraction, train, c.data_seed
        )

    def loss(self, model: torch.nn.Module, batch: Any) -> dict[str, torch.Tensor]:
        """The model's per-pair losses; the forward pass runs as ``model(...)``."""
        out = model(batch["x0"], batch["x1"], batch["K"], batch["mask"])
        return self.unwrapped(model).loss(out, batch)

    def describe_data(self) -> dict:
        """Data source, matcher, corruption, pair names of both splits and a SHA-256 of the matches."""
        c = self.cfg
        return self._describe_split(f"{self.name} estimator pairs ({c.data})", outlier_fraction=c.outlier_fraction)


class DSACTask(_BaselineTask):
    """Task ``"dsac"``: :class:`epidiff.models.dsac.DSAC` on the expected pose loss."""

    name = "dsac"
    model_config_cls = DSACConfig
    model_cls = DSAC


class DFMTask(_BaselineTask):
    """Task ``"dfm"``: :class:`epidiff.models.dfm.DeepFundamentalMatrix`, every iteration supervised."""

    name = "dfm"
    model_config_cls = DFMConfig
    model_cls = DeepFundamentalMatrix


@register_task("dsac")
def make_dsac_task(params: dict[str, Any]) -> DSACTask:
    """Factory registered as ``"dsac"``."""
    return DSACTask(params)


@register_task("dfm")
def make_dfm_task(params: dict[str, Any]) -> DFMTask:
    """Factory registered as ``"dfm"``."""
    return DFMTask(params)


def baseline_params(graph_params: Mapping[str, Any], model: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A ``"dsac"`` or ``"dfm"`` task's parameters from the ``"graph"`` task's, so that the three
    Stage-3 models train on the same pairs (notebook 04): the data keys (the training noise
    ``sigma_px`` included), the raw matches (no refiner), the graph task's ``outlier_ratio`` as
    ``outlier_fraction``, and ``model``, the baseline's own configuration fields (None: its
    defaults)."""
    params = {k: v for k, v in graph_params.items() if k not in GRAPH_ONLY}
    params["outlier_fraction"] = graph_params["outlier_ratio"]
    return params if model is None else {**params, "model": dict(model)}
