"""Training tasks ``"dsac"`` and ``"dfm"``: the learned robust-estimator baselines (SPEC 3.8).

Data: frame pairs ``(i, j)``, ``1 <= j - i <= max_baseline``, of the training sequences
(``epidiff.data.prep.training_sequences``), matched by a matcher of
``epidiff.matchers.MATCHERS`` (``matcher``, default SIFT), or ``data="synthetic"`` two-view
scenes with exact projections (no images). Ground truth from the poses (SPEC 1):
``(R, t) = inv(T_i_j)``, ``E_gt = [t]x R`` scaled to unit Frobenius norm; pairs without motion
(``|t| < 1e-6``) or with fewer than ``min_corr`` matches are dropped. The matches of every pair
are computed once, when the task first builds its datasets (progress bar), kept top
``max_corr`` by score and padded to ``max_corr`` with a ``mask``.

Optional synthetic corruption (for robustness training and the tests): isotropic Gaussian noise
of ``sigma_px`` on both points, then a share ``outlier_fraction`` of the correspondences gets a
uniformly random ``x1`` inside the image (``is_outlier`` marks them). Training pairs draw fresh
corruption at every access from torch's global RNG (the trainer's seeding and resumption cover
it); validation corruption is fixed per pair by ``data_seed``.

Run: ``python -m epidiff.train --import epidiff.train.tasks_baselines dsac --set data=render --set root=outputs/data
--set train.ckpt_out=...`` (``dfm`` likewise).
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
from epidiff.geometry.epipolar import essential_from_Rt
from epidiff.geometry.se3 import point_transform, so3_exp
from epidiff.models.dfm import DeepFundamentalMatrix, DFMConfig
from epidiff.models.dsac import DSAC, DSACConfig

from .trainer import TaskBase, register_task

__all__ = ["BaselineTaskConfig", "BaselinePair", "BaselinePairDataset", "synthetic_pairs", "corrupt",
           "DSACTask", "DFMTask"]

DATA = ("synthetic", "render", "kitti", "tartanair")


@dataclass(frozen=True)
class BaselineTaskConfig:
    """Parameters of the ``"dsac"`` and ``"dfm"`` tasks (stored in checkpoints).

    Attributes:
        model: :class:`DSACConfig` (task ``"dsac"``) or :class:`DFMConfig` (``"dfm"``) fields.
        data: ``"synthetic"``, ``"render"``, ``"kitti"`` or ``"tartanair"``.
        root: dataset root (``training_sequences``); unused for synthetic.
        env, difficulty, traj: TartanAir trajectory.
        matcher: name of any ``MATCHERS`` entry; matcher_params: its configuration;
            matcher_ckpt: checkpoint of a learned matcher (passed as ``checkpoint``).
        max_baseline: B of the pair index; stride: anchor stride; max_pairs: cap on pairs (a
            seeded random subset), None = all.
        max_corr: correspondences per pair (top by score, then padded); min_corr: pairs with
            fewer are dropped (>= 8).
        sigma_px: std of the Gaussian noise added to both points (pixels), 0 = none.
        outlier_fraction: share of correspondences whose ``x1`` is replaced by a random pixel.
        val_fraction: share of pairs held out (seeded permutation).
        data_seed: seed of the pair subset, the split, synthetic scenes and validation corruption.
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
    sigma_px: float = 0.0
    outlier_fraction: float = 0.0
    val_fraction: float = 0.1
    data_seed: int = 0
    synthetic_pairs: int = 64
    synthetic_points: int = 128

    def __post_init__(self) -> None:
        if self.data not in DATA:
            raise ConfigError(f"baseline task data: expected one of {DATA}, got {self.data!r}")
        if self.data != "synthetic" and not self.root:
            raise ConfigError(f"baseline task root: required for data={self.data!r}")
        for f in ("max_baseline", "stride", "max_corr", "synthetic_pairs", "synthetic_points"):
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"baseline task {f}: expected an integer >= 1, got {v!r}")
        if not isinstance(self.min_corr, int) or not 8 <= self.min_corr <= self.max_corr:
            raise ConfigError(f"baseline task min_corr: expected an integer in [8, max_corr={self.max_corr}], "
                              f"got {self.min_corr!r}")
        if not 0 < self.val_fraction < 1:
            raise ConfigError(f"baseline task val_fraction: expected in (0, 1), got {self.val_fraction!r}")
        if not isinstance(self.sigma_px, (int, float)) or self.sigma_px < 0:
            raise ConfigError(f"baseline task sigma_px: expected a number >= 0, got {self.sigma_px!r}")
        if not isinstance(self.outlier_fraction, (int, float)) or not 0 <= self.outlier_fraction < 1:
            raise ConfigError(f"baseline task outlier_fraction: expected a number in [0, 1), got {self.outlier_fraction!r}")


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
    """Two-view scenes with exact projections: 640x480, f = 500 px, points 4-40 m ahead of camera
    i, camera j ~1 m forward with a few degrees of rotation (``R = exp(w)``, ``w ~ N(0, 0.05^2)``)."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    out = []
    for k in range(n_pairs):
        R = so3_exp(rng.normal(scale=0.05, size=3))
        t = np.array([0.0, 0.0, -1.0]) + rng.normal(scale=0.3, size=3)
        got, n = [], 0
        while n < n_points:
            X = np.stack([rng.uniform(-15, 15, 512), rng.uniform(-6, 6, 512), rng.uniform(4, 40, 512)], 1)
            Xj = X @ R.T + t
            x0 = X[:, :2] / X[:, 2:] * 500 + [320, 240]
            x1 = Xj[:, :2] / np.maximum(Xj[:, 2:], 1e-9) * 500 + [320, 240]
            ok = (Xj[:, 2] > 1) & np.all((x0 > 0) & (x0 < [640, 480]) & (x1 > 0) & (x1 < [640, 480]), 1)
            got.append(np.concatenate([x0[ok], x1[ok]], 1))
            n += int(ok.sum())
        p = np.concatenate(got)[:n_points]
        out.append(BaselinePair(p[:, :2].copy(), p[:, 2:].copy(), K, R, t, (480, 640), f"synthetic/{k}"))
    return out


def corrupt(x0: np.ndarray, x1: np.ndarray, image_hw: tuple[int, int], sigma_px: float, outlier_fraction: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gaussian noise ``sigma_px`` on both points, then ``round(outlier_fraction N)`` random rows get a
    uniformly random ``x1`` in ``[0, W) x [0, H)``. Returns ``(x0, x1, is_outlier (N,) bool)``."""
    n = len(x0)
    a = x0 + sigma_px * rng.standard_normal(x0.shape)
    b = x1 + sigma_px * rng.standard_normal(x1.shape)
    out = np.zeros(n, bool)
    k = int(round(outlier_fraction * n))
    if k:
        rows = rng.choice(n, k, replace=False)
        b[rows] = rng.uniform([0.0, 0.0], [image_hw[1], image_hw[0]], size=(k, 2))
        out[rows] = True
    return a, b, out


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

    def __init__(self, pairs: list[BaselinePair], max_corr: int, sigma_px: float, outlier_fraction: float,
                 train: bool, seed: int) -> None:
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
        s = int(torch.randint(0, 2**62, ()).item()) if self.train else int(
            np.random.SeedSequence([self.seed, idx]).generate_state(1, np.uint64)[0])
        x0, x1, out = corrupt(p.x0, p.x1, p.image_hw, self.sigma, self.outl, np.random.default_rng(s))
        n = min(len(x0), self.M)
        pad = np.zeros((self.M, 2))
        a, b = pad.copy(), pad.copy()
        a[:n], b[:n] = x0[:n], x1[:n]
        mask, is_out = np.zeros(self.M, bool), np.zeros(self.M, bool)
        mask[:n], is_out[:n] = True, out[:n]
        return {"x0": torch.from_numpy(a), "x1": torch.from_numpy(b), "mask": torch.from_numpy(mask),
                "is_outlier": torch.from_numpy(is_out), "K": torch.from_numpy(p.K.copy()),
                "E_gt": torch.from_numpy(self._E[idx].copy()), "R_gt": torch.from_numpy(p.R.copy()),
                "t_gt": torch.from_numpy(p.t / np.linalg.norm(p.t))}


