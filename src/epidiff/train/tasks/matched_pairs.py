"""Matched training pairs shared by the ``"ddpm"``, ``"graph"``, ``"dsac"`` and ``"dfm"`` tasks: their data configuration and the records built from the sequences.

Data: frame pairs ``(i, j)``, ``1 <= j - i <= max_baseline`` (anchor stride ``stride``), of the
training sequences (:func:`data_spec`, opened by :func:`epidiff.data.roots.open_root`; with
depth: :func:`depth_sequences`), optionally a seeded random subset of ``max_pairs`` of them. Every pair
is matched ONCE, when a task first builds its datasets, by the configured matcher
(:mod:`epidiff.train.tasks.pair_matching`, which also runs the optional DDPM refiner,
``refiner_ckpt``, before the matches are cached); pairs with fewer than ``min_corr`` matches are
dropped, the others keep their top ``max_corr`` correspondences by score (stable order).
Descriptors and lifted points are taken at the (refined) kept positions. The match cache
(``match_cache``, a folder) is :mod:`epidiff.train.tasks.match_cache`.

Ground truth from the poses (docs/CONVENTIONS.md): ``T_i_j`` maps points of camera j to camera i,
``(R, t) = inv(T_i_j)`` (``X_j = R X_i + t``), ``F = K^-T [t]x R K^-1``.

Also here: the seeded train/val split (:func:`split_records`). The per-access RNG and the noise /
outlier corruption of the datasets are :mod:`epidiff.train.tasks.corruption`, the synthetic
scenes :mod:`epidiff.train.tasks.synthetic` (both re-exported here).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from typing import Any, Callable, ClassVar, Sequence, TypeVar

import numpy as np

from epidiff.checks import require_ints
from epidiff.config import from_dict
from epidiff.data.ranges import parse_frame_range
from epidiff.data.roots import RootSpec, open_root
from epidiff.devices import check_device_name
from epidiff.errors import ConfigError, DatasetError
from epidiff.geometry.epipolar import fundamental_from_motion
from epidiff.geometry.se3 import point_transform
from epidiff.geometry.stereo import lift_keypoints

from .corruption import corrupt, item_rng
from .match_cache import cached, match_cache_key, refined_cache_key
from .pair_matching import frame_loader, match_pairs, refine_pairs
from .synthetic import synthetic_two_view

__all__ = [
    "DATA",
    "MatchedPairsConfig",
    "MatchedPair",
    "build_matched_pairs",
    "data_spec",
    "depth_sequences",
    "split_records",
    "item_rng",
    "corrupt",
    "synthetic_two_view",
    "matches_sha256",
    "match_cache_key",
    "refined_cache_key",
    "check_eval_held_out",
]

DATA = ("synthetic", "render", "kitti", "tartanair")

R_ = TypeVar("R_")
#: ``desc_fn(img0, img1, x0, x1) -> (N, D)`` descriptors of the kept correspondences.
DescFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class MatchedPairsConfig:
    """Fields shared by the matched-pair tasks (each task config derives from this one): the data
    fields and ``model``.

    Attributes:
        data: ``"synthetic"``, ``"render"``, ``"kitti"`` or ``"tartanair"``.
        root: dataset root; unused for synthetic.
        env, difficulty, traj: TartanAir trajectory (all ``None``: ``root`` is the trajectory).
        matcher: name of any ``MATCHERS`` entry; matcher_params: its configuration;
            matcher_ckpt: checkpoint of a learned matcher (passed as ``checkpoint``).
        refiner_ckpt: ``"ddpm"`` checkpoint; when set the matches are realigned by the DDPM
            refiner before caching (:mod:`~epidiff.train.tasks.pair_matching`); None = raw matches.
        match_cache: folder of the match cache (:mod:`~epidiff.train.tasks.match_cache`); None =
            no cache.
        device: torch device string ("cpu", "cuda", "cuda:1") the matcher (when it has a
            ``device`` parameter not set in ``matcher_params``) and the DDPM refiner run on;
            not part of the cache keys.
        match_batch: frames described per call of a batched matcher
            (:mod:`~epidiff.train.tasks.pair_matching`); not part of the cache keys.
        frames: frame range ``"start:stop"`` / ``[start, stop]`` of every training sequence
            (:mod:`epidiff.data.ranges`; None = all), e.g. the frames of a trajectory that are
            not its test frames.
        max_baseline: B of the pair index; stride: anchor stride; max_pairs: cap on pairs (a
            seeded random subset), None = all.
        max_corr: correspondences kept per pair (top by score); min_corr: pairs with fewer are
            dropped.
        sigma_px: std of the isotropic Gaussian keypoint noise (pixels) of the task's datasets.
        val_fraction: share of pairs held out (seeded permutation).
        data_seed: seed of the pair subset, the split, synthetic scenes and validation corruption.
        synthetic_pairs, synthetic_points: size of the synthetic set.
        model: fields of the task's model configuration
            (:attr:`~epidiff.train.tasks.pair_task.MatchedPairsTask.model_config_cls`).
    """

    #: Prefix of the error messages (``"<label> <field>: expected ..."``).
    label: ClassVar[str] = "matched-pairs task"
    #: Smallest accepted ``min_corr``.
    min_corr_floor: ClassVar[int] = 1

    data: str = "render"
    root: str | None = None
    env: str | None = "neighborhood"
    difficulty: str | None = "Easy"
    traj: str | None = "P000"
    matcher: str = "SIFT"
    matcher_params: dict = field(default_factory=dict)
    matcher_ckpt: str | None = None
    refiner_ckpt: str | None = None
    match_cache: str | None = None
    device: str = "cpu"
    match_batch: int = 8
    frames: Any = None
    max_baseline: int = 3
    stride: int = 1
    max_pairs: int | None = 400
    max_corr: int = 512
    min_corr: int = 16
    sigma_px: float = 0.0
    val_fraction: float = 0.1
    data_seed: int = 0
    synthetic_pairs: int = 64
    synthetic_points: int = 128
    model: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        lab = self.label
        if self.data not in DATA:
            raise ConfigError(f"{lab} data: expected one of {DATA}, got {self.data!r}")
        if self.data != "synthetic" and not self.root:
            raise ConfigError(f"{lab} root: required for data={self.data!r}")
        if self.refiner_ckpt is not None and (not isinstance(self.refiner_ckpt, str) or not self.refiner_ckpt):
            raise ConfigError(f"{lab} refiner_ckpt: expected None or a checkpoint path, got {self.refiner_ckpt!r}")
        if self.match_cache is not None and (not isinstance(self.match_cache, str) or not self.match_cache):
            raise ConfigError(f"{lab} match_cache: expected None or a folder path, got {self.match_cache!r}")
        check_device_name(self.device, f"{lab} device")
        r = parse_frame_range(self.frames, f"{lab} frames")
        object.__setattr__(self, "frames", None if r is None else [r[0], r[1]])
        require_ints(
            self,
            ("max_baseline", "stride", "max_corr", "min_corr", "match_batch", "synthetic_pairs", "synthetic_points"),
            f"{lab} ",
        )
        if self.min_corr < self.min_corr_floor:
            raise ConfigError(f"{lab} min_corr: expected >= {self.min_corr_floor}, got {self.min_corr}")
        if not 0 < self.val_fraction < 1:
            raise ConfigError(f"{lab} val_fraction: expected in (0, 1), got {self.val_fraction!r}")
        if not isinstance(self.sigma_px, (int, float)) or self.sigma_px < 0:
            raise ConfigError(f"{lab} sigma_px: expected a number >= 0, got {self.sigma_px!r}")


@dataclass
class MatchedPair:
    """One matched pair of frames ``i < j`` of sequence ``seq``.

    Attributes:
        x0, x1: ``(N, 2)`` float64 pixels of images i and j (best score first).
        scores: ``(N,)`` float64 matcher scores.
        K: ``(3, 3)`` intrinsics of both images.
        T_i_j: ``(4, 4)`` pose of camera j in camera i (docs/CONVENTIONS.md).
        F_gt: ``(3, 3)`` ground-truth fundamental matrix ``x1^T F x0 = 0``.
        image_hw: ``(H, W)`` of the images.
        seq, i, j: sequence name and frame ids.
        P: ``(N, 3)`` points of ``x0`` lifted with the depth of frame i (camera i, metres; NaN
            where unknown), only when built with ``need_depth``.
        valid: ``(N,)`` bool, depth known (``need_depth`` only).
        desc: ``(N, D)`` output of ``desc_fn`` (when given).
    """

    x0: np.ndarray
    x1: np.ndarray
    scores: np.ndarray
    K: np.ndarray
    T_i_j: np.ndarray
    F_gt: np.ndarray
    image_hw: tuple[int, int]
    seq: str
    i: int
    j: int
    P: np.ndarray | None = None
    valid: np.ndarray | None = None
    desc: np.ndarray | None = None

    @property
    def name(self) -> str:
        """``"<seq>/<i>-<j>"``."""
        return f"{self.seq}/{self.i}-{self.j}"

    @property
    def Rt(self) -> tuple[np.ndarray, np.ndarray]:
        """``(R (3, 3), t (3,))`` with ``X_j = R X_i + t`` (``inv(T_i_j)``)."""
        return point_transform(self.T_i_j)


def data_spec(
    cfg: MatchedPairsConfig, need_depth: bool = True, seqs: Sequence | None = None, depth_cache: str | None = None
) -> RootSpec:
    """The :class:`epidiff.data.roots.RootSpec` of the configured training data, ``cfg.frames`` of
    every sequence.

    With ``need_depth``: ``"render"``: KITTI-layout sequences with their exact depth (``root`` or
    ``root/kitti``); ``"tartanair"``: the trajectory's depth (``depth_left/``, else SGBM of the
    stereo pair); ``"kitti"``: StereoSGBM depth, cached under ``depth_cache`` when given. ``seqs``:
    KITTI / render sequence ids (None: those of 00-08 present). Without: the sequences of
    :func:`epidiff.data.prep.training_spec`, no depth.
    """
    from epidiff.data.prep import training_spec

    if not need_depth:
        return replace(training_spec(cfg.data, cfg.root, cfg.env, cfg.difficulty, cfg.traj), frames=cfg.frames)
    fields: dict[str, Any] = {"layout": cfg.data, "root": str(cfg.root), "frames": cfg.frames}
    if cfg.data == "tartanair":
        fields.update(env=cfg.env, difficulty=cfg.difficulty, traj=cfg.traj, depth="dataset_or_sgbm")
    else:
        fields.update(depth="dataset" if cfg.data == "render" else "sgbm", seqs=list(seqs) if seqs else None)
        if cfg.data == "kitti" and depth_cache:
            fields["depth_cache"] = str(depth_cache)
    return from_dict(RootSpec, fields)


def depth_sequences(
    cfg: MatchedPairsConfig, seqs: Sequence | None = None, depth_cache: str | None = None
) -> list[tuple[Any, Any]]:
    """``[(StereoSequence, depth_fn)]`` of :func:`data_spec` with depth, ``depth_fn(k) -> (H, W)`` m."""
    return list(zip(*open_root(data_spec(cfg, True, seqs, depth_cache))))


def build_matched_pairs(
    cfg: MatchedPairsConfig,
    need_depth: bool,
    desc_fn: DescFn | None = None,
    *,
    sequences: list[tuple[Any, Any]] | None = None,
    label: str | None = None,
) -> tuple[list[MatchedPair], dict]:
    """Match every pair of the configured (non-synthetic) data once (module docstring).

    Args:
        cfg: the data fields (any :class:`MatchedPairsConfig`).
        need_depth: lift ``x0`` with the depth of frame i (``lift_keypoints``) into ``P, valid``.
        desc_fn: ``desc_fn(img0, img1, x0, x1) -> (N, D)`` stored as ``desc`` (None: no desc).
        sequences: ``[(StereoSequence, depth_fn | None)]`` to use instead of the configured ones
            (default: :func:`depth_sequences` with ``need_depth``, else ``training_sequences``).
        label: prefix of the progress bar (default ``cfg.label``).

    Returns:
        ``(records, description)``: the kept pairs in pair-index order, and a JSON-able dict
        ``{"sequences": [{"name", "root", "frames"}]}`` (plus ``refiner_ckpt`` when used).
    """
    from epidiff.data.pairs import build_pair_index

    if cfg.data == "synthetic":
        raise ConfigError(f"{cfg.label}: build_matched_pairs needs real data, got data='synthetic'")
    if sequences is None:
        opened = open_root(data_spec(cfg, need_depth))
        sequences = list(zip(opened.sequences, opened.depth if need_depth else [None] * len(opened.sequences)))
    index = build_pair_index([len(s) for s, _ in sequences], cfg.max_baseline, cfg.stride)
    if cfg.max_pairs is not None and len(index) > cfg.max_pairs:
        rows = np.sort(np.random.default_rng(cfg.data_seed).choice(len(index), cfg.max_pairs, replace=False))
        index = index[rows]
    prefix = label or cfg.label.split()[0]
    raw_key = match_cache_key(cfg, sequences, index) if cfg.match_cache is not None else None
    every = cached(
        cfg.match_cache,
        raw_key,
        lambda: match_pairs(cfg, sequences, index, f"{prefix}: matching pairs ({cfg.matcher})"),
    )
    kept = [
        (si, i, j, x0[: cfg.max_corr], x1[: cfg.max_corr], sc[: cfg.max_corr])
        for si, i, j, x0, x1, sc in every
        if len(x0) >= cfg.min_corr
    ]
    if cfg.refiner_ckpt:
        raw = kept
        kept = cached(
            cfg.match_cache,
            None if raw_key is None else refined_cache_key(cfg, raw_key),
            lambda: refine_pairs(cfg, sequences, raw, f"{prefix}: DDPM refinement"),
        )
    recs: list[MatchedPair] = []
    load = frame_loader(sequences, cfg.max_baseline + 2)
    depth_of: tuple[tuple[int, int], np.ndarray] | None = None  # the anchor frame's depth, read once
    for si, i, j, x0, x1, scores in kept:
        s, depth = sequences[si]
        K = np.asarray(s.K, np.float64)
        T = np.asarray(s.T_i_j(i, j), np.float64)
        rec = MatchedPair(
            x0,
            x1,
            scores,
            K,
            T,
            fundamental_from_motion(T, K, K),
            tuple(int(v) for v in s.image_size),
            s.name,
            int(i),
            int(j),
        )
        if need_depth:
            if depth_of is None or depth_of[0] != (si, i):
                depth_of = ((si, i), depth(i))
            rec.P, rec.valid = lift_keypoints(x0, depth_of[1], K)
        if desc_fn is not None:
            rec.desc = desc_fn(load(si, i), load(si, j), x0, x1)
        recs.append(rec)
    description: dict[str, Any] = {
        "sequences": [{"name": s.name, "root": str(s.root), "frames": len(s)} for s, _ in sequences]
    }
    if cfg.refiner_ckpt:
        description["refiner_ckpt"] = cfg.refiner_ckpt
    if cfg.match_cache:
        description["match_cache"] = cfg.match_cache
    return recs, description


def split_records(records: list[R_], val_fraction: float, data_seed: int, context: str) -> tuple[list[R_], list[R_]]:
    """``(train, val)``: ``max(1, round(val_fraction n))`` records held out by a permutation seeded
    with ``data_seed + 1``; both lists keep the input order.

    Raises:
        DatasetError: fewer than 2 records (``context`` names the task and what "usable" means).
    """
    if len(records) < 2:
        raise DatasetError(f"{context.format(n=len(records))}, need >= 2")
    perm = np.random.default_rng(data_seed + 1).permutation(len(records))
    n_val = max(1, int(round(val_fraction * len(records))))
    return [records[k] for k in sorted(perm[n_val:])], [records[k] for k in sorted(perm[:n_val])]


def matches_sha256(records: Sequence[Any]) -> str:
    """SHA-256 (hex) of the ``x0`` then ``x1`` bytes of every record, in order."""
    h = hashlib.sha256()
    for r in records:
        h.update(np.ascontiguousarray(r.x0).tobytes())
        h.update(np.ascontiguousarray(r.x1).tobytes())
    return h.hexdigest()


def check_eval_held_out(cfg: MatchedPairsConfig, eval_seq: Any, what: str = "eval_seq") -> None:
    """Refuse an evaluation sequence that shares frames with the task's training sequences
    (after ``cfg.frames``); :func:`epidiff.data.ranges.check_held_out`. Synthetic data: no check."""
    from epidiff.data.ranges import check_held_out

    if cfg.data == "synthetic":
        return
    check_held_out(open_root(data_spec(cfg, need_depth=False)).sequences, eval_seq, what)
