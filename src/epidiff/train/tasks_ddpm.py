"""Training task ``"ddpm"``: the Stage 2 keypoint realignment (SPEC 3.3) on matched frame pairs.

Data: pairs ``(i, j)``, ``1 <= j - i <= max_baseline``, of the training sequences
(``epidiff.data.prep.training_sequences``), or ``data="synthetic"`` two-view scenes with
exact projections (no images; descriptors are zero). Correspondences come from a matcher of
``epidiff.matchers.MATCHERS`` (default SIFT), computed once per pair when the dataset is built
and kept in memory (top ``max_corr`` by score). Ground-truth ``F = K^-T [t]x R K^-1`` from the
poses (SPEC 1). Training adds isotropic Gaussian noise of ``sigma_px`` pixels to both matched
keypoints (the paper's noise model, SPEC 3.3), drawn from torch's global RNG (so the trainer's
seeding and resumption cover it); validation noise is fixed per pair (``data_seed``). The
pseudo ground truth (``DDPMConfig.target``) and the consensus features are computed on the
noisy keypoints; the patch descriptors are sampled once, at the matcher's positions.

Run: ``python -m epidiff.train ddpm --set data=render --set root=outputs/data --set train.ckpt_out=...``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from epidiff.config import from_dict, to_dict
from epidiff.errors import ConfigError, DatasetError
from epidiff.geometry.epipolar import essential_from_Rt, fundamental_from_essential, sampson_distance
from epidiff.geometry.se3 import point_transform, so3_exp
from epidiff.models.ddpm import DDPMConfig, KeypointDiffusion, offset_targets, pair_condition

from .trainer import TaskBase, register_task

__all__ = ["DDPMTaskConfig", "DDPMTask", "PairRecord", "DDPMPairDataset", "collate_pairs",
           "synthetic_records", "evaluate_refinement"]

DATA = ("synthetic", "render", "kitti", "tartanair")


@dataclass(frozen=True)
class DDPMTaskConfig:
    """Parameters of the ``"ddpm"`` task (stored in checkpoints).

    Attributes:
        model: :class:`epidiff.models.ddpm.DDPMConfig` fields.
        data: one of ``"synthetic"``, ``"render"``, ``"kitti"``, ``"tartanair"``.
        root: dataset root (``training_sequences``); unused for synthetic.
        env, difficulty, traj: TartanAir trajectory.
        matcher: matcher name; matcher_params: its configuration; matcher_ckpt: checkpoint of a
            learned matcher (passed as ``checkpoint``).
        max_baseline: B of the pair index; stride: anchor stride; max_pairs: cap on pairs (a
            seeded random subset), None = all.
        max_corr: correspondences kept per pair (top by score); min_corr: pairs with fewer are
            dropped.
        sigma_px: std of the isotropic Gaussian noise added to both keypoints (pixels).
        val_fraction: share of pairs held out (seeded permutation).
        data_seed: seed of the pair subset, the split, synthetic scenes and validation noise.
        synthetic_pairs, synthetic_points: size of the synthetic set.
    """

    model: dict = field(default_factory=dict)
    data: str = "render"
    root: str | None = None
    env: str = "neighborhood"
    difficulty: str = "Easy"
    traj: str = "P000"
    matcher: str = "SIFT"
    matcher_params: dict = field(default_factory=dict)
    matcher_ckpt: str | None = None
    max_baseline: int = 3
    stride: int = 1
    max_pairs: int | None = 400
    max_corr: int = 512
    min_corr: int = 16
    sigma_px: float = 1.0
    val_fraction: float = 0.1
    data_seed: int = 0
    synthetic_pairs: int = 64
    synthetic_points: int = 128

    def __post_init__(self) -> None:
        if self.data not in DATA:
            raise ConfigError(f"ddpm task data: expected one of {DATA}, got {self.data!r}")
        if self.data != "synthetic" and not self.root:
            raise ConfigError(f"ddpm task root: required for data={self.data!r}")
        if not 0 < self.val_fraction < 1:
            raise ConfigError(f"ddpm task val_fraction: expected in (0, 1), got {self.val_fraction!r}")
        if self.sigma_px < 0:
            raise ConfigError(f"ddpm task sigma_px: expected >= 0, got {self.sigma_px!r}")
        for f in ("max_baseline", "stride", "max_corr", "min_corr", "synthetic_pairs", "synthetic_points"):
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"ddpm task {f}: expected an integer >= 1, got {v!r}")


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


def gt_fundamental(T_i_j: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """``F = K1^-T [t]x R K0^-1`` with ``(R, t) = inv(T_i_j)`` (SPEC 1), ``(3, 3)`` float64."""
    R, t = point_transform(T_i_j)
    return fundamental_from_essential(essential_from_Rt(R, t), K0, K1)


def synthetic_records(n_pairs: int, n_points: int, seed: int, desc_dim: int) -> list[PairRecord]:
    """Two-view scenes with exact projections: 640x480, f = 500 px, points 4-40 m ahead, camera j
    moved ~1 m forward with a few degrees of rotation. ``desc`` is zero (no images)."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    out = []
    for k in range(n_pairs):
        R = so3_exp(rng.normal(scale=0.03, size=3))
        t = np.array([0.0, 0.0, -1.0]) + rng.normal(scale=0.2, size=3)
        pts = []
        while sum(len(p) for p in pts) < n_points:
            X = np.stack([rng.uniform(-15, 15, 512), rng.uniform(-4, 4, 512), rng.uniform(4, 40, 512)], 1)
            Xj = X @ R.T + t
            x0 = X[:, :2] / X[:, 2:] * 500 + [320, 240]
            x1 = Xj[:, :2] / Xj[:, 2:] * 500 + [320, 240]
            ok = (Xj[:, 2] > 1) & np.all((x0 > 0) & (x0 < [640, 480]) & (x1 > 0) & (x1 < [640, 480]), 1)
            pts.append(np.concatenate([x0[ok], x1[ok]], 1))
        p = np.concatenate(pts)[:n_points]
        F = fundamental_from_essential(essential_from_Rt(R, t), K, K)
        out.append(PairRecord(p[:, :2], p[:, 2:], np.ones(n_points), np.zeros((n_points, desc_dim), np.float32),
                              K, K, F, f"synthetic/{k}"))
    return out


