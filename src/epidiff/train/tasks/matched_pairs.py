"""Matched training pairs shared by the ``"ddpm"``, ``"graph"``, ``"dsac"`` and ``"dfm"`` tasks.

Data: frame pairs ``(i, j)``, ``1 <= j - i <= max_baseline`` (anchor stride ``stride``), of the
training sequences (``epidiff.data.prep.training_sequences``; with depth:
:func:`depth_sequences`), optionally a seeded random subset of ``max_pairs`` of them. Every pair
is matched ONCE, when a task first builds its datasets (tqdm progress bar), by a matcher of
``epidiff.matchers.MATCHERS`` (``matcher``, default SIFT), on ``device`` when the matcher has a
``device`` parameter (a ``device`` of ``matcher_params`` takes precedence); pairs with fewer than
``min_corr`` matches are dropped, the others keep their top ``max_corr`` correspondences by score
(stable order).

Frames are described once: a matcher offering ``match_features`` and a way to describe one frame
(``extract_batch``, ``extract`` or ``detect``) describes every frame of the pair index exactly once,
in the order the pairs first use them, ``match_batch`` frames per call (one forward pass of a
batched network, e.g. the Sparse Epi Matcher), and keeps the features of a frame only until the
last pair using it is matched: at most about ``match_batch + max_baseline + 1`` frames' features
are held at a time. Other matchers match the two images of every pair.

Stage 2 -> Stage 3: with ``refiner_ckpt`` set, the kept correspondences are moved by
the trained DDPM refiner (``epidiff.refiners.ddpm_refiner.DDPMRefiner(refiner_ckpt, device)``,
built once, the refiner's default DDIM sampling and seed; its noise is drawn on the CPU, so
the device does not change the draws) BEFORE they are cached, so a task trained with it
sees the outputs of Stage 2 exactly as the evaluation pipeline ``matcher -> DDPM -> estimator``
produces them. Descriptors and lifted points are then taken at the refined positions.

Match cache (``match_cache``, a folder): the kept correspondences of every pair are stored
there as one ``.npz`` per configuration, keyed by a SHA-256 of everything that determines them
(matcher name and parameters, the matcher checkpoint's bytes, the sequences' identity, the
pair index; for refined matches also the refiner checkpoint's bytes, ``max_corr`` and
``min_corr``). The key never holds the device (``device``, or a ``device`` of
``matcher_params``) nor ``match_batch``: an entry built on the CPU is reused on a GPU. Raw
entries hold every match of the matcher (best score first) and are cut to
``max_corr`` / ``min_corr`` on loading, so notebook 03 (raw Stage-1 matches) and the three tasks
of notebook 04 (the same matches, other ``max_corr``, refined) match each pair once; a changed
checkpoint or parameter gives a new key, never a stale entry. Files are written atomically.

Ground truth from the poses (docs/CONVENTIONS.md): ``T_i_j`` maps points of camera j to camera i,
``(R, t) = inv(T_i_j)`` (``X_j = R X_i + t``), ``F = K^-T [t]x R K^-1``.

Also here: the seeded train/val split (:func:`split_records`), the per-access RNG of the
datasets (:func:`item_rng`) and the noise / outlier corruption (:func:`corrupt`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, Sequence, TypeVar

import numpy as np
import torch
from tqdm import tqdm

from epidiff.data.ranges import apply_frame_range, parse_frame_range
from epidiff.errors import ConfigError, DatasetError
from epidiff.geometry.epipolar import essential_from_Rt, fundamental_from_essential
from epidiff.geometry.se3 import point_transform, so3_exp
from epidiff.geometry.stereo import lift_keypoints

__all__ = ["DATA", "KITTI_TRAIN_SEQS", "MatchedPairsConfig", "MatchedPair", "build_matched_pairs",
           "depth_sequences", "gt_fundamental", "split_records", "item_rng", "corrupt", "synthetic_two_view",
           "matches_sha256", "match_cache_key", "refined_cache_key", "check_eval_held_out"]

DATA = ("synthetic", "render", "kitti", "tartanair")
KITTI_TRAIN_SEQS = tuple(f"{i:02d}" for i in range(9))

R_ = TypeVar("R_")
#: ``desc_fn(img0, img1, x0, x1) -> (N, D)`` descriptors of the kept correspondences.
DescFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class MatchedPairsConfig:
    """Data fields shared by the matched-pair tasks (each task config derives from this one).

    Attributes:
        data: ``"synthetic"``, ``"render"``, ``"kitti"`` or ``"tartanair"``.
        root: dataset root; unused for synthetic.
        env, difficulty, traj: TartanAir trajectory (all ``None``: ``root`` is the trajectory).
        matcher: name of any ``MATCHERS`` entry; matcher_params: its configuration;
            matcher_ckpt: checkpoint of a learned matcher (passed as ``checkpoint``).
        refiner_ckpt: ``"ddpm"`` checkpoint; when set the matches are realigned by the DDPM
            refiner before caching (module docstring); None = raw matches.
        match_cache: folder of the match cache (module docstring); None = no cache.
        device: torch device string ("cpu", "cuda", "cuda:1") the matcher (when it has a
            ``device`` parameter not set in ``matcher_params``) and the DDPM refiner run on;
            not part of the cache keys.
        match_batch: frames described per call of a batched matcher (module docstring); not
            part of the cache keys.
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
        if not isinstance(self.device, str):
            raise ConfigError(f"{lab} device: expected a torch device string, got {self.device!r}")
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as e:
            raise ConfigError(f"{lab} device: {self.device!r} is not a torch device ({e})") from None
        r = parse_frame_range(self.frames, f"{lab} frames")
        object.__setattr__(self, "frames", None if r is None else [r[0], r[1]])
        for f in ("max_baseline", "stride", "max_corr", "min_corr", "match_batch", "synthetic_pairs",
                  "synthetic_points"):
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{lab} {f}: expected an integer >= 1, got {v!r}")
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


