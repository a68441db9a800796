"""Training task ``"graph"``: Stage 3, GraphDiffSVD (the paper's Sec. III) on lifted correspondences.

Data (``data``): the matched training pairs of :mod:`epidiff.train.tasks.matched_pairs`, with depth
(:func:`~epidiff.train.tasks.matched_pairs.depth_sequences`):

- ``"render"`` (default): the rendered KITTI-layout sequences 00-08 with their EXACT depth
  (``depth_0/``; a notebook-01 root holding ``kitti/`` is accepted);
- ``"tartanair"``: one TartanAir trajectory with the dataset's depth;
- ``"kitti"``: real KITTI odometry with cached StereoSGBM depth
  (:class:`epidiff.data.depth.DepthProvider`, ``depth_cache`` folder);
- ``"synthetic"``: two-view scenes drawn from a smooth random depth map (exact correspondences
  and depth, no images; :func:`synthetic_pair`).

Correspondences come from a matcher of ``epidiff.matchers.MATCHERS`` (default SIFT), computed
once per pair when the dataset is built (tqdm), capped to the top ``max_corr`` by score,
optionally realigned by the Stage 2 DDPM refiner (``refiner_ckpt``: Stage 3 then trains on the
outputs of Stage 2), lifted with the depth of frame i (``lift_keypoints``), and their two graph
masks (:func:`epidiff.models.graph_batch.sample_graph_masks`) built once and stored bit-packed
(:class:`PackedMask`, the strict upper triangle of the symmetric mask: ``N (N - 1) / 16`` bytes
instead of ``N^2``), densified per item. Batches are padded to
the largest set of the batch with a ``mask``. Optional corruption, per access (fresh in training
from torch's global RNG, fixed per pair in validation): isotropic Gaussian noise of
``sigma_px`` on both keypoints and a share ``outlier_ratio`` of correspondences whose ``x1`` is
replaced by a uniform random pixel. The lifted points and graphs are those of the uncorrupted
``x0`` (an outlier keeps its place in both graphs; the noise is pixel-level).

Run: ``python -m epidiff.train epidiff.train.tasks.graph_task:graph --set data=render --set root=outputs/data``.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from epidiff.data.ranges import check_disjoint
from epidiff.data.roots import open_root
from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import essential_from_Rt, fundamental_from_essential
from epidiff.models.graph_batch import pad_masks, sample_graph_masks
from epidiff.models.graph_svd import GraphDiffSVD, GraphSVDConfig, graph_svd_losses

from ..task_registry import register_task
from . import corruption
from .corruption import item_rng
from .matched_pairs import MatchedPairsConfig, build_matched_pairs, depth_sequences
from .pair_task import MatchedPairsTask, length_mask, pad_stack
from .synthetic import DepthMapScene, two_view, two_view_set

__all__ = [
    "GraphTaskConfig",
    "GraphTask",
    "GraphRecord",
    "PackedMask",
    "GraphPairDataset",
    "collate_graph",
    "synthetic_pair",
    "corrupt",
    "make_record",
    "make_graph_task",
    "tartanair_finetune_params",
]


@dataclass(frozen=True)
class GraphTaskConfig(MatchedPairsConfig):
    """Parameters of the ``"graph"`` task (stored in checkpoints).

    The data fields are those of :class:`epidiff.train.tasks.matched_pairs.MatchedPairsConfig`,
    with ``min_corr >= 8`` (defaults here: ``max_corr`` 256, ``synthetic_pairs`` 256).

    Attributes:
        model: :class:`epidiff.models.graph_svd.GraphSVDConfig` fields.
        seqs: KITTI / render sequence ids (``None``: those of 00-08 present).
        depth_cache: ``"kitti"``: SGBM depth cache folder (``None``: no cache).
        outlier_ratio: share of correspondences turned into outliers per access.
        synthetic_invalid_depth: share of synthetic points whose depth is marked unknown.
    """

    label = "graph task"
    min_corr_floor = 8

    seqs: list | None = None
    depth_cache: str | None = None
    max_corr: int = 256
    outlier_ratio: float = 0.0
    synthetic_pairs: int = 256
    synthetic_invalid_depth: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in ("outlier_ratio", "synthetic_invalid_depth"):
            if not 0 <= getattr(self, f) < 1:
                raise ConfigError(f"graph task {f}: expected in [0, 1), got {getattr(self, f)!r}")


#: The synthetic pairs: scene, motion and border of :func:`~epidiff.train.tasks.synthetic.two_view`.
_SYNTHETIC = dict(scene=DepthMapScene(), rot_sigma=0.03, t_sigma=0.2, border_px=1.0)


@functools.lru_cache(maxsize=8)
def _upper(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the strict upper triangle of an ``(n, n)`` matrix (read-only)."""
    iu = np.triu_indices(n, 1)
    for a in iu:
        a.setflags(write=False)
    return iu


