"""Collapse check of a trained Sparse Epi Matcher (Stage 1) from its held-out numbers.

The paper's Stage-1 loss is a pure Sampson loss under the ground-truth F with a spatial mask.
A Sampson distance is blind to where on the epipolar line a match lies, and under the forward
motion of a driving sequence the epipole sits near the image centre, so every epipolar line
passes close to its own point: a matcher that sends each token to (nearly) itself, ``x1 ~ x0``,
or a near-uniform assignment whose soft matches all land near the image centre, scores a small
Sampson distance without carrying any translation information. Without depth (real KITTI has
no dataset depth, so the spatial mask is the depth-free Sampson mask) nothing in the loss
separates such matches from true ones. The depth-supervised matching term
(``supervised_weight > 0``; ``train_depth: sgbm`` gives it SGBM stereo depth) names the true
partner of every token and does not have this minimum.

:func:`stage1_collapse` reads one matcher's row of
:func:`epidiff.eval.matcher_eval.evaluate_matchers` (optionally with a reference row on the
same pairs, e.g. SIFT) and returns a warning text, or None when none of the checks fires:

* ``matches_per_pair`` below ``min_matches`` (default 8; the five-point minimal sample is 5, and
  a robust estimate needs a few more): the assignment never became confident (``P > tau``);
* ``estimator_failures`` on more than ``max_failure_fraction`` of the pairs (default 0.5);
* ``median_flow_px`` below ``min_flow_ratio`` (default 0.5) times the reference's median flow on
  the same pairs: the matches are pulled towards ``x1 = x0``, the Sampson-only minimum. On real
  KITTI driving pairs the true flow at the token grid (from stereo depth) is about twice the
  median flow of SIFT's matches (the evenly spread tokens cover the near road, SIFT's keypoints
  favour distant texture), so a matcher of true matches has a median flow of at least about
  the reference's; a collapsed one measures a fraction of it, its matches sit far below the
  true flow at their own points and its essential matrices carry no usable translation
  direction. Half the reference is well below any matcher of mostly true matches;
* ``median_gt_sampson_px2`` at least ``max_sampson_fraction`` (default 0.5) times the median
  GT-F Sampson of the uniform assignment on the same pairs
  (:func:`uniform_assignment_sampson_px2`), when that value is given: the matches are no more
  epipolar than those of an assignment that learned nothing.

Passing the checks is no certificate of correct matches (a briefly trained matcher passes
them before its matches are pulled in); where the evaluation data carry depth, the row's
``median_true_error_px`` measures that directly.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..geometry.epipolar import sampson_distance
from .datacheck import gt_fundamental

__all__ = [
    "MIN_MATCHES",
    "MIN_FLOW_RATIO",
    "MAX_FAILURE_FRACTION",
    "MAX_SAMPSON_FRACTION",
    "stage1_collapse",
    "uniform_assignment_sampson_px2",
]

MIN_MATCHES = 8.0
MIN_FLOW_RATIO = 0.5
MAX_FAILURE_FRACTION = 0.5
MAX_SAMPSON_FRACTION = 0.5


def _num(row: Mapping[str, Any], key: str) -> float:
    v = row.get(key)
    if v is None or isinstance(v, bool):
        return float("nan")
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def uniform_assignment_sampson_px2(seq: Any, pairs: Sequence[tuple[int, int]], grid_hw: tuple[int, int]) -> float:
    """Median over pairs of the median GT-F Sampson distance (px^2, original resolution) of the
    soft matches of a uniform assignment: every token centre of frame i matched to the mean of
    the token centres, the image centre.

    Args:
        seq: a :class:`~epidiff.data.types.StereoSequence` with ground-truth poses.
        pairs: ``[(i, j), ...]`` frame pairs.
        grid_hw: the matcher's token grid ``(h, w)`` (``SparseEpiMatcherConfig.grid_hw``).

    Raises:
        ConfigError: no pair or an empty grid.
    """
    gh, gw = (int(v) for v in grid_hw)
    if gh < 1 or gw < 1:
        raise ConfigError(f"uniform_assignment_sampson_px2: grid_hw must be positive, got {grid_hw!r}")
    if not pairs:
        raise ConfigError("uniform_assignment_sampson_px2: no pair")
    H, W = seq.image_size
    xs = (np.arange(gw) + 0.5) * (W / gw) - 0.5
    ys = (np.arange(gh) + 0.5) * (H / gh) - 0.5
    tok = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    centre = np.broadcast_to(tok.mean(axis=0), tok.shape)
    med = [float(np.median(sampson_distance(tok, centre, gt_fundamental(seq, int(i), int(j))))) for i, j in pairs]
    return float(np.median(med))


def _remedy(supervised_weight: float) -> str:
    if supervised_weight <= 0:
        return (
            "Set supervised_weight: 1.0 (the depth-supervised matching term) with depth for the training data: "
            "train_depth: sgbm where the dataset has no depth (real KITTI), e.g. "
            "`-p train_depth sgbm -p supervised_weight 1.0`, train long enough and check this again. "
            "The pure Sampson loss (supervised_weight 0) has no term that tells a true match from one that "
            "merely lies on its epipolar line; the loss is not switched automatically."
        )
    return (
        "The depth-supervised term is on already (supervised_weight "
        f"{supervised_weight:g}): check that the training data have depth (train_depth: sgbm on real KITTI) "
        "and train longer (epochs, max_steps_per_epoch 0)."
    )


#: A matcher whose held-out matches lie within this many pixels of their true position (known
#: where the data have depth) has not collapsed, however little they move: the flow check is
#: then skipped (far points of a forward-moving camera move little and are still right).
MAX_TRUE_ERROR_PX = 3.0


def stage1_collapse(
    row: Mapping[str, Any],
    reference: Mapping[str, Any] | None = None,
    *,
    uniform_sampson_px2: float | None = None,
    supervised_weight: float = 0.0,
    min_matches: float = MIN_MATCHES,
    min_flow_ratio: float = MIN_FLOW_RATIO,
    max_failure_fraction: float = MAX_FAILURE_FRACTION,
    max_sampson_fraction: float = MAX_SAMPSON_FRACTION,
    name: str = "Sparse Epi Matcher",
) -> str | None:
    """Whether a trained Stage-1 matcher collapsed, from its held-out numbers (module docstring).

    Args:
        row: the matcher's summary of :func:`~epidiff.eval.matcher_eval.evaluate_matchers`
            (``matches_per_pair``, ``median_flow_px``, ``median_gt_sampson_px2``, ``pairs``,
            ``estimator_failures``, ``median_true_error_px``; a missing or NaN value skips its
            check; a true error of at most :data:`MAX_TRUE_ERROR_PX` skips the flow check).
        reference: the summary of a reference matcher on the same pairs (SIFT), for the flow
            check; None skips it.
        uniform_sampson_px2: :func:`uniform_assignment_sampson_px2` on the same pairs; None
            skips the Sampson check.
        supervised_weight: the training's ``supervised_weight`` (chooses the advice).
        min_matches, min_flow_ratio, max_failure_fraction, max_sampson_fraction: thresholds
            (module docstring).
        name: the matcher's name in the message.

    Returns:
        None when no check fires; else one text naming every measured number that fired, its
        threshold, and the setting to use instead.

    Raises:
        ConfigError: a threshold out of range, or ``row`` not a mapping.
    """
    if not isinstance(row, Mapping):
        raise ConfigError(f"stage1_collapse: row must be a mapping of held-out numbers, got {type(row).__name__}")
    for key, v, lo, hi in (
        ("min_matches", min_matches, 0.0, math.inf),
        ("min_flow_ratio", min_flow_ratio, 0.0, 1.0),
        ("max_failure_fraction", max_failure_fraction, 0.0, 1.0),
        ("max_sampson_fraction", max_sampson_fraction, 0.0, math.inf),
    ):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= float(v) <= hi:
            raise ConfigError(f"stage1_collapse: {key} must be a number in [{lo}, {hi}], got {v!r}")
    found = []
    matches = _num(row, "matches_per_pair")
    if math.isfinite(matches) and matches < min_matches:
        found.append(f"{matches:.1f} matches per pair (< {min_matches:g}): the assignment is never confident")
    pairs, fails = _num(row, "pairs"), _num(row, "estimator_failures")
    if math.isfinite(pairs) and pairs > 0 and math.isfinite(fails) and fails / pairs > max_failure_fraction:
        found.append(f"the pose estimator failed on {int(fails)} of {int(pairs)} pairs (> {max_failure_fraction:.0%})")
    flow = _num(row, "median_flow_px")
    ref_flow = _num(reference, "median_flow_px") if isinstance(reference, Mapping) else float("nan")
    true_err = _num(row, "median_true_error_px")  # where depth gives the true match (rendered data)
    accurate = math.isfinite(true_err) and true_err <= MAX_TRUE_ERROR_PX  # slow matches that are right
    if (
        not accurate
        and math.isfinite(flow)
        and math.isfinite(ref_flow)
        and ref_flow > 0
        and flow < min_flow_ratio * ref_flow
    ):
        found.append(
            f"median flow of the matches {flow:.3g} px, {flow / ref_flow:.2f} x the reference's "
            f"{ref_flow:.3g} px on the same pairs (< {min_flow_ratio:g} x): the matches are pulled towards "
            "x1 = x0, which lies on the epipolar line under forward motion and carries no translation"
        )
    samp = _num(row, "median_gt_sampson_px2")
    if (
        uniform_sampson_px2 is not None
        and math.isfinite(samp)
        and math.isfinite(float(uniform_sampson_px2))
        and samp >= max_sampson_fraction * float(uniform_sampson_px2)
    ):
        found.append(
            f"median GT-F Sampson {samp:.3g} px^2, >= {max_sampson_fraction:g} x the "
            f"{float(uniform_sampson_px2):.3g} px^2 of a uniform assignment on the same pairs"
        )
    if not found:
        return None
    return f"Stage-1 collapse: the trained {name} shows " + "; ".join(found) + ". " + _remedy(float(supervised_weight))