class _BaselineTask(TaskBase):
    """Shared data handling of the two baseline tasks; datasets are built on first use, so that
    rebuilding the model from a checkpoint (``build_model``) never runs the matcher."""

    name = "baseline"

    def __init__(self, params: dict[str, Any] | None = None) -> None:
        self.cfg = from_dict(BaselineTaskConfig, params)
        self.mcfg = self._model_config(self.cfg.model)
        self.params = to_dict(self.cfg)
        self._split: tuple[list[BaselinePair], list[BaselinePair]] | None = None
        self._desc: dict = {}

    def _model_config(self, d: dict) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def _pairs(self) -> list[BaselinePair]:
        c = self.cfg
        if c.data == "synthetic":
            return synthetic_pairs(c.synthetic_pairs, c.synthetic_points, c.data_seed)
        from epidiff.data.pairs import build_pair_index
        from epidiff.data.prep import training_sequences
        from epidiff.matchers import make_matcher

        seqs = training_sequences(c.data, c.root, env=c.env, difficulty=c.difficulty, traj=c.traj)
        index = build_pair_index([len(s) for s in seqs], c.max_baseline, c.stride)
        if c.max_pairs is not None and len(index) > c.max_pairs:
            rows = np.sort(np.random.default_rng(c.data_seed).choice(len(index), c.max_pairs, replace=False))
            index = index[rows]
        kw = dict(c.matcher_params)
        if c.matcher_ckpt:
            kw["checkpoint"] = c.matcher_ckpt
        matcher = make_matcher(c.matcher, **kw)
        self._desc = {"sequences": [{"name": s.name, "root": str(s.root), "frames": len(s)} for s in seqs]}
        out = []
        for si, i, j in tqdm(index.tolist(), desc=f"{self.name}: matching pairs ({c.matcher})", dynamic_ncols=True):
            s = seqs[si]
            R, t = point_transform(s.T_i_j(i, j))
            if np.linalg.norm(t) < 1e-6:
                continue
            corr = matcher.match(s.load_left(i), s.load_left(j))
            if len(corr) < c.min_corr:
                continue
            top = np.argsort(-np.asarray(corr.scores), kind="stable")[: c.max_corr]
            out.append(BaselinePair(np.asarray(corr.x0, np.float64)[top], np.asarray(corr.x1, np.float64)[top],
                                    np.asarray(s.K, np.float64), R, t, tuple(s.image_size), f"{s.name}/{i}-{j}"))
        return out

    def split(self) -> tuple[list[BaselinePair], list[BaselinePair]]:
        """``(train, val)`` pairs (matched once, seeded permutation)."""
        if self._split is None:
            pairs = self._pairs()
            if len(pairs) < 2:
                raise DatasetError(f"{self.name} task: {len(pairs)} usable pair(s) (>= {self.cfg.min_corr} matches "
                                   "and non-zero motion), need >= 2")
            perm = np.random.default_rng(self.cfg.data_seed + 1).permutation(len(pairs))
            n_val = max(1, int(round(self.cfg.val_fraction * len(pairs))))
            self._split = ([pairs[k] for k in sorted(perm[n_val:])], [pairs[k] for k in sorted(perm[:n_val])])
        return self._split

    def _dataset(self, train: bool) -> BaselinePairDataset:
        c = self.cfg
        return BaselinePairDataset(self.split()[0 if train else 1], c.max_corr, c.sigma_px, c.outlier_fraction,
                                   train, c.data_seed)

    def train_dataset(self) -> Dataset:
        """Training pairs, fresh corruption at every access."""
        return self._dataset(True)

    def val_dataset(self) -> Dataset:
        """Held-out pairs, fixed corruption."""
        return self._dataset(False)

    def loss(self, model: torch.nn.Module, batch: Any) -> dict[str, torch.Tensor]:
        """The model's per-pair losses; the forward pass runs as ``model(...)``."""
        inner = model.module if hasattr(model, "module") else model
        out = model(batch["x0"], batch["x1"], batch["K"], batch["mask"])
        return inner.loss(out, batch)

    def describe_data(self) -> dict:
        """Data source, matcher, corruption, pair names of both splits and a SHA-256 of the matches."""
        tr, va = self.split()
        h = hashlib.sha256()
        for p in tr + va:
            h.update(np.ascontiguousarray(p.x0).tobytes())
            h.update(np.ascontiguousarray(p.x1).tobytes())
        c = self.cfg
        return {"kind": f"{self.name} estimator pairs ({c.data})", "root": c.root, "matcher": c.matcher,
                "max_baseline": c.max_baseline, "sigma_px": c.sigma_px, "outlier_fraction": c.outlier_fraction,
                **self._desc, "train_pairs": [p.name for p in tr], "val_pairs": [p.name for p in va],
                "sha256": h.hexdigest()}


class DSACTask(_BaselineTask):
    """Task ``"dsac"``: :class:`epidiff.models.dsac.DSAC` on the expected pose loss."""

    name = "dsac"

    def _model_config(self, d: dict) -> DSACConfig:
        return from_dict(DSACConfig, d)

    def build_model(self) -> torch.nn.Module:
        """:class:`DSAC` with the task's ``model`` configuration."""
        return DSAC(self.mcfg)


class DFMTask(_BaselineTask):
    """Task ``"dfm"``: :class:`epidiff.models.dfm.DeepFundamentalMatrix`, every iteration supervised."""

    name = "dfm"

    def _model_config(self, d: dict) -> DFMConfig:
        return from_dict(DFMConfig, d)

    def build_model(self) -> torch.nn.Module:
        """:class:`DeepFundamentalMatrix` with the task's ``model`` configuration."""
        return DeepFundamentalMatrix(self.mcfg)


@register_task("dsac")
def make_dsac_task(params: dict[str, Any]) -> DSACTask:
    """Factory registered as ``"dsac"``."""
    return DSACTask(params)


@register_task("dfm")
def make_dfm_task(params: dict[str, Any]) -> DFMTask:
    """Factory registered as ``"dfm"``."""
    return DFMTask(params)
