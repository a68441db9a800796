"""Data check of a sequence: ground-truth-F Sampson distance of reference matches (notebook 01),
and blank or nearly uniform frames (:func:`blank_frames`).

A correct reader (poses, frames, intrinsics) gives sub-pixel epipolar residuals for good matches:
median about 0.2 px^2 on real KITTI, about 0.4 on real TartanAir with the right NED conversion.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from ..data.types import StereoSequence
from ..errors import ConfigError
from ..geometry.epipolar import fundamental_from_motion, sampson_distance
from ..matchers.base import Correspondences, Matcher


def gt_fundamental(seq: StereoSequence, i: int, j: int) -> np.ndarray:
    """Ground-truth F of pair (i, j) with ``x_j^T F x_i = 0`` (docs/CONVENTIONS.md)."""
    return fundamental_from_motion(seq.T_i_j(i, j), seq.K)


def gt_sampson_check(
    seq: StereoSequence,
    matcher: Matcher,
    n_pairs: int = 10,
    stride: int = 1,
    good_quantile: float = 0.8,
    progress: bool = True,
) -> dict:
    """Median ground-truth-F Sampson distance of reference matches on consecutive pairs.

    Per pair the "good" matches are those below the pair's ``good_quantile`` Sampson quantile
    (drops the gross outliers a ratio test lets through); the pair's value is their median.

    Returns:
        ``{"per_pair_median_px2": [...], "median_px2": float, "matches": [...],
        "first_pair": (i, j, Correspondences, F_gt)}``.
    """
    if seq.T_w_c is None:
        raise ConfigError(f"{seq.root}: the data check needs ground-truth poses")
    n = min(n_pairs, (len(seq) - 1) // stride)
    if n < 1:
        raise ConfigError(f"n_pairs: the sequence {seq.name} has {len(seq)} frames, too few for stride {stride}")
    per_pair, counts = [], []
    first: tuple[int, int, Correspondences, np.ndarray] | None = None
    for k in tqdm(range(n), desc=f"{seq.name}: data check", disable=not progress):
        i, j = k * stride, (k + 1) * stride
        corr = matcher.match(seq.load_left(i), seq.load_left(j))
        Fm = gt_fundamental(seq, i, j)
        d = sampson_distance(corr.x0, corr.x1, Fm)
        counts.append(len(corr))
        if len(d):
            good = d <= np.quantile(d, good_quantile)
            per_pair.append(float(np.median(d[good])))
        else:
            per_pair.append(float("nan"))
        if first is None:
            first = (i, j, corr, Fm)
    return {
        "per_pair_median_px2": per_pair,
        "median_px2": float(np.nanmedian(per_pair)),
        "matches": counts,
        "first_pair": first,
    }


class BlankFrameWarning(UserWarning):
    """Frames of a sequence are blank or nearly uniform (nothing to match)."""


#: Grey-level standard deviation below which :func:`blank_frames` reports a frame.
BLANK_STD_LEVELS = 2.0


def blank_frames(
    seq: StereoSequence, max_std: float = BLANK_STD_LEVELS, max_frames: int | None = 300, warn: bool = True
) -> list[tuple[Path, float]]:
    """Left and right image files that are blank or nearly uniform (a cheap read of each).

    Each image is decoded at a quarter of its size in grey (``cv2.IMREAD_REDUCED_GRAYSCALE_4``,
    which also averages sensor noise away) and reported when its grey-level standard deviation
    is below ``max_std`` levels, or when it does not decode (std NaN).

    Args:
        seq: the sequence.
        max_std: threshold in grey levels (0-255).
        max_frames: check at most this many frames, evenly spaced over the sequence with the
            first and the last included (``None``: every frame).
        warn: issue one :class:`BlankFrameWarning` naming the files (up to 10, then a count).

    Returns:
        ``[(path, std), ...]`` of the reported files, in frame order.
    """
    n = len(seq)
    if max_frames is not None and not (isinstance(max_frames, int) and max_frames >= 1):
        raise ConfigError(f"max_frames: expected an integer >= 1 or None, got {max_frames!r}")
    idx = (
        range(n)
        if max_frames is None or n <= max_frames
        else np.unique(np.linspace(0, n - 1, max_frames).round().astype(int)).tolist()
    )
    found: list[tuple[Path, float]] = []
    for i in idx:
        for paths in (seq.left_paths, seq.right_paths):
            if paths is None:
                continue
            img = cv2.imread(str(paths[i]), cv2.IMREAD_REDUCED_GRAYSCALE_4)
            std = float("nan") if img is None or img.size == 0 else float(img.std())
            if not std >= max_std:
                found.append((Path(paths[i]), std))
    if warn and found:
        names = ", ".join(f"{p} (std {s:.2f})" if np.isfinite(s) else f"{p} (does not decode)" for p, s in found[:10])
        more = f" and {len(found) - 10} more" if len(found) > 10 else ""
        checked = f"{len(idx)} of {n}" if len(idx) < n else f"all {n}"
        warnings.warn(
            f"{seq.name}: {len(found)} blank or nearly uniform image(s) (grey std < {max_std:g} levels) "
            f"among {checked} frames checked: {names}{more}",
            BlankFrameWarning,
            stacklevel=2,
        )
    return found