def gt_fundamental(T_i_j: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """``F = K1^-T [t]x R K0^-1`` with ``(R, t) = inv(T_i_j)`` (docs/CONVENTIONS.md), ``(3, 3)`` float64."""
    R, t = point_transform(T_i_j)
    return fundamental_from_essential(essential_from_Rt(R, t), K0, K1)


def depth_sequences(cfg: MatchedPairsConfig, seqs: Sequence | None = None,
                    depth_cache: str | None = None) -> list[tuple[Any, Any]]:
    """``[(StereoSequence, depth_fn)]`` of the configured training data, ``depth_fn(k) -> (H, W)`` m.

    ``"render"``: KITTI-layout sequences with their exact depth (``root`` or ``root/kitti``);
    ``"tartanair"``: the trajectory's depth; ``"kitti"``: StereoSGBM depth, cached under
    ``depth_cache`` when given. ``seqs``: KITTI / render sequence ids (None: those of 00-08 present).
    """
    from epidiff.data.depth import DepthProvider, depth_cache_dir
    from epidiff.data.kitti import load_kitti_sequence, normalize_seq_id
    from epidiff.data.tartanair import load_tartanair_trajectory

    root = Path(cfg.root)  # type: ignore[arg-type]

    def frames(s: Any) -> Any:
        return apply_frame_range(s, cfg.frames, f"{cfg.label} frames")

    if cfg.data == "tartanair":
        s = frames(load_tartanair_trajectory(root, cfg.env, cfg.difficulty, cfg.traj))
        return [(s, DepthProvider(s, "auto"))]  # depth_left/ when present, else SGBM on the stereo pair
    if cfg.data == "render" and (root / "kitti" / "sequences").is_dir():
        root = root / "kitti"
    ids = [normalize_seq_id(s) for s in seqs] if seqs else [
        s for s in KITTI_TRAIN_SEQS if (root / "sequences" / s).is_dir() and (root / "poses" / f"{s}.txt").is_file()]
    if not ids:
        raise DatasetError(f"{root}: no KITTI-layout training sequence among {list(KITTI_TRAIN_SEQS)}")
    out = []
    for sid in ids:
        if cfg.data == "render":
            s = frames(load_kitti_sequence(root, sid, depth=True))
            out.append((s, DepthProvider(s, "dataset")))
        else:
            s = frames(load_kitti_sequence(root, sid))
            cache = depth_cache_dir(depth_cache, s) if depth_cache else None
            out.append((s, DepthProvider(s, "sgbm", cache_dir=cache)))
    return out


#: Raw or refined kept matches: ``[(seq_index, i, j, x0, x1, scores)]``.
_Kept = list[tuple[int, int, int, np.ndarray, np.ndarray, np.ndarray]]
_CACHE_VERSION = 1


def _file_sha256(path: str) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 22), b""):
                h.update(block)
    except OSError as e:
        raise ConfigError(f"match cache: cannot read checkpoint {path!r} to key the cache ({e})") from e
    return h.hexdigest()