class DDPMPairDataset(Dataset):
    """Items ``dict(cond (N, C) f32, k0 (N, 4) f32, x0, x1 (N, 2) f64 noisy pixels, F (3, 3) f64)``."""

    def __init__(self, records: list[PairRecord], mcfg: DDPMConfig, sigma_px: float, train: bool, seed: int) -> None:
        self.records, self.mcfg, self.sigma, self.train, self.seed = records, mcfg, float(sigma_px), train, seed

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        r, c = self.records[idx], self.mcfg
        s = int(torch.randint(0, 2**62, ()).item()) if self.train else int(
            np.random.SeedSequence([self.seed, idx]).generate_state(1, np.uint64)[0])
        rng = np.random.default_rng(s)
        x0 = r.x0 + self.sigma * rng.standard_normal(r.x0.shape)
        x1 = r.x1 + self.sigma * rng.standard_normal(r.x1.shape)
        cond = pair_condition(x0, x1, r.K0, r.K1, c)  # positions and geometry ...
        if c.desc_dim:
            cond[:, -c.desc_dim:] = r.desc  # ... descriptors sampled once at the matched positions
        k0 = offset_targets(x0, x1, r.F, c.target) / c.patch_size
        return {"cond": torch.from_numpy(cond), "k0": torch.from_numpy(k0.astype(np.float32)),
                "x0": torch.from_numpy(x0), "x1": torch.from_numpy(x1), "F": torch.from_numpy(r.F.copy())}