@dataclass(frozen=True)
class PackedMask:
    """A symmetric ``(n, n)`` bool mask with a full diagonal (the graph masks of
    :func:`~epidiff.models.graph_batch.sample_graph_masks`), stored as the ``np.packbits`` of its
    strict upper triangle (row-major): ``ceil(n (n - 1) / 16)`` bytes."""

    n: int
    bits: np.ndarray

    @classmethod
    def pack(cls, mask: np.ndarray) -> "PackedMask":
        """Pack ``mask``; ConfigError unless it is square, symmetric, with every self loop."""
        m = np.asarray(mask, bool)
        n = m.shape[0] if m.ndim == 2 else -1
        if m.shape != (n, n) or not m.diagonal().all() or not np.array_equal(m, m.T):
            raise ConfigError(f"PackedMask: expected a symmetric (N, N) bool mask with self loops, got shape {m.shape}")
        return cls(n, np.packbits(m[_upper(n)]))

    def dense(self) -> np.ndarray:
        """The ``(n, n)`` bool mask."""
        n = self.n
        m = np.eye(n, dtype=bool)
        iu = _upper(n)
        up = np.unpackbits(self.bits, count=len(iu[0])).view(bool)
        m[iu] = up
        m[iu[1], iu[0]] = up
        return m

    @property
    def nbytes(self) -> int:
        """Bytes of the packed bits."""
        return int(self.bits.nbytes)


@dataclass
class GraphRecord:
    """One pair: ``x0, x1 (N, 2)`` px, ``scores (N,)``, ``P (N, 3)`` lifted (0 where invalid),
    ``valid (N,)``, ``K (3, 3)``, ``F, E (3, 3)`` ground truth, graph masks ``packed3d``,
    ``packed2d`` (:class:`PackedMask`; dense ``(N, N)`` as :attr:`mask3d` / :attr:`mask2d`),
    ``image_hw``, ``name``."""

    x0: np.ndarray
    x1: np.ndarray
    scores: np.ndarray
    P: np.ndarray
    valid: np.ndarray
    K: np.ndarray
    F: np.ndarray
    E: np.ndarray
    packed3d: PackedMask
    packed2d: PackedMask
    image_hw: tuple[int, int]
    name: str

    @property
    def mask3d(self) -> np.ndarray:
        """``(N, N)`` bool 3-D Steiner graph mask (densified on each access)."""
        return self.packed3d.dense()

    @property
    def mask2d(self) -> np.ndarray:
        """``(N, N)`` bool 2-D proximity graph mask (densified on each access)."""
        return self.packed2d.dense()


def make_record(
    x0: np.ndarray,
    x1: np.ndarray,
    scores: np.ndarray,
    P: np.ndarray,
    valid: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    image_hw: tuple[int, int],
    name: str,
    k3d: int,
    k2d: int,
) -> GraphRecord:
    """A :class:`GraphRecord` with ``E = [t]x R``, ``F = K^-T E K^-1`` and the graph masks (packed)."""
    valid = np.asarray(valid, bool) & np.isfinite(P).all(1)
    P = np.where(valid[:, None], P, 0.0)
    E = essential_from_Rt(R, t)
    m3, m2, _ = sample_graph_masks(x0, P, valid, k3d, k2d)
    return GraphRecord(
        np.asarray(x0, np.float64),
        np.asarray(x1, np.float64),
        np.asarray(scores, np.float64),
        P,
        valid,
        K,
        fundamental_from_essential(E, K),
        E,
        PackedMask.pack(m3),
        PackedMask.pack(m2),
        tuple(image_hw),
        name,
    )