def _sequence_identity(s: Any) -> dict[str, Any]:
    """What identifies a sequence's content cheaply: path, length, size, K, poses, first image."""
    h = hashlib.sha256(np.ascontiguousarray(s.K, np.float64).tobytes())
    if s.T_w_c is not None:
        h.update(np.ascontiguousarray(s.T_w_c, np.float64).tobytes())
    first = Path(s.left_paths[0])
    st = first.stat()
    return {"root": str(Path(s.root).resolve()), "name": s.name, "frames": len(s),
            "image_size": list(s.image_size), "geometry_sha256": h.hexdigest(),
            "first_image": [first.name, st.st_size, st.st_mtime_ns]}


def _sha256_json(obj: Any) -> str:
    import json

    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _keyed_matcher_params(params: dict) -> dict:
    """``matcher_params`` without the entries that only say where the matcher runs."""
    return {k: v for k, v in params.items() if k != "device"}


def match_cache_key(cfg: MatchedPairsConfig, sequences: Sequence[tuple[Any, Any]], index: np.ndarray) -> str:
    """SHA-256 (hex) naming the cache entry of the raw matches (module docstring; device-independent)."""
    return _sha256_json({
        "version": _CACHE_VERSION, "matcher": cfg.matcher, "matcher_params": _keyed_matcher_params(cfg.matcher_params),
        "matcher_ckpt": _file_sha256(cfg.matcher_ckpt) if cfg.matcher_ckpt else None,
        "sequences": [_sequence_identity(s) for s, _ in sequences],
        "index_sha256": hashlib.sha256(np.ascontiguousarray(index, np.int64).tobytes()).hexdigest(),
    })


def refined_cache_key(cfg: MatchedPairsConfig, raw_key: str) -> str:
    """SHA-256 (hex) naming the refined entry: the raw key plus the refiner's bytes and the cut."""
    return _sha256_json({"raw": raw_key, "refiner_ckpt": _file_sha256(cfg.refiner_ckpt),
                         "max_corr": cfg.max_corr, "min_corr": cfg.min_corr})


def _load_kept(path: Path) -> _Kept:
    try:
        with np.load(path) as z:
            pairs, off = z["pairs"], z["offsets"]
            x0, x1, sc = z["x0"], z["x1"], z["scores"]
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise DatasetError(f"{path}: unreadable match-cache entry ({type(e).__name__}: {e}); "
                           "delete the file to recompute it") from e
    return [(int(p[0]), int(p[1]), int(p[2]), x0[a:b].copy(), x1[a:b].copy(), sc[a:b].copy())
            for p, a, b in zip(pairs, off[:-1], off[1:])]


def _save_kept(path: Path, kept: _Kept) -> None:
    from epidiff.io.atomic import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    n = np.array([len(k[3]) for k in kept], np.int64)

    def cat(a: list, w: int) -> np.ndarray:
        return np.concatenate(a) if a else np.zeros((0, w))

    with atomic_write(path, "wb") as fh:
        np.savez(fh, pairs=np.array([k[:3] for k in kept], np.int64).reshape(-1, 3),
                 offsets=np.concatenate([[0], np.cumsum(n)]),
                 x0=cat([k[3] for k in kept], 2), x1=cat([k[4] for k in kept], 2),
                 scores=np.concatenate([k[5] for k in kept]) if kept else np.zeros(0))


