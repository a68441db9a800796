"""Running the configured matcher (Stage 1) and the optional DDPM refiner (Stage 2) over a pair index of the matched-pair tasks.

Every pair of the index is matched ONCE (tqdm progress bar) by a matcher of
``epidiff.matchers.MATCHERS`` (``matcher``, default SIFT), on ``device`` when the matcher declares
one (``uses_device``; a ``device`` of ``matcher_params`` takes precedence).

Frames are described once (:func:`epidiff.matchers.frames.frame_describer`): a matcher offering
``match_features`` and a way to describe one frame (``extract_batch``, ``extract`` or ``detect``) describes every frame of the pair index exactly once,
in the order the pairs first use them, ``match_batch`` frames per call (one forward pass of a
batched network, e.g. the Sparse Epi Matcher), and keeps the features of a frame only until the
last pair using it is matched: at most about ``match_batch + max_baseline + 1`` frames' features
are held at a time. Other matchers match the two images of every pair.

Stage 2 -> Stage 3: with ``refiner_ckpt`` set, the kept correspondences are moved by
the trained DDPM refiner (``epidiff.refiners.ddpm_refiner.DDPMRefiner(refiner_ckpt, device)``,
built once, the refiner's default DDIM sampling and seed; its noise is drawn on the CPU, so
the device does not change the draws) BEFORE they are cached, so a task trained with it
sees the outputs of Stage 2 exactly as the evaluation pipeline ``matcher -> DDPM -> estimator``
produces them.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np
from tqdm import tqdm

from epidiff.matchers.frames import frame_describer

from .match_cache import Kept

__all__ = ["build_matcher", "frame_describer", "match_pairs", "frame_loader", "refine_pairs"]


def build_matcher(cfg: Any) -> Any:
    """The matcher of ``cfg`` (a ``MatchedPairsConfig``) from the spec ``matcher_params`` with
    ``matcher_ckpt`` as its ``checkpoint`` (ConfigError for a matcher that declares none), on
    ``cfg.device`` for one that declares a device (a ``device`` of ``matcher_params`` takes precedence)."""
    from epidiff.matchers import make_matcher

    spec = {**cfg.matcher_params, **({"checkpoint": cfg.matcher_ckpt} if cfg.matcher_ckpt else {})}
    return make_matcher(cfg.matcher, device=spec.pop("device", cfg.device), **spec)


def match_pairs(cfg: Any, sequences: Sequence[tuple[Any, Any]], index: np.ndarray, desc: str) -> Kept:
    """Run the configured matcher on every indexed pair: all its matches, best score first (stable).

    Every frame is described once, ``match_batch`` at a time in the order of first use, and its
    features dropped after the last pair using it (module docstring).
    """
    matcher = build_matcher(cfg)
    describe = frame_describer(matcher)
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
    kept: Kept = []
    for p, (si, i, j) in enumerate(tqdm(pairs, desc=desc, dynamic_ncols=True)):
        if describe is None:
            s = sequences[si][0]
            corr = matcher.match(s.load_left(i), s.load_left(j))
        else:
            while (si, i) not in feats or (si, j) not in feats:
                chunk = order[described : described + cfg.match_batch]
                described += len(chunk)
                feats.update(zip(chunk, describe([sequences[a][0].load_left(k) for a, k in chunk])))
            corr = matcher.match_features(feats[(si, i)], feats[(si, j)])
            for k in (i, j):
                if last[(si, k)] == p:
                    del feats[(si, k)]
        c = corr.subset(np.argsort(-corr.scores, kind="stable"))
        kept.append((si, i, j, c.x0, c.x1, c.scores))
    return kept


def frame_loader(sequences: Sequence[tuple[Any, Any]], size: int) -> Callable[[int, int], np.ndarray]:
    """``load(seq_index, k)``: the left image, the ``size`` most recently used ones kept loaded
    (pairs come sorted by frame, so each image is decoded about once)."""
    import functools

    @functools.lru_cache(maxsize=size)
    def load(si: int, k: int) -> np.ndarray:
        img = sequences[si][0].load_left(k)
        img.setflags(write=False)  # shared by the pairs of the frame
        return img

    return load


def refine_pairs(cfg: Any, sequences: Sequence[tuple[Any, Any]], raw: Kept, desc: str) -> Kept:
    """Move every kept pair's correspondences with the DDPM refiner of ``refiner_ckpt`` (on ``cfg.device``)."""
    from epidiff.matchers.base import Correspondences
    from epidiff.refiners.ddpm_refiner import DDPMRefiner

    refiner = DDPMRefiner(cfg.refiner_ckpt, cfg.device)
    load = frame_loader(sequences, cfg.max_baseline + 2)
    out: Kept = []
    for si, i, j, x0, x1, scores in tqdm(raw, desc=desc, dynamic_ncols=True):
        K = np.asarray(sequences[si][0].K, np.float64)
        ref = refiner.refine(load(si, i), load(si, j), Correspondences(x0=x0, x1=x1, scores=scores), K)
        out.append((si, i, j, np.asarray(ref.x0, np.float64), np.asarray(ref.x1, np.float64), scores))
    return out
