"""Held-out evaluation of a keypoint refiner (notebook 03): ground-truth-F Sampson per pair,
before and after refinement, on pairs of a sequence never used in training."""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np
from tqdm.auto import tqdm

from ..data.types import StereoSequence
from ..geometry.epipolar import sampson_distance
from .datacheck import gt_fundamental


def refinement_per_pair(
    seq: StereoSequence,
    pairs: Sequence[tuple[int, int]],
    matcher,
    refiner,
    noise_px: float = 0.0,
    seed: int = 0,
    progress: bool = True,
    max_corr: int | None = None,
) -> list[dict]:
    """Per pair: mean and median GT-F Sampson (px^2, original pixels) of the matcher's
    correspondences (plus optional isotropic noise of ``noise_px``, the paper's noise model)
    and of the same after ``refiner.refine``. ``max_corr``: keep the best that many by score
    first (as the training pairs do); ``None`` keeps all.

    Returns:
        One dict per pair with ``i, j, n, initial_sampson_px2, refined_sampson_px2,
        initial_median_px2, refined_median_px2, refine_seconds`` and the keypoints
        (``x0, x1, x0_refined, x1_refined`` as lists) for the realignment figure.
    """
    rng = np.random.default_rng(seed)
    rows = []
    for i, j in tqdm(list(pairs), desc=f"{seq.name}: refinement", disable=not progress):
        img0, img1 = seq.load_left(i), seq.load_left(j)
        corr = matcher.match(img0, img1)
        if max_corr is not None and len(corr) > max_corr:
            corr = corr.subset(np.argsort(-corr.scores, kind="stable")[:max_corr])
        if noise_px > 0:
            corr = type(corr)(
                x0=corr.x0 + rng.normal(0, noise_px, corr.x0.shape),
                x1=corr.x1 + rng.normal(0, noise_px, corr.x1.shape),
                scores=corr.scores,
            )
        F = gt_fundamental(seq, i, j)
        t0 = time.perf_counter()
        ref = refiner.refine(img0, img1, corr, seq.K)
        dt = time.perf_counter() - t0
        d0 = sampson_distance(corr.x0, corr.x1, F)
        d1 = sampson_distance(ref.x0, ref.x1, F)
        rows.append(
            {
                "i": i,
                "j": j,
                "n": len(corr),
                "initial_sampson_px2": float(np.mean(d0)) if len(d0) else float("nan"),
                "refined_sampson_px2": float(np.mean(d1)) if len(d1) else float("nan"),
                "initial_median_px2": float(np.median(d0)) if len(d0) else float("nan"),
                "refined_median_px2": float(np.median(d1)) if len(d1) else float("nan"),
                "refine_seconds": dt,
                "x0": corr.x0.tolist(),
                "x1": corr.x1.tolist(),
                "x0_refined": ref.x0.tolist(),
                "x1_refined": ref.x1.tolist(),
            }
        )
    return rows


def summarise_refinement(rows: Sequence[dict]) -> dict:
    """Mean over pairs and the relative reduction of the mean GT-F Sampson distance; the same
    for the per-pair medians (``median_*``), which gross outliers do not dominate."""
    ini = np.array([r["initial_sampson_px2"] for r in rows], float)
    ref = np.array([r["refined_sampson_px2"] for r in rows], float)
    ok = np.isfinite(ini) & np.isfinite(ref)
    mi, mr = float(ini[ok].mean()), float(ref[ok].mean())
    med_i = float(np.mean([r["initial_median_px2"] for r, k in zip(rows, ok) if k]))
    med_r = float(np.mean([r["refined_median_px2"] for r, k in zip(rows, ok) if k]))
    return {
        "pairs": int(ok.sum()),
        "mean_initial_sampson_px2": mi,
        "mean_refined_sampson_px2": mr,
        "reduction_pct": 100.0 * (1.0 - mr / mi) if mi > 0 else float("nan"),
        "pairs_improved": int(np.sum(ref[ok] < ini[ok])),
        "median_initial_sampson_px2": med_i,
        "median_refined_sampson_px2": med_r,
        "median_reduction_pct": 100.0 * (1.0 - med_r / med_i) if med_i > 0 else float("nan"),
    }