def _cached(cfg: MatchedPairsConfig, key: str | None, compute: Callable[[], _Kept]) -> _Kept:
    """The entry ``key`` of the match cache, computed and stored when absent (no cache: ``key`` None)."""
    if key is None:
        return compute()
    path = Path(cfg.match_cache) / f"{key}.npz"
    if path.is_file():
        return _load_kept(path)
    kept = compute()
    _save_kept(path, kept)
    return kept


def _build_matcher(cfg: MatchedPairsConfig) -> Any:
    """The configured matcher, on ``cfg.device`` when its configuration has a ``device`` field
    that ``matcher_params`` does not set."""
    import dataclasses

    from epidiff.matchers import MATCHERS, make_matcher

    kw = dict(cfg.matcher_params)
    if cfg.matcher_ckpt:
        kw["checkpoint"] = cfg.matcher_ckpt
    config_cls = getattr(MATCHERS.get(cfg.matcher), "config_cls", None)
    if (config_cls is not None and dataclasses.is_dataclass(config_cls)
            and "device" in {f.name for f in dataclasses.fields(config_cls)}):
        kw.setdefault("device", cfg.device)
    return make_matcher(cfg.matcher, **kw)


def _frame_describer(matcher: Any) -> Callable[[list[np.ndarray]], list[Any]] | None:
    """``describe(images) -> [features]`` for ``matcher.match_features`` (batched when the matcher
    offers ``extract_batch``), or None when the matcher only matches image pairs."""
    if not hasattr(matcher, "match_features"):
        return None
    if hasattr(matcher, "extract_batch"):
        return matcher.extract_batch
    one = getattr(matcher, "detect", None) or getattr(matcher, "extract", None)
    return None if one is None else (lambda images: [one(im) for im in images])


def _match_pairs(cfg: MatchedPairsConfig, sequences: Sequence[tuple[Any, Any]], index: np.ndarray,
                 desc: str) -> _Kept:
    """Run the configured matcher on every indexed pair: all its matches, best score first (stable).

    Every frame is described once, ``match_batch`` at a time in the order of first use, and its
    features dropped after the last pair using it (module docstring).
    """
    matcher = _build_matcher(cfg)
    describe = _frame_describer(matcher)
    pairs = [tuple(p) for p in np.asarray(index, np.int64).reshape(-1, 3).tolist()]
    order: list[tuple[int, int]] = []  # frames in order of first use
    last: dict[tuple[int, int], int] = {}  # frame -> last pair using it
    for p, (si, i, j) in enumerate(pairs):
        for k in (i, j):
            if (si, k) not in last:
                order.append((si, k))
            last[(si, k)] = p
    feats: dict[tuple[int, int], Any] = {}
    described = 0
    kept: _Kept = []
    for p, (si, i, j) in enumerate(tqdm(pairs, desc=desc, dynamic_ncols=True)):
        if describe is None:
            s = sequences[si][0]
            corr = matcher.match(s.load_left(i), s.load_left(j))
        else:
            while (si, i) not in feats or (si, j) not in feats:
                chunk = order[described: described + cfg.match_batch]
                described += len(chunk)
                feats.update(zip(chunk, describe([sequences[a][0].load_left(k) for a, k in chunk])))
            corr = matcher.match_features(feats[(si, i)], feats[(si, j)])
            for k in (i, j):
                if last[(si, k)] == p:
                    del feats[(si, k)]
        c = corr.subset(np.argsort(-corr.scores, kind="stable"))
        kept.append((si, i, j, c.x0, c.x1, c.scores))
    return kept


def _frame_loader(sequences: Sequence[tuple[Any, Any]], size: int) -> Callable[[int, int], np.ndarray]:
    """``load(seq_index, k)``: the left image, the ``size`` most recently used ones kept loaded
    (pairs come sorted by frame, so each image is decoded about once)."""
    import functools

    @functools.lru_cache(maxsize=size)
    def load(si: int, k: int) -> np.ndarray:
        img = sequences[si][0].load_left(k)
        img.setflags(write=False)  # shared by the pairs of the frame
        return img

    return load


