"""Stage 1 training task ``"matcher"``: the Sparse Epi Matcher on frame pairs (the paper's Sec. III).

Model :class:`epidiff.models.matcher.SparseEpiMatcher`, loss
:class:`epidiff.models.matcher_loss.SparseEpiMatcherLoss` (``F_1 = L_samp`` with the spatial
mask; optional depth-supervised terms), data :class:`epidiff.train.pair_data.PairDataset` over
any mix of KITTI-layout, rendered and TartanAir roots, pairs over temporal baselines
``1..max_baseline``, validation on held-out whole sequences (:func:`split_pairs`).

Depth and the spatial mask: samples with depth use the loss's configured mask (``"auto"``: the
depth-based radius mask); in a batch that mixes samples with and without depth, the samples
without depth take the loss evaluated without depth (``"auto"`` then means the Sampson mask), so
no sample is silently zeroed by a NaN depth map. ``mask_mode="radius"`` and
``supervised_weight > 0`` need depth for every training sequence (checked when the data are
built).

BatchNorm statistics ("precise BN", Wu & Johnson 2021): the trunk's running BatchNorm
statistics lag the fast-changing weights of a short run, so the eval-mode network (validation,
checkpoints, the matcher wrapper) can be far worse than the train-mode one. With
``precise_bn_pairs > 0`` the task recomputes them, as plain averages, over a fixed,
evenly spaced set of training pairs (train-mode forward passes without gradients) at the first
eval-mode :meth:`MatcherTask.loss` call after training steps, i.e. before each epoch's
validation; the recomputed statistics are what the checkpoint stores. A frozen trunk (a module with ``frozen_trunk = True``, the XFeat trunk) keeps its statistics. Only the BatchNorm
buffers change (the weights' trajectory, hence resumption, is unaffected: training uses batch
statistics).

Command line::

    python -m epidiff.train matcher --params p.yaml   # p.yaml: train: {...}, task: {roots: [...], ...}
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch.utils.data import Dataset

from epidiff.config import from_dict
from epidiff.data.pairs import build_pair_index
from epidiff.data.roots import RootSpec, open_roots
from epidiff.errors import ConfigError, DatasetError
from epidiff.paths import resolve

from ..pair_data import PairDataset, split_pairs, subsample_pairs
from ..task_registry import TaskBase, register_task

__all__ = ["MatcherTaskConfig", "MatcherTask", "make_matcher_task"]

_LOSS_KEYS = ("K0", "K1", "T_0_1")


def _opt_int(name: str, v: Any, minimum: int) -> None:
    if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < minimum):
        raise ConfigError(f"MatcherTaskConfig.{name}: expected None or an integer >= {minimum}, got {v!r}")


@dataclass(frozen=True)
class MatcherTaskConfig:
    """Parameters of the ``"matcher"`` task (stored in checkpoints; unknown keys raise).

    Attributes:
        roots: training roots, each a mapping of :class:`epidiff.data.roots.RootSpec`
            fields, e.g. ``{"layout": "kitti", "root": "data/rendered/kitti", "seqs": ["00"]}``.
        image_hw: network resolution ``(H, W)``; also the model's ``image_hw``.
        max_baseline: B, pairs ``(i, j)`` with ``1 <= j - i <= B`` frames.
        stride: anchor-frame stride of the pair index.
        val_fraction: share of whole sequences held out for validation (:func:`split_pairs`).
        split_seed: seed of that choice and of the pair subsampling.
        max_pairs: at most this many training pairs (seeded draw); ``None``: all.
        max_val_pairs: at most this many validation pairs; ``None``: all.
        model: :class:`SparseEpiMatcherConfig` fields (``image_hw`` and ``resnet_weights`` are
            set from this config).
        loss: :class:`SparseEpiMatcherLossConfig` fields.
        resnet_weights: torchvision ``resnet34`` state-dict file for the trunk (relative paths
            under the repository root); ``None`` or ``""``: random initialisation. The file is
            read again whenever the model is rebuilt from a checkpoint.
        channels: 1 (grey input) or 3 (RGB).
        precise_bn_pairs: training pairs whose BatchNorm statistics replace the running ones
            before each validation (module docstring); 0 keeps the running averages.
        precise_bn_batch: pairs per forward pass of that recomputation.
    """

    roots: Sequence[Mapping[str, Any]] = ()
    image_hw: tuple[int, int] = (480, 640)
    max_baseline: int = 3
    stride: int = 1
    val_fraction: float = 0.2
    split_seed: int = 0
    max_pairs: int | None = None
    max_val_pairs: int | None = None
    model: Mapping[str, Any] = field(default_factory=dict)
    loss: Mapping[str, Any] = field(default_factory=dict)
    resnet_weights: str | None = None
    channels: int = 1
    precise_bn_pairs: int = 16
    precise_bn_batch: int = 2

    def __post_init__(self) -> None:
        if isinstance(self.roots, (str, Mapping)) or not isinstance(self.roots, Sequence):
            raise ConfigError(f"MatcherTaskConfig.roots: expected a list of root mappings, got {self.roots!r}")
        roots = []
        for k, r in enumerate(self.roots):
            if isinstance(r, RootSpec):
                r = dataclasses.asdict(r)
            if not isinstance(r, Mapping):
                raise ConfigError(f"MatcherTaskConfig.roots[{k}]: expected a mapping of RootSpec fields, got {r!r}")
            from_dict(RootSpec, r)  # validates now, with a readable message
            roots.append(dict(r))
        object.__setattr__(self, "roots", tuple(roots))
        try:
            hw = tuple(int(v) for v in self.image_hw)
        except (TypeError, ValueError):
            raise ConfigError(f"MatcherTaskConfig.image_hw: expected (H, W) ints, got {self.image_hw!r}") from None
        if len(hw) != 2:
            raise ConfigError(f"MatcherTaskConfig.image_hw: expected (H, W) ints, got {self.image_hw!r}")
        object.__setattr__(self, "image_hw", hw)
        _opt_int("max_baseline", self.max_baseline, 1)
        _opt_int("stride", self.stride, 1)
        _opt_int("split_seed", self.split_seed, 0)
        _opt_int("max_pairs", self.max_pairs, 1)
        _opt_int("max_val_pairs", self.max_val_pairs, 1)
        _opt_int("precise_bn_pairs", self.precise_bn_pairs, 0)
        _opt_int("precise_bn_batch", self.precise_bn_batch, 1)
        if None in (self.max_baseline, self.stride, self.split_seed, self.precise_bn_pairs, self.precise_bn_batch):
            raise ConfigError("MatcherTaskConfig: max_baseline, stride, split_seed and precise_bn_* must be integers")
        vf = self.val_fraction
        if isinstance(vf, bool) or not isinstance(vf, (int, float)) or not 0 < vf < 1:
            raise ConfigError(f"MatcherTaskConfig.val_fraction: expected a number in (0, 1), got {vf!r}")
        for name in ("model", "loss"):
            if not isinstance(getattr(self, name), Mapping):
                raise ConfigError(f"MatcherTaskConfig.{name}: expected a mapping, got {getattr(self, name)!r}")
        mhw = self.model.get("image_hw")
        if mhw is not None and tuple(int(v) for v in mhw) != hw:
            raise ConfigError(
                f"MatcherTaskConfig.model.image_hw {tuple(mhw)} differs from image_hw {hw}; set image_hw only"
            )
        if "resnet_weights" in self.model:
            raise ConfigError("MatcherTaskConfig.model.resnet_weights: use the task's resnet_weights parameter")
        if self.resnet_weights == "":
            object.__setattr__(self, "resnet_weights", None)
        if self.channels not in (1, 3):
            raise ConfigError(f"MatcherTaskConfig.channels: expected 1 or 3, got {self.channels!r}")

    def to_params(self) -> dict[str, Any]:
        """JSON-normalised plain dict (what checkpoints store and ``resume`` compares)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