def collate_pairs(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Pad the per-pair tensors to the largest N; ``mask (B, N)`` is True for real entries."""
    n = max(int(it["k0"].shape[0]) for it in items)
    out: dict[str, torch.Tensor] = {}
    for key in ("cond", "k0", "x0", "x1"):
        out[key] = torch.stack([torch.nn.functional.pad(it[key], (0, 0, 0, n - it[key].shape[0])) for it in items])
    out["mask"] = torch.stack([torch.arange(n) < it["k0"].shape[0] for it in items])
    out["F"] = torch.stack([it["F"] for it in items])
    return out


class DDPMTask(TaskBase):
    """The ``"ddpm"`` task (see module docstring); datasets are built on first use."""

    name = "ddpm"

    def __init__(self, params: dict[str, Any] | None = None) -> None:
        self.cfg = from_dict(DDPMTaskConfig, params)
        self.mcfg = from_dict(DDPMConfig, self.cfg.model)
        self.params = to_dict(self.cfg)
        self._split: tuple[list[PairRecord], list[PairRecord]] | None = None
        self._desc: dict = {}

    def build_model(self) -> torch.nn.Module:
        """:class:`KeypointDiffusion` with the task's ``model`` configuration."""
        return KeypointDiffusion(self.mcfg)

    def _records(self) -> list[PairRecord]:
        c = self.cfg
        if c.data == "synthetic":
            return synthetic_records(c.synthetic_pairs, c.synthetic_points, c.data_seed, self.mcfg.desc_dim)
        from epidiff.data.pairs import build_pair_index
        from epidiff.data.prep import training_sequences
        from epidiff.matchers import make_matcher
        from epidiff.models.ddpm import patch_descriptors

        seqs = training_sequences(c.data, c.root, env=c.env, difficulty=c.difficulty, traj=c.traj)
        index = build_pair_index([len(s) for s in seqs], c.max_baseline, c.stride)
        if c.max_pairs is not None and len(index) > c.max_pairs:
            rows = np.sort(np.random.default_rng(c.data_seed).choice(len(index), c.max_pairs, replace=False))
            index = index[rows]
        kw = dict(c.matcher_params)
        if c.matcher_ckpt:
            kw["checkpoint"] = c.matcher_ckpt
        matcher = make_matcher(c.matcher, **kw)
        recs, p = [], self.mcfg.desc_patch
        self._desc = {"sequences": [{"name": s.name, "root": str(s.root), "frames": len(s)} for s in seqs]}
        for si, i, j in tqdm(index.tolist(), desc=f"ddpm: matching pairs ({c.matcher})", dynamic_ncols=True):
            s = seqs[si]
            img0, img1 = s.load_left(i), s.load_left(j)
            corr = matcher.match(img0, img1)
            if len(corr) < c.min_corr:
                continue
            top = np.argsort(-corr.scores, kind="stable")[: c.max_corr]
            x0, x1 = corr.x0[top], corr.x1[top]
            desc = (np.concatenate([patch_descriptors(img0, x0, p), patch_descriptors(img1, x1, p)], 1)
                    if self.mcfg.desc_dim else np.zeros((len(top), 0), np.float32))
            recs.append(PairRecord(x0, x1, corr.scores[top], desc, s.K, s.K, gt_fundamental(s.T_i_j(i, j), s.K, s.K),
                                   f"{s.name}/{i}-{j}"))
        return recs

    def split(self) -> tuple[list[PairRecord], list[PairRecord]]:
        """``(train, val)`` records (built once, seeded permutation)."""
        if self._split is None:
            recs = self._records()
            if len(recs) < 2:
                raise DatasetError(f"ddpm task: {len(recs)} usable pair(s) (>= {self.cfg.min_corr} matches), need >= 2")
            perm = np.random.default_rng(self.cfg.data_seed + 1).permutation(len(recs))
            n_val = max(1, int(round(self.cfg.val_fraction * len(recs))))
            self._split = ([recs[k] for k in sorted(perm[n_val:])], [recs[k] for k in sorted(perm[:n_val])])
        return self._split

    def train_dataset(self) -> Dataset:
        """Training pairs with fresh noise at every access."""
        return DDPMPairDataset(self.split()[0], self.mcfg, self.cfg.sigma_px, True, self.cfg.data_seed)

    def val_dataset(self) -> Dataset:
        """Held-out pairs with fixed noise."""
        return DDPMPairDataset(self.split()[1], self.mcfg, self.cfg.sigma_px, False, self.cfg.data_seed)

    def collate(self, items: list) -> Any:
        """:func:`collate_pairs`."""
        return collate_pairs(items)

    def loss(self, model: torch.nn.Module, batch: Any) -> dict[str, torch.Tensor]:
        """Per-pair losses of :meth:`KeypointDiffusion.loss` (forward run through ``model(...)``)."""
        inner = model.module if hasattr(model, "module") else model
        return inner.loss(batch, net=model)

    def describe_data(self) -> dict:
        """Data source, matcher, pair names of both splits and a SHA-256 of the matches."""
        tr, va = self.split()
        h = hashlib.sha256()
        for r in tr + va:
            h.update(np.ascontiguousarray(r.x0).tobytes())
            h.update(np.ascontiguousarray(r.x1).tobytes())
        c = self.cfg
        return {"kind": f"ddpm realignment pairs ({c.data})", "root": c.root, "matcher": c.matcher,
                "max_baseline": c.max_baseline, "sigma_px": c.sigma_px, **self._desc,
                "train_pairs": [r.name for r in tr], "val_pairs": [r.name for r in va], "sha256": h.hexdigest()}


@torch.no_grad()
def evaluate_refinement(model: KeypointDiffusion, dataset: DDPMPairDataset, sampler: str = "ddim",
                        steps: int | None = None, seed: int = 0) -> list[dict[str, float]]:
    """Mean ground-truth-F Sampson distance (px^2) per pair before and after refinement.

    Returns:
        One dict per pair: ``pair``, ``initial_sampson_px2``, ``refined_sampson_px2``.
    """
    rows = []
    dev = next(model.parameters()).device
    for k in range(len(dataset)):
        it = dataset[k]
        cond, mask = it["cond"][None].to(dev), torch.ones(1, it["cond"].shape[0], dtype=torch.bool, device=dev)
        g = torch.Generator().manual_seed(seed)
        k0 = model.sample(cond, mask, sampler=sampler, steps=steps, generator=g)[0].double().cpu() * model.cfg.patch_size
        d0 = sampson_distance(it["x0"], it["x1"], it["F"]).mean()
        d1 = sampson_distance(it["x0"] + k0[:, :2], it["x1"] + k0[:, 2:], it["F"]).mean()
        rows.append({"pair": dataset.records[k].name, "initial_sampson_px2": float(d0), "refined_sampson_px2": float(d1)})
    return rows


@register_task("ddpm")
def make_ddpm_task(params: dict[str, Any]) -> DDPMTask:
    """Factory registered as ``"ddpm"``."""
    return DDPMTask(params)
