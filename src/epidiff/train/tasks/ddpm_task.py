"""Training task ``"ddpm"``: the Stage 2 keypoint realignment (the paper's Sec. III) on matched frame pairs.

Data: the matched training pairs of :mod:`epidiff.train.tasks.matched_pairs` (pairs ``(i, j)``,
``1 <= j - i <= max_baseline``, of the training sequences, matched once by ``matcher``, default
SIFT, top ``max_corr`` by score, kept in memory), or ``data="synthetic"`` two-view scenes with
exact projections (no images; descriptors are zero). Ground-truth ``F = K^-T [t]x R K^-1`` from
the poses (docs/CONVENTIONS.md). Training adds isotropic Gaussian noise of ``sigma_px`` pixels to both matched
keypoints (the paper's noise model, the paper's Sec. III), drawn from torch's global RNG (so the trainer's
seeding and resumption cover it); validation noise is fixed per pair (``data_seed``). The
pseudo ground truth (``DDPMConfig.target``) and the consensus features are computed on the
noisy keypoints; the patch descriptors are sampled once, at the matcher's positions.

The consensus features (an OpenCV USAC fit, about 2 ms a pair, the costliest part of an item)
depend on the noisy keypoints, so in training with ``sigma_px > 0`` they are refitted at every
access; where they are the same at every access (validation: noise fixed per pair; training
with ``sigma_px = 0``) the dataset computes them once, when it is built.

Run: ``python -m epidiff.train ddpm --set data=render --set root=outputs/data --set train.ckpt_out=...``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from epidiff.config import to_dict
from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import normalize_with_K, sampson_distance
from epidiff.models.ddpm import (
    POSITIONS,
    DDPMConfig,
    KeypointDiffusion,
    consensus_features,
    offset_targets,
    pair_condition,
)

from ..task_registry import register_task
from .corruption import add_noise, item_rng
from .matched_pairs import MatchedPairsConfig, build_matched_pairs
from .pair_task import MatchedPairsTask, length_mask, pad_stack
from .synthetic import BoxScene, two_view_set

__all__ = [
    "DDPMTaskConfig",
    "DDPMTask",
    "PairRecord",
    "DDPMPairDataset",
    "collate_pairs",
    "synthetic_records",
    "evaluate_refinement",
    "make_ddpm_task",
]


@dataclass(frozen=True)
class DDPMTaskConfig(MatchedPairsConfig):
    """Parameters of the ``"ddpm"`` task (stored in checkpoints).

    The data fields are those of :class:`epidiff.train.tasks.matched_pairs.MatchedPairsConfig`.

    Attributes:
        model: :class:`epidiff.models.ddpm.DDPMConfig` fields.
        sigma_px: std of the isotropic Gaussian noise added to both keypoints (pixels).
        pos_shift: training augmentation: one uniform shift in ``[-pos_shift, pos_shift]^2`` added to
            the normalised positions ``K^-1 x`` of both keypoints of every correspondence of a pair
            (validation and inference: none). The set's layout is kept, its place in the image is
            not, so the denoiser cannot learn a correction per image location: with absolute
            positions it learned the rendered scenes' typical epipolar geometry, which does not
            hold on real KITTI. Measured (default profile, mean GT-F Sampson of the Stage-1 matches
            of the real KITTI 06 excerpt, docs/DEVIATIONS.md): +35 % with 0, -12 % with 0.5, -16 % with 5
            (default: the normalised positions span about +-1, so the image location is all but
            gone). 0 = no augmentation (the paper describes none).
        val_draws: validation loss = mean over this many (timestep, noise) draws per pair, the
            same draws at every epoch (a fixed seed): with one fresh draw per pair the validation
            loss of a few dozen pairs is dominated by the draw, and the best-epoch selection
            picked noise (measured: best epoch 155 of 300, val 0.27 against 0.44 at the end).
    """

    label = "ddpm task"

    sigma_px: float = 1.0
    pos_shift: float = 5.0
    val_draws: int = 8

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.val_draws, bool) or not isinstance(self.val_draws, int) or self.val_draws < 1:
            raise ConfigError(f"{self.label} val_draws: expected an integer >= 1, got {self.val_draws!r}")
        if isinstance(self.pos_shift, bool) or not isinstance(self.pos_shift, (int, float)) or not self.pos_shift >= 0:
            raise ConfigError(f"{self.label} pos_shift: expected a number >= 0, got {self.pos_shift!r}")


@dataclass
class PairRecord:
    """One matched pair: ``x0, x1 (N, 2)`` pixels, ``scores (N,)``, ``desc (N, D)`` patch
    descriptors at the matched positions, ``K0, K1 (3, 3)``, ``F (3, 3)`` ground truth, ``name``."""

    x0: np.ndarray
    x1: np.ndarray
    scores: np.ndarray
    desc: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    F: np.ndarray
    name: str


def synthetic_records(n_pairs: int, n_points: int, seed: int, desc_dim: int) -> list[PairRecord]:
    """Two-view scenes with exact projections (:func:`~epidiff.train.tasks.synthetic.two_view`,
    :class:`~epidiff.train.tasks.synthetic.BoxScene`: 640x480, f = 500 px, points 4-40 m ahead,
    ``|y| < 4`` m, camera j ~1 m forward with a few degrees of rotation, ``rot_sigma = 0.03``,
    ``t_sigma = 0.2``). ``desc`` is zero."""
    return [
        PairRecord(v.x0, v.x1, np.ones(n_points), np.zeros((n_points, desc_dim), np.float32), v.K, v.K, v.F, v.name)
        for v in two_view_set(seed, n_pairs, n_points, BoxScene(y_half=4.0), rot_sigma=0.03, t_sigma=0.2)
    ]


#: Columns of the consensus features in :func:`pair_condition` (after the four positions).
_GEO = slice(4, 9)


class DDPMPairDataset(Dataset):
    """Items ``dict(cond (N, C) f32, k0 (N, 4) f32, x0, x1 (N, 2) f64 noisy pixels, F (3, 3) f64)``.

    The consensus features of an item that are the same at every access (validation, or
    ``sigma_px = 0``) are computed once, here (module docstring); items are identical either way.
    """

    def __init__(
        self,
        records: list[PairRecord],
        mcfg: DDPMConfig,
        sigma_px: float,
        train: bool,
        seed: int,
        pos_shift: float = 0.0,
    ) -> None:
        self.records, self.mcfg, self.sigma, self.train, self.seed = records, mcfg, float(sigma_px), train, seed
        self.pos_shift = float(pos_shift) if train else 0.0
        self._geo = self._fixed_consensus()

    def __len__(self) -> int:
        return len(self.records)

    def _noisy(self, r: PairRecord, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The keypoints with this access's noise (the first two draws of ``rng``)."""
        return add_noise(r.x0, r.x1, self.sigma, rng)

    def _fixed_consensus(self) -> list[np.ndarray] | None:
        """Per item the ``(N, 5)`` consensus features when no access changes them, else None."""
        c = self.mcfg
        if not c.geo_features or (self.train and self.sigma > 0):
            return None
        out = []
        for idx, r in enumerate(self.records):
            # validation: the noise of item idx is fixed; training without noise: x + 0 * n == x
            x0, x1 = self._noisy(r, item_rng(False, self.seed, idx)) if not self.train else (r.x0, r.x1)
            out.append(consensus_features(x0, x1, c, r.K0, r.K1))
        return out

    def _condition(self, r: PairRecord, x0: np.ndarray, x1: np.ndarray, idx: int) -> np.ndarray:
        """:func:`pair_condition` of the noisy keypoints (descriptor columns zero), with the
        consensus features computed at build time when there are."""
        c = self.mcfg
        if self._geo is None:
            return pair_condition(x0, x1, r.K0, r.K1, c)
        cond = np.zeros((len(x0), c.cond_dim), np.float32)
        cond[:, 0:2] = normalize_with_K(np.asarray(x0, np.float64), np.asarray(r.K0, np.float64))
        cond[:, 2:4] = normalize_with_K(np.asarray(x1, np.float64), np.asarray(r.K1, np.float64))
        cond[:, _GEO] = self._geo[idx]
        return cond

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        r, c = self.records[idx], self.mcfg
        rng = item_rng(self.train, self.seed, idx)
        x0, x1 = self._noisy(r, rng)
        cond = self._condition(r, x0, x1, idx)  # positions and geometry ...
        if c.desc_dim:
            cond[:, -c.desc_dim :] = r.desc  # ... descriptors sampled once at the matched positions
        if self.pos_shift > 0:  # one shift of K0^-1 x0 and K1^-1 x1 alike
            cond[:, POSITIONS] += np.tile(rng.uniform(-self.pos_shift, self.pos_shift, 2), 2).astype(np.float32)
        # clamped to the sampler's range: no refined keypoint moves more than clip_sample * patch_size
        k0 = np.clip(offset_targets(x0, x1, r.F, c.target) / c.patch_size, -c.clip_sample, c.clip_sample)
        return {
            "cond": torch.from_numpy(cond),
            "k0": torch.from_numpy(k0.astype(np.float32)),
            "x0": torch.from_numpy(x0),
            "x1": torch.from_numpy(x1),
            "F": torch.from_numpy(r.F.copy()),
        }