class MatcherTask(TaskBase):
    """The ``"matcher"`` :class:`~epidiff.train.task_registry.Task` (module docstring).

    Args:
        params: :class:`MatcherTaskConfig` fields.
    """

    name = "matcher"

    def __init__(self, params: Mapping[str, Any] | None = None) -> None:
        from epidiff.models.matcher import SparseEpiMatcherConfig
        from epidiff.models.matcher_loss import SparseEpiMatcherLoss

        self.cfg = from_dict(MatcherTaskConfig, params)
        self.params = self.cfg.to_params()
        weights = None if self.cfg.resnet_weights is None else str(resolve(self.cfg.resnet_weights))
        self.model_cfg = from_dict(
            SparseEpiMatcherConfig, {**dict(self.cfg.model), "image_hw": self.cfg.image_hw, "resnet_weights": weights}
        )
        self.loss_fn = SparseEpiMatcherLoss(dict(self.cfg.loss), self.model_cfg)
        self._data: tuple[PairDataset, PairDataset] | None = None
        self._bn_stale = False  # set by training-mode loss calls, cleared by recalibrate_bn
        self._desc: dict | None = None

    # ------------------------------------------------------------------------------ model
    def build_model(self) -> torch.nn.Module:
        """A :class:`SparseEpiMatcher` of ``model`` + ``image_hw`` (trunk from ``resnet_weights``).

        Raises:
            ConfigError: a configuration too large for the memory, naming its field
                (:func:`epidiff.models.registry.build_network`).
        """
        from epidiff.models.matcher import SparseEpiMatcher
        from epidiff.models.registry import build_network

        return build_network(SparseEpiMatcher, self.model_cfg)

    # ------------------------------------------------------------------------------- data
    def _build_data(self) -> tuple[PairDataset, PairDataset]:
        if self._data is not None:
            return self._data
        c = self.cfg
        if not c.roots:
            raise ConfigError("MatcherTaskConfig.roots: no training root given")
        seqs, depth = open_roots(c.roots)
        lc = self.loss_fn.cfg
        if lc.mask_mode == "radius" or lc.supervised_weight > 0:
            missing = [s.name for s, d in zip(seqs, depth) if d is None]
            if missing:
                raise DatasetError(
                    f"matcher loss mask_mode={lc.mask_mode!r}, supervised_weight={lc.supervised_weight} "
                    f"needs depth, and {missing} have none (RootSpec.depth 'sgbm' or a depth-free loss)"
                )
        index = build_pair_index([len(s) for s in seqs], c.max_baseline, c.stride)
        train_idx, val_idx = split_pairs(index, c.val_fraction, c.split_seed)
        train_idx = subsample_pairs(train_idx, c.max_pairs, c.split_seed)
        val_idx = subsample_pairs(val_idx, c.max_val_pairs, c.split_seed + 1)
        self._data = (
            PairDataset(seqs, train_idx, c.image_hw, depth, c.channels),
            PairDataset(seqs, val_idx, c.image_hw, depth, c.channels),
        )
        return self._data

    def train_dataset(self) -> Dataset:
        """Training pairs (:class:`PairDataset`)."""
        return self._build_data()[0]

    def val_dataset(self) -> Dataset:
        """Validation pairs from held-out sequences (:class:`PairDataset`)."""
        return self._build_data()[1]

    # ------------------------------------------------------------------------------- loss
    def loss(self, model: torch.nn.Module, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Per-sample Stage-1 losses of a collated :class:`PairDataset` batch.

        Runs ``model({"image0", "image1"})`` once, then the matcher loss with ``depth0`` for the
        samples that have depth and without it for the others (module docstring).

        Returns:
            The loss's dict of ``(B,)`` tensors (``total``, ``sampson_coarse``, ``sampson_fine``,
            ``supervised_nll``, ``supervised_fine``, ``mask_fraction``, ``median_sampson_coarse``).
        """
        for key in ("image0", "image1", "has_depth", "depth0", *_LOSS_KEYS):
            if key not in batch:
                raise KeyError(f"matcher task: batch has no {key!r} (keys: {sorted(batch)})")
        if model.training:
            self._bn_stale = True
        elif self._bn_stale and self.cfg.precise_bn_pairs > 0:
            self.recalibrate_bn(model)
        out = model({"image0": batch["image0"], "image1": batch["image1"]})
        geo = {k: batch[k] for k in _LOSS_KEYS}
        has = batch["has_depth"].bool()
        if bool(has.all()):
            return self.loss_fn(out, {**geo, "depth0": batch["depth0"]})
        plain = self.loss_fn(out, geo)
        if not bool(has.any()):
            return plain
        with_depth = self.loss_fn(out, {**geo, "depth0": batch["depth0"]})
        return {k: torch.where(has, with_depth[k], plain[k]) for k in plain}

    @torch.no_grad()
    def recalibrate_bn(self, model: torch.nn.Module) -> int:
        """Replace the running statistics of every BatchNorm layer of ``model`` by their plain
        average over ``precise_bn_pairs`` evenly spaced training pairs (train-mode forward passes,
        no gradients, on the model's device); the model is returned to ``eval()`` mode.

        Returns:
            The number of pairs used (0 when ``precise_bn_pairs`` is 0 or the model has no BatchNorm).
        """
        frozen = {id(m) for f in model.modules() if getattr(f, "frozen_trunk", False) for m in f.modules()}
        bns = [
            m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and id(m) not in frozen
        ]
        ds = self._build_data()[0]
        n = min(self.cfg.precise_bn_pairs, len(ds))
        self._bn_stale = False
        if not bns or n == 0:
            return 0
        idx = [int(round(k * (len(ds) - 1) / max(n - 1, 1))) for k in range(n)]
        dev = next(model.parameters()).device
        moms = [m.momentum for m in bns]
        for m in bns:
            m.reset_running_stats()
            m.momentum = None  # cumulative moving average = plain mean over the batches
        model.train()
        try:
            for k in range(0, n, self.cfg.precise_bn_batch):
                b = self.collate([ds[i] for i in idx[k : k + self.cfg.precise_bn_batch]])
                model({"image0": b["image0"].to(dev), "image1": b["image1"].to(dev)})
        finally:
            for m, mom in zip(bns, moms):
                m.momentum = mom
            model.eval()
        return n

    def describe_data(self) -> dict:
        """Roots, split and the :meth:`PairDataset.describe` of both splits."""
        if self._desc is None:  # the data never change: describe (hash) them once
            tr, va = self._build_data()
            c = self.cfg
            self._desc = {
                "kind": "frame pairs for the Sparse Epi Matcher",
                "roots": [dict(r) for r in self.params["roots"]],
                "max_baseline": c.max_baseline,
                "stride": c.stride,
                "val_fraction": c.val_fraction,
                "split_seed": c.split_seed,
                "train": tr.describe(),
                "val": va.describe(),
            }
        return json.loads(json.dumps(self._desc))


@register_task("matcher")
def make_matcher_task(params: dict[str, Any]) -> MatcherTask:
    """Factory registered as ``"matcher"``."""
    return MatcherTask(params)
