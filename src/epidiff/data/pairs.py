"""Frame-pair index over several sequences (temporal baselines 1..B, the paper's Sec. III)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from epidiff.errors import ConfigError

__all__ = ["PairIndex", "build_pair_index", "sample_pairs"]

PairIndex = np.ndarray
"""``(P, 3)`` int64 rows ``(seq_idx, i, j)``: frames i < j of sequence ``seq_idx``."""


def _positive_int(name: str, v: object, minimum: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
        raise ConfigError(f"{name}: expected an int >= {minimum}, got {v!r}")
    return int(v)


def build_pair_index(lengths: Sequence[int], max_baseline: int, stride: int = 1) -> PairIndex:
    """All pairs ``(seq_idx, i, j)`` with ``1 <= j - i <= max_baseline``.

    Args:
        lengths: number of frames of each sequence (0 allowed: no pairs from it).
        max_baseline: B, the largest temporal baseline in frames.
        stride: take anchor frames ``i = 0, stride, 2 stride, ...``; every ``j`` in
            ``i+1 .. min(i+B, len-1)`` is paired with each anchor.

    Returns:
        ``(P, 3)`` int64, ordered by sequence, then ``i``, then baseline ``j - i``.

    Raises:
        ConfigError: a negative or non-int length, ``max_baseline < 1`` or ``stride < 1``.
    """
    B = _positive_int("max_baseline", max_baseline)
    st = _positive_int("stride", stride)
    try:
        lens = [_positive_int(f"lengths[{k}]", n, minimum=0) for k, n in enumerate(lengths)]
    except TypeError:
        raise ConfigError(f"lengths: expected a sequence of ints, got {lengths!r}") from None
    blocks = []
    d = np.arange(1, B + 1, dtype=np.int64)
    for s, n in enumerate(lens):
        i = np.arange(0, n, st, dtype=np.int64)
        ii, dd = np.meshgrid(i, d, indexing="ij")
        keep = ii + dd < n
        ii, jj = ii[keep], (ii + dd)[keep]
        blocks.append(np.stack([np.full_like(ii, s), ii, jj], axis=1))
    if not blocks:
        return np.zeros((0, 3), dtype=np.int64)
    return np.ascontiguousarray(np.concatenate(blocks, axis=0), dtype=np.int64)


def sample_pairs(index: PairIndex, n: int, rng: np.random.Generator, replace: bool = False) -> PairIndex:
    """Draw ``n`` rows of ``index`` (deterministic for a given Generator state).

    Args:
        index: ``(P, 3)`` int64 from :func:`build_pair_index`.
        n: number of pairs to draw.
        rng: ``np.random.Generator`` (e.g. ``np.random.default_rng(seed)``).
        replace: draw with replacement (needed when ``n > P``).

    Returns:
        ``(n, 3)`` int64 rows in the order drawn.

    Raises:
        ConfigError: bad ``index`` shape, ``n < 1``, ``rng`` not a Generator, or
            ``n > P`` without replacement.
    """
    index = np.asarray(index)
    if index.ndim != 2 or index.shape[1] != 3 or not np.issubdtype(index.dtype, np.integer):
        raise ConfigError(f"index: expected an integer (P, 3) array, got {index.dtype} {index.shape}")
    n = _positive_int("n", n)
    if not isinstance(rng, np.random.Generator):
        raise ConfigError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    P = len(index)
    if P == 0:
        raise ConfigError("index: the pair index is empty, nothing to sample")
    if n > P and not replace:
        raise ConfigError(f"n: asked for {n} pairs from an index of {P} without replacement")
    rows = rng.choice(P, size=n, replace=replace)
    return np.ascontiguousarray(index[rows], dtype=np.int64)