def synthetic_pair(
    rng: np.random.Generator, n_points: int, image_hw: tuple[int, int] = (480, 640), f: float = 500.0
) -> dict[str, np.ndarray]:
    """Exact two-view correspondences from a smooth random depth map (KITTI-like forward motion):
    :func:`~epidiff.train.tasks.synthetic.two_view` of a
    :class:`~epidiff.train.tasks.synthetic.DepthMapScene`.

    Depth: a 4 x 6 grid of log-uniform depths in [5, 40] m, bicubically upsampled to the image.
    Camera j: ~1 m forward with ~2 deg rotation (``X_j = R X_i + t``). Keypoints ``x0`` uniform
    in image i, lifted with ``lift_keypoints``, projected into image j; kept when inside it
    (1 px from its far edges).

    Returns:
        dict ``x0, x1 (n, 2)`` px, ``P (n, 3)`` m, ``K``, ``R``, ``t``, ``depth (H, W)`` float32.
    """
    v = two_view(rng, n_points, **_SYNTHETIC, image_hw=image_hw, f=f)
    return {"x0": v.x0, "x1": v.x1, "P": v.P, "K": v.K, "R": v.R, "t": v.t, "depth": v.depth}


def corrupt(
    x0: np.ndarray,
    x1: np.ndarray,
    image_hw: tuple[int, int],
    sigma_px: float,
    outlier_ratio: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noise on both keypoints and ``round(ratio N)`` outliers (``x1`` uniform in ``[0, W-1) x [0, H-1)``);
    :func:`epidiff.train.tasks.corruption.corrupt` with ``border_px=1``.

    Returns:
        ``x0, x1`` corrupted and the ``(N,)`` bool outlier flags.
    """
    return corruption.corrupt(x0, x1, image_hw, sigma_px, outlier_ratio, rng, border_px=1.0)


class GraphPairDataset(Dataset):
    """Items: ``x0, x1 (N, 2)`` f64 px (corrupted), ``P (N, 3)``, ``valid``, ``scores``, ``K``,
    ``F``, ``E`` f64, ``mask3d, mask2d (N, N)`` bool (densified from the records' packed masks)."""

    def __init__(
        self, records: list[GraphRecord], sigma_px: float, outlier_ratio: float, train: bool, seed: int
    ) -> None:
        self.records, self.sigma, self.ratio, self.train, self.seed = records, sigma_px, outlier_ratio, train, seed

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        r = self.records[idx]
        x0, x1, _ = corrupt(r.x0, r.x1, r.image_hw, self.sigma, self.ratio, item_rng(self.train, self.seed, idx))
        t = torch.from_numpy
        return {
            "x0": t(x0),
            "x1": t(x1),
            "P": t(r.P),
            "valid": t(r.valid),
            "scores": t(r.scores),
            "K": t(r.K),
            "F": t(r.F),
            "E": t(r.E),
            "mask3d": t(r.mask3d),
            "mask2d": t(r.mask2d),
        }


def collate_graph(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Pad to the largest N of the batch; ``mask (B, N)`` True for real correspondences."""
    n = max(int(it["x0"].shape[0]) for it in items)
    out = {key: pad_stack(items, key, n) for key in ("x0", "x1", "P", "valid", "scores")}
    out["mask"] = length_mask(items, "x0", n)
    for key in ("mask3d", "mask2d"):
        out[key] = pad_masks([it[key] for it in items], n)
    for key in ("K", "F", "E"):
        out[key] = torch.stack([it[key] for it in items])
    return out


class GraphTask(MatchedPairsTask):
    """The ``"graph"`` task (module docstring; :class:`MatchedPairsTask`)."""

    name = "graph"
    config_cls = GraphTaskConfig
    model_config_cls = GraphSVDConfig
    model_cls = GraphDiffSVD

    def _records(self) -> list[GraphRecord]:
        c, m = self.cfg, self.mcfg
        if c.data == "synthetic":
            rng = np.random.default_rng(c.data_seed)
            recs = []  # the validity draws of a scene follow it in the one stream
            for v in two_view_set(rng, c.synthetic_pairs, c.synthetic_points, **_SYNTHETIC):
                valid = rng.random(len(v.x0)) >= c.synthetic_invalid_depth
                recs.append(
                    make_record(
                        v.x0,
                        v.x1,
                        np.ones(len(v.x0)),
                        v.P,
                        valid,
                        v.K,
                        v.R,
                        v.t,
                        v.image_hw,
                        v.name,
                        m.k_knn,
                        m.k_knn_2d,
                    )
                )
            self._desc = {"data": "synthetic", "pairs": len(recs)}
            return recs
        seqs = depth_sequences(c, c.seqs, c.depth_cache)
        pairs, desc = build_matched_pairs(c, need_depth=True, sequences=seqs)
        recs = [
            make_record(r.x0, r.x1, r.scores, r.P, r.valid, r.K, *r.Rt, r.image_hw, r.name, m.k_knn, m.k_knn_2d)
            for r in pairs
        ]
        self._desc = {"data": c.data, "matcher": c.matcher, "pairs": len(recs), **desc}
        return recs

    def _dataset(self, train: bool) -> GraphPairDataset:
        c = self.cfg
        return GraphPairDataset(self.split()[0 if train else 1], c.sigma_px, c.outlier_ratio, train, c.data_seed)

    def collate(self, items: list) -> Any:
        """:func:`collate_graph`."""
        return collate_graph(items)

    def loss(self, model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Per-sample ``F3`` terms (:func:`epidiff.models.graph_svd.graph_svd_losses`)."""
        b = batch
        out = model(
            b["x0"],
            b["x1"],
            b["K"],
            b["P"],
            b["valid"],
            b["mask"],
            b["mask3d"],
            b["mask2d"],
            scores=b["scores"],
            with_pose=False,
        )
        return graph_svd_losses(out, b["x0"], b["x1"], b["mask"], b["F"], b["E"], self.mcfg)

    def describe_data(self) -> dict:
        """Sequences / pairs used, and a hash of the training pair names."""
        names = "\n".join(r.name for r in self.split()[0])
        return dict(
            self._desc,
            train_pairs=len(self.split()[0]),
            val_pairs=len(self.split()[1]),
            train_names_sha1=hashlib.sha1(names.encode()).hexdigest(),
        )


@register_task("graph")
def make_graph_task(params: dict[str, Any]) -> GraphTask:
    """Factory of the ``"graph"`` task."""
    return GraphTask(params)


def tartanair_finetune_params(
    params: dict[str, Any], root: str, frames: str | None, test_frames: str | None
) -> dict[str, Any]:
    """The ``"graph"`` task's parameters ``params`` moved to frames ``frames`` of the TartanAir
    trajectory ``root`` (the paper's fine-tune before Table II; a range counting from the end,
    ``"-250:"``, is resolved against the trajectory's frames).

    Raises:
        ConfigError: ``frames`` share a frame with ``test_frames`` (those Table II evaluates),
            naming both parameters (``finetune_frames``, ``finetune_test_frames``).
        DatasetError: ``root`` holds no TartanAir trajectory.
    """
    n_frames = len(open_root(dict(layout="tartanair", root=root, depth="none")).sequences[0])
    check_disjoint(frames, test_frames, "finetune_frames", "finetune_test_frames", n_frames=n_frames)
    return dict(params, data="tartanair", root=root, frames=frames or None, seqs=None, depth_cache=None)