def _refine_pairs(cfg: MatchedPairsConfig, sequences: Sequence[tuple[Any, Any]], raw: _Kept, desc: str) -> _Kept:
    """Move every kept pair's correspondences with the DDPM refiner of ``refiner_ckpt`` (on ``cfg.device``)."""
    from epidiff.matchers.base import Correspondences
    from epidiff.refiners.ddpm_refiner import DDPMRefiner

    refiner = DDPMRefiner(cfg.refiner_ckpt, cfg.device)
    load = _frame_loader(sequences, cfg.max_baseline + 2)
    out: _Kept = []
    for si, i, j, x0, x1, scores in tqdm(raw, desc=desc, dynamic_ncols=True):
        K = np.asarray(sequences[si][0].K, np.float64)
        ref = refiner.refine(load(si, i), load(si, j), Correspondences(x0=x0, x1=x1, scores=scores), K)
        out.append((si, i, j, np.asarray(ref.x0, np.float64), np.asarray(ref.x1, np.float64), scores))
    return out


def build_matched_pairs(cfg: MatchedPairsConfig, need_depth: bool, desc_fn: DescFn | None = None, *,
                        sequences: list[tuple[Any, Any]] | None = None,
                        label: str | None = None) -> tuple[list[MatchedPair], dict]:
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
        if need_depth:
            sequences = depth_sequences(cfg)
        else:
            from epidiff.data.prep import training_sequences

            sequences = [(apply_frame_range(s, cfg.frames, f"{cfg.label} frames"), None)
                         for s in training_sequences(cfg.data, cfg.root, env=cfg.env,
                                                     difficulty=cfg.difficulty, traj=cfg.traj)]
    index = build_pair_index([len(s) for s, _ in sequences], cfg.max_baseline, cfg.stride)
    if cfg.max_pairs is not None and len(index) > cfg.max_pairs:
        rows = np.sort(np.random.default_rng(cfg.data_seed).choice(len(index), cfg.max_pairs, replace=False))
        index = index[rows]
    prefix = label or cfg.label.split()[0]
    raw_key = match_cache_key(cfg, sequences, index) if cfg.match_cache is not None else None
    every = _cached(cfg, raw_key,
                    lambda: _match_pairs(cfg, sequences, index, f"{prefix}: matching pairs ({cfg.matcher})"))
    kept = [(si, i, j, x0[: cfg.max_corr], x1[: cfg.max_corr], sc[: cfg.max_corr])
            for si, i, j, x0, x1, sc in every if len(x0) >= cfg.min_corr]
    if cfg.refiner_ckpt:
        raw = kept
        kept = _cached(cfg, None if raw_key is None else refined_cache_key(cfg, raw_key),
                       lambda: _refine_pairs(cfg, sequences, raw, f"{prefix}: DDPM refinement"))
    recs: list[MatchedPair] = []
    load = _frame_loader(sequences, cfg.max_baseline + 2)
    depth_of: tuple[tuple[int, int], np.ndarray] | None = None  # the anchor frame's depth, read once
    for si, i, j, x0, x1, scores in kept:
        s, depth = sequences[si]
        K = np.asarray(s.K, np.float64)
        T = np.asarray(s.T_i_j(i, j), np.float64)
        rec = MatchedPair(x0, x1, scores, K, T, gt_fundamental(T, K, K),
                          tuple(int(v) for v in s.image_size), s.name, int(i), int(j))
        if need_depth:
            if depth_of is None or depth_of[0] != (si, i):
                depth_of = ((si, i), depth(i))
            rec.P, rec.valid = lift_keypoints(x0, depth_of[1], K)
        if desc_fn is not None:
            rec.desc = desc_fn(load(si, i), load(si, j), x0, x1)
        recs.append(rec)
    description: dict[str, Any] = {"sequences": [{"name": s.name, "root": str(s.root), "frames": len(s)}
                                                 for s, _ in sequences]}
    if cfg.refiner_ckpt:
        description["refiner_ckpt"] = cfg.refiner_ckpt
    if cfg.match_cache:
        description["match_cache"] = cfg.match_cache
    return recs, description