def collate_pairs(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Pad the per-pair tensors to the largest N; ``mask (B, N)`` is True for real entries."""
    n = max(int(it["k0"].shape[0]) for it in items)
    out = {key: pad_stack(items, key, n) for key in ("cond", "k0", "x0", "x1")}
    out["mask"] = length_mask(items, "k0", n)
    out["F"] = torch.stack([it["F"] for it in items])
    return out


class DDPMTask(MatchedPairsTask):
    """The ``"ddpm"`` task (see module docstring; :class:`MatchedPairsTask`)."""

    name = "ddpm"
    config_cls = DDPMTaskConfig
    model_config_cls = DDPMConfig
    model_cls = KeypointDiffusion

    def __init__(self, params: dict[str, Any] | None = None) -> None:
        super().__init__(params)
        # every model field stored explicitly, so that a checkpoint keeps its meaning when a
        # default changes
        self.params = {**to_dict(self.cfg), "model": to_dict(self.mcfg)}

    def _records(self) -> list[PairRecord]:
        c, m = self.cfg, self.mcfg
        if c.data == "synthetic":
            return synthetic_records(c.synthetic_pairs, c.synthetic_points, c.data_seed, m.desc_dim)
        from epidiff.models.ddpm import patch_descriptors

        def desc_fn(img0: np.ndarray, img1: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
            p = m.desc_patch
            return np.concatenate([patch_descriptors(img0, x0, p), patch_descriptors(img1, x1, p)], 1)

        pairs, self._desc = build_matched_pairs(c, need_depth=False, desc_fn=desc_fn if m.desc_dim else None)
        return [
            PairRecord(
                r.x0,
                r.x1,
                r.scores,
                r.desc if r.desc is not None else np.zeros((len(r.x0), 0), np.float32),
                r.K,
                r.K,
                r.F_gt,
                r.name,
            )
            for r in pairs
        ]

    def _dataset(self, train: bool) -> DDPMPairDataset:
        c = self.cfg
        return DDPMPairDataset(
            self.split()[0 if train else 1], self.mcfg, c.sigma_px, train, c.data_seed, float(c.pos_shift)
        )

    def collate(self, items: list) -> Any:
        """:func:`collate_pairs`."""
        return collate_pairs(items)

    def loss(self, model: torch.nn.Module, batch: Any) -> dict[str, torch.Tensor]:
        """Per-pair losses of :meth:`KeypointDiffusion.loss` (forward run through ``model(...)``);
        in eval mode the mean over ``val_draws`` fixed (timestep, noise) draws."""
        inner = self.unwrapped(model)
        if model.training:
            return inner.loss(batch, net=model)
        g = torch.Generator().manual_seed(self.cfg.data_seed + 7919)
        outs = [inner.loss(batch, net=model, generator=g) for _ in range(self.cfg.val_draws)]
        return {k: torch.stack([o[k] for o in outs]).mean(0) for k in outs[0]}

    def describe_data(self) -> dict:
        """Data source, matcher, pair names of both splits and a SHA-256 of the matches."""
        return self._describe_split(f"ddpm realignment pairs ({self.cfg.data})")


@torch.no_grad()
def evaluate_refinement(
    model: KeypointDiffusion,
    dataset: DDPMPairDataset,
    sampler: str = "ddim",
    steps: int | None = None,
    seed: int = 0,
    n_samples: int | None = None,
) -> list[dict[str, float]]:
    """Mean ground-truth-F Sampson distance (px^2) per pair before and after refinement (offset =
    mean of ``n_samples`` draws, default ``refine_samples``, as the refiner does).

    Returns:
        One dict per pair: ``pair``, ``initial_sampson_px2``, ``refined_sampson_px2``.
    """
    rows = []
    dev = next(model.parameters()).device
    for k in range(len(dataset)):
        it = dataset[k]
        cond, mask = it["cond"][None].to(dev), torch.ones(1, it["cond"].shape[0], dtype=torch.bool, device=dev)
        g = torch.Generator().manual_seed(seed)
        k0 = (
            model.sample_mean(cond, mask, n_samples, sampler=sampler, steps=steps, generator=g)[0].double().cpu()
            * model.cfg.patch_size
        )
        d0 = sampson_distance(it["x0"], it["x1"], it["F"]).mean()
        d1 = sampson_distance(it["x0"] + k0[:, :2], it["x1"] + k0[:, 2:], it["F"]).mean()
        rows.append(
            {"pair": dataset.records[k].name, "initial_sampson_px2": float(d0), "refined_sampson_px2": float(d1)}
        )
    return rows


@register_task("ddpm")
def make_ddpm_task(params: dict[str, Any]) -> DDPMTask:
    """Factory registered as ``"ddpm"``."""
    return DDPMTask(params)
