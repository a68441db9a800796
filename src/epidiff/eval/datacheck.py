"""Data check of a sequence: ground-truth-F Sampson distance of reference matches (notebook 01).

A correct reader (poses, frames, intrinsics) gives sub-pixel epipolar residuals for good matches:
median about 0.2 px^2 on real KITTI, about 0.4 on real TartanAir with the right NED conversion.
"""

from __future__ import annotations

import numpy as np
from tqdm.auto import tqdm

from ..data.types import StereoSequence
from ..errors import ConfigError
from ..geometry.epipolar import essential_from_Rt, fundamental_from_essential, sampson_distance
from ..geometry.se3 import point_transform
from ..matchers.base import Correspondences, Matcher


def gt_fundamental(seq: StereoSequence, i: int, j: int) -> np.ndarray:
    """Ground-truth F of pair (i, j) with ``x_j^T F x_i = 0`` (SPEC section 1)."""
    R, t = point_transform(seq.T_i_j(i, j))
    return fundamental_from_essential(essential_from_Rt(R, t), seq.K)


def gt_sampson_check(seq: StereoSequence, matcher: Matcher, n_pairs: int = 10, stride: int = 1,
                     good_quantile: float = 0.8, progress: bool = True) -> dict:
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
    return {"per_pair_median_px2": per_pair, "median_px2": float(np.nanmedian(per_pair)),
            "matches": counts, "first_pair": first}
