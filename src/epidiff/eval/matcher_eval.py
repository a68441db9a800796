"""Held-out comparison of matchers on the same frame pairs (notebook 02).

Per matcher and pair: the number of matches, the robust estimator's inlier ratio (MAGSAC++ by
default: ``inliers / matches`` of the essential matrix it finds), the ground-truth-F Sampson
distance of every match (px^2 of the ORIGINAL resolution, docs/CONVENTIONS.md) and the wall time of
``matcher.match``. Where the depth of frame i is known (rendered or TartanAir data), also the
error of every match against its true position ``x1* = K (R z K^-1 x0 + t) / z'`` (original
pixels), which a Sampson distance alone cannot give: a match anywhere on the epipolar line,
e.g. ``x1 = x0`` under a nearly pure translation, has zero Sampson distance. The median flow
``|x1 - x0|`` is reported for the same reason, and ``far_fraction``, the share of matches
whose frame-i depth is beyond ``far_depth_m`` (sky and far points: they constrain the rotation
only, so a matcher that puts its matches there starves the translation).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..data.types import StereoSequence
from ..errors import ConfigError
from ..estimators import make_estimator
from ..geometry.epipolar import sampson_distance
from ..matchers.base import Correspondences, Matcher
from .datacheck import gt_fundamental

__all__ = ["evaluate_matchers", "consecutive_pairs", "summarise_pairs", "transport_summary", "true_positions"]

SeqPairs = Sequence[tuple]
"""``[(sequence, [(i, j), ...]), ...]`` or ``[(sequence, pairs, depth), ...]`` with ``depth(i) ->
float32 (H, W)`` metres of left frame ``i`` (NaN unknown), e.g. ``StereoSequence.load_depth``."""


def _depth_at_nearest(x: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """``(N,)`` float64 depth at the nearest pixel of each ``(N, 2)`` point (clipped to the image)."""
    H, W = depth.shape
    u = np.clip(np.floor(x[:, 0] + 0.5).astype(int), 0, W - 1)
    v = np.clip(np.floor(x[:, 1] + 0.5).astype(int), 0, H - 1)
    return depth[v, u].astype(np.float64)


def true_positions(
    x0: np.ndarray, depth0: np.ndarray, K: np.ndarray, T_i_j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact positions in frame j of frame-i pixels from frame i's depth (``P = z K^-1 x``, the paper's Sec. III).

    Args:
        x0: ``(N, 2)`` pixels of frame i; depth is read at the nearest pixel.
        depth0: ``(H, W)`` metres (NaN / <= 0 unknown).
        K: ``(3, 3)`` intrinsics of both frames.
        T_i_j: ``(4, 4)`` relative pose (docs/CONVENTIONS.md; the point transform is its inverse).

    Returns:
        ``x1 (N, 2)`` (NaN where unknown) and ``valid (N,)``: known depth, in front of camera j.
    """
    from ..geometry.se3 import point_transform

    x0 = np.asarray(x0, np.float64).reshape(-1, 2)
    z = _depth_at_nearest(x0, depth0)
    ok = np.isfinite(z) & (z > 0)
    X = np.where(ok, z, 1.0)[:, None] * (np.c_[x0, np.ones(len(x0))] @ np.linalg.inv(K).T)
    R, t = point_transform(np.asarray(T_i_j, np.float64))
    Xj = X @ R.T + t
    ok &= Xj[:, 2] > 1e-6
    x1 = (Xj @ np.asarray(K, np.float64).T)[:, :2] / np.where(ok, Xj[:, 2], 1.0)[:, None]
    x1[~ok] = np.nan
    return x1, ok