def split_records(records: list[R_], val_fraction: float, data_seed: int,
                  context: str) -> tuple[list[R_], list[R_]]:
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


def item_rng(train: bool, seed: int, idx: int) -> np.random.Generator:
    """RNG of one dataset access: fresh from torch's global RNG in training (covered by the
    trainer's seeding and resumption), fixed by ``(seed, idx)`` in validation."""
    s = int(torch.randint(0, 2**62, ()).item()) if train else int(
        np.random.SeedSequence([seed, idx]).generate_state(1, np.uint64)[0])
    return np.random.default_rng(s)


def corrupt(x0: np.ndarray, x1: np.ndarray, image_hw: tuple[int, int], sigma_px: float, outlier_fraction: float,
            rng: np.random.Generator, border_px: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gaussian noise ``sigma_px`` (px) on both ``(N, 2)`` keypoint sets, then ``round(outlier_fraction N)``
    random rows get a uniformly random ``x1`` in ``[0, W - border_px) x [0, H - border_px)``.

    Returns:
        ``(x0, x1, is_outlier (N,) bool)``.
    """
    n = len(x0)
    a = x0 + sigma_px * rng.standard_normal(x0.shape)
    b = x1 + sigma_px * rng.standard_normal(x1.shape)
    out = np.zeros(n, bool)
    k = int(round(outlier_fraction * n))
    if k:
        rows = rng.choice(n, k, replace=False)
        H, W = image_hw
        b[rows] = rng.uniform([0.0, 0.0], [W - border_px, H - border_px], size=(k, 2))
        out[rows] = True
    return a, b, out


def synthetic_two_view(rng: np.random.Generator, n_points: int, rot_sigma: float, t_sigma: float,
                       y_half: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A two-view scene with exact projections: 640x480, f = 500 px, points ``|x| < 15``,
    ``|y| < y_half``, ``4 < z < 40`` m ahead of camera i; camera j ``R = exp(w)``,
    ``w ~ N(0, rot_sigma^2)``, ``t = (0, 0, -1) + N(0, t_sigma^2)`` (``X_j = R X_i + t``).

    Returns:
        ``x0, x1 (n_points, 2)`` px (inside both images, in front of camera j), ``K``, ``R``, ``t``.
    """
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    R = so3_exp(rng.normal(scale=rot_sigma, size=3))
    t = np.array([0.0, 0.0, -1.0]) + rng.normal(scale=t_sigma, size=3)
    got, n = [], 0
    while n < n_points:
        X = np.stack([rng.uniform(-15, 15, 512), rng.uniform(-y_half, y_half, 512), rng.uniform(4, 40, 512)], 1)
        Xj = X @ R.T + t
        x0 = X[:, :2] / X[:, 2:] * 500 + [320, 240]
        x1 = Xj[:, :2] / np.maximum(Xj[:, 2:], 1e-9) * 500 + [320, 240]
        ok = (Xj[:, 2] > 1) & np.all((x0 > 0) & (x0 < [640, 480]) & (x1 > 0) & (x1 < [640, 480]), 1)
        got.append(np.concatenate([x0[ok], x1[ok]], 1))
        n += int(ok.sum())
    p = np.concatenate(got)[:n_points]
    return p[:, :2].copy(), p[:, 2:].copy(), K, R, t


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
    from epidiff.data.prep import training_sequences
    from epidiff.data.ranges import check_held_out

    if cfg.data == "synthetic":
        return
    seqs = [apply_frame_range(s, cfg.frames, f"{cfg.label} frames")
            for s in training_sequences(cfg.data, cfg.root, env=cfg.env, difficulty=cfg.difficulty, traj=cfg.traj)]
    check_held_out(seqs, eval_seq, what)