def consecutive_pairs(seq: StereoSequence, n_pairs: int, baseline: int = 1, start: int = 0) -> list[tuple[int, int]]:
    """Pairs ``(k, k + baseline)`` for ``k = start, start + baseline, ...``, at most ``n_pairs``.

    Raises:
        ConfigError: ``n_pairs`` or ``baseline`` < 1, or the sequence holds no such pair.
    """
    for name, v in (("n_pairs", n_pairs), ("baseline", baseline)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ConfigError(f"{name}: expected an integer >= 1, got {v!r}")
    ks = list(range(int(start), len(seq) - int(baseline), int(baseline)))[: int(n_pairs)]
    if not ks:
        raise ConfigError(f"{seq.name}: {len(seq)} frames hold no pair with baseline {baseline} from frame {start}")
    return [(k, k + int(baseline)) for k in ks]


def _pair_record(
    seq: StereoSequence,
    i: int,
    j: int,
    corr: Correspondences,
    seconds: float,
    estimator: Any,
    depth0: np.ndarray | None,
    true_error_px: float,
    far_depth_m: float,
) -> dict[str, Any]:
    n = len(corr)
    rec: dict[str, Any] = {"seq": seq.name, "i": int(i), "j": int(j), "matches": n, "seconds": float(seconds)}
    rec["median_flow_px"] = float(np.median(np.linalg.norm(corr.x1 - corr.x0, axis=1))) if n else float("nan")
    rec["true_error_px"] = np.zeros(0)
    if depth0 is not None and n:
        x1_true, ok = true_positions(corr.x0, depth0, seq.K, seq.T_i_j(i, j))
        rec["true_error_px"] = np.linalg.norm(corr.x1[ok] - x1_true[ok], axis=1)
        rec["far"] = int(np.sum(_depth_at_nearest(corr.x0, depth0) > far_depth_m))
    if depth0 is not None:
        e = rec["true_error_px"]
        rec["median_true_error_px"] = float(np.median(e)) if e.size else float("nan")
        rec[f"precision_{true_error_px:g}px"] = float(np.mean(e < true_error_px)) if e.size else 0.0
    if n:
        d = sampson_distance(corr.x0, corr.x1, gt_fundamental(seq, i, j))
        rec["median_gt_sampson_px2"] = float(np.median(d))
        rec["mean_gt_sampson_px2"] = float(np.mean(d))
        rec["sampson_px2"] = d
    else:
        rec["median_gt_sampson_px2"] = rec["mean_gt_sampson_px2"] = float("nan")
        rec["sampson_px2"] = np.zeros(0)
    res = estimator.estimate(corr.x0, corr.x1, seq.K, image_size_hw=seq.image_size)
    rec["inliers"] = int(res.n_inliers)
    rec["inlier_ratio"] = float(res.n_inliers / n) if n else 0.0
    rec["estimator_ok"] = bool(res.ok)
    rec["estimator_status"] = str(res.status)
    return rec


def summarise_pairs(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Summary of one matcher's per-pair records (see :func:`evaluate_matchers`)."""
    if not records:
        raise ConfigError("summarise_pairs: no pair records")
    matches = np.array([r["matches"] for r in records], float)
    med = np.array([r["median_gt_sampson_px2"] for r in records], float)
    pooled = np.concatenate([np.asarray(r["sampson_px2"], float) for r in records])
    out: dict[str, Any] = {
        "pairs": len(records),
        "matches_per_pair": float(matches.mean()),
        "matches_per_pair_median": float(np.median(matches)),
        "inlier_ratio": float(np.mean([r["inlier_ratio"] for r in records])),
        "median_gt_sampson_px2": float(np.nanmedian(med)) if np.isfinite(med).any() else float("nan"),
        "pooled_median_gt_sampson_px2": float(np.median(pooled)) if pooled.size else float("nan"),
        "fraction_below_1px2": float(np.mean(pooled < 1.0)) if pooled.size else 0.0,
        "seconds_per_pair": float(np.mean([r["seconds"] for r in records])),
        "estimator_failures": int(sum(not r["estimator_ok"] for r in records)),
        "median_flow_px": float(np.nanmedian([r["median_flow_px"] for r in records])),
    }
    if any("far" in r for r in records):
        out["far_fraction"] = float(sum(r.get("far", 0) for r in records) / max(matches.sum(), 1.0))
    if any("median_true_error_px" in r for r in records):
        err = np.concatenate([np.asarray(r["true_error_px"], float) for r in records])
        out["median_true_error_px"] = float(np.median(err)) if err.size else float("nan")
        for k in [k for k in records[0] if k.startswith("precision_")]:
            out[k] = float(np.mean(err < float(k[len("precision_") : -2]))) if err.size else 0.0
    out["per_pair"] = [{k: v for k, v in r.items() if k not in ("sampson_px2", "true_error_px")} for r in records]
    return out


def evaluate_matchers(
    seqs_pairs: SeqPairs,
    matchers: Mapping[str, Matcher],
    estimator: str = "MAGSAC++",
    estimator_cfg: Mapping[str, Any] | None = None,
    warmup: bool = True,
    true_error_px: float = 5.0,
    far_depth_m: float = 100.0,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """Run every matcher on the same pairs and summarise matches, inliers and GT-F Sampson.

    Args:
        seqs_pairs: ``[(sequence, [(i, j), ...]), ...]``, optionally with a third element, the
            depth source of the sequence (:data:`SeqPairs`); every sequence needs ground-truth
            poses. Left images of frames ``i`` and ``j`` are matched (as loaded, grey for
            KITTI-layout grey cameras and TartanAir converted by the reader's ``load_left``).
        matchers: ``{name: matcher}`` (any :class:`~epidiff.matchers.base.Matcher`).
        estimator: estimator registry name for the inlier ratio (``"MAGSAC++"``: OpenCV USAC
            MAGSAC++ on the essential matrix with the sequence's ``K``).
        estimator_cfg: its configuration fields.
        warmup: run each matcher once on the first pair before timing (first-call overheads).
        true_error_px: threshold of the ``precision_<t>px`` summary (original pixels).
        far_depth_m: depth (metres) beyond which a match counts in ``far_fraction``.
        progress: tqdm bar over pairs.

    Returns:
        ``{name: summary}`` with ``pairs``, ``matches_per_pair`` (mean) and
        ``matches_per_pair_median``, ``inlier_ratio`` (mean over pairs of inliers / matches; 0
        for a pair without matches), ``median_gt_sampson_px2`` (median over pairs of the
        per-pair median GT-F Sampson distance, px^2, original resolution),
        ``pooled_median_gt_sampson_px2`` (median over all matches of all pairs),
        ``fraction_below_1px2``, ``seconds_per_pair`` (mean wall time of ``match``),
        ``estimator_failures``, where depth is known ``median_true_error_px``,
        ``precision_<t>px`` and ``far_fraction``, and ``per_pair`` (one dict per pair: ``seq, i, j, matches,
        seconds, median_gt_sampson_px2, mean_gt_sampson_px2, inliers, inlier_ratio,
        estimator_ok, estimator_status``).

    Raises:
        ConfigError: no pair or no matcher, or a sequence without poses.
    """
    pairs = []
    for entry in seqs_pairs:
        if not isinstance(entry, (tuple, list)) or len(entry) not in (2, 3):
            raise ConfigError(f"seqs_pairs: expected (sequence, pairs) or (sequence, pairs, depth), got {entry!r}")
        seq, ps, dfn = entry[0], entry[1], (entry[2] if len(entry) == 3 else None)
        pairs += [(seq, int(i), int(j), dfn) for i, j in ps]
    if not pairs:
        raise ConfigError("seqs_pairs: no pair to evaluate")
    if not matchers:
        raise ConfigError("matchers: expected at least one matcher")
    for seq, _, _, _ in pairs:
        if seq.T_w_c is None:
            raise ConfigError(f"{seq.root}: sequence {seq.name!r} has no ground-truth poses")
    est = make_estimator(estimator, **dict(estimator_cfg or {}))
    records: dict[str, list[dict[str, Any]]] = {name: [] for name in matchers}
    if warmup:
        seq, i, j, _ = pairs[0]
        im0, im1 = seq.load_left(i), seq.load_left(j)
        for m in matchers.values():
            m.match(im0, im1)
    for seq, i, j, dfn in tqdm(pairs, desc="matcher evaluation", disable=not progress):
        im0, im1 = seq.load_left(i), seq.load_left(j)
        depth0 = None if dfn is None else np.asarray(dfn(i), np.float64)
        for name, m in matchers.items():
            t0 = time.perf_counter()
            corr = m.match(im0, im1)
            dt = time.perf_counter() - t0
            records[name].append(_pair_record(seq, i, j, corr, dt, est, depth0, true_error_px, far_depth_m))
    return {name: summarise_pairs(recs) for name, recs in records.items()}


def transport_summary(seq: StereoSequence, pairs: Sequence[tuple[int, int]], runner: Any) -> dict[str, Any]:
    """The Sinkhorn assignment and the top-K of a Sparse Epi Matcher on pairs of one sequence.

    Args:
        seq: the sequence whose left frames are matched.
        pairs: ``[(i, j), ...]``.
        runner: a :class:`epidiff.matchers.epi.SparseEpiMatcherRunner` (its ``transport_report``).

    Returns:
        ``pairs``; ``max_sinkhorn_error`` (the largest relative row or column marginal error of
        ``P`` over the pairs), ``sinkhorn_iterations_mean`` / ``_max``, ``pairs_at_cap`` (pairs
        whose Sinkhorn stopped at ``sinkhorn_iters`` above ``sinkhorn_tol``), the range of the
        real row and column sums of ``P``, ``matches_before_top_k`` / ``matches_after_top_k``
        (mean per pair), ``top_k`` and ``per_pair`` (the reports).
    """
    if not pairs:
        raise ConfigError("transport_summary: no pair")
    mcfg = runner.model.cfg
    reps = [{"i": int(i), "j": int(j), **runner.transport_report(seq.load_left(i), seq.load_left(j))} for i, j in pairs]
    tol = mcfg.sinkhorn_tol
    iters = [r["sinkhorn_iterations"] for r in reps]
    return {
        "pairs": len(reps),
        "sinkhorn_tol": tol,
        "sinkhorn_iters_cap": int(mcfg.sinkhorn_iters),
        "max_sinkhorn_error": max(r["sinkhorn_error"] for r in reps),
        "sinkhorn_iterations_mean": float(np.mean(iters)),
        "sinkhorn_iterations_max": int(max(iters)),
        "pairs_at_cap": int(sum(tol is not None and r["sinkhorn_error"] > tol for r in reps)),
        "row_sum_range": [min(r["row_sum_min"] for r in reps), max(r["row_sum_max"] for r in reps)],
        "col_sum_range": [min(r["col_sum_min"] for r in reps), max(r["col_sum_max"] for r in reps)],
        "top_k": int(mcfg.top_k),
        "matches_before_top_k": float(np.mean([r["matches_before_top_k"] for r in reps])),
        "matches_after_top_k": float(np.mean([r["matches_after_top_k"] for r in reps])),
        "per_pair": reps,
    }
