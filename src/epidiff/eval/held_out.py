"""The held-out evaluations of the training notebooks, each on a sequence no stage trained on.

- :func:`compare_matchers` (notebook 02): the trained Stage-1 matcher beside its untrained self
  and the reference matchers (matches, MAGSAC++ inliers, ground-truth-F Sampson, the error
  against the true position where depth is known), its Sinkhorn marginals and top-K, and the
  collapse check (:mod:`epidiff.eval.collapse`).
- :func:`compare_refiners` (notebook 03): ground-truth-F Sampson before and after the trained
  refiner and after its non-learned prior alone, on the training matcher's matches and on
  other matchers'.
- :func:`compare_estimators` (notebook 04): every Stage-3 estimator on the same held-out
  correspondences, at the oracle scale.

Each returns what the notebook prints (``lines``) and what its ``metrics.json`` records
(``to_json``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..data.types import StereoSequence
from .collapse import stage1_collapse, uniform_assignment_sampson_px2
from .matcher_eval import evaluate_matchers, transport_summary
from .parts import Parts
from .pipeline import EvalConfig, evaluate_sequence, table_rows
from .refine_eval import refinement_per_pair, summarise_refinement
from .results import ResultRow

__all__ = [
    "MatcherHeldOut",
    "RefinerHeldOut",
    "HELD_OUT_ESTIMATORS",
    "compare_matchers",
    "compare_refiners",
    "compare_estimators",
]

Pairs = Sequence[tuple[int, int]]


@dataclass(frozen=True)
class MatcherHeldOut:
    """What :func:`compare_matchers` measured.

    Attributes:
        sequence: the held-out sequence.
        pairs: its evaluated pairs ``(i, j)``.
        baseline: their frame gap.
        matchers: ``{name: summary}`` of :func:`~epidiff.eval.matcher_eval.evaluate_matchers`.
        transport: ``{name: summary}`` of :func:`~epidiff.eval.matcher_eval.transport_summary`
            for the learned matchers.
        collapse_warning: the collapse check's finding, None when nothing fired.
    """

    sequence: StereoSequence
    pairs: list[tuple[int, int]]
    baseline: int
    matchers: dict[str, dict[str, Any]]
    transport: dict[str, dict[str, Any]]
    collapse_warning: str | None

    def lines(self) -> list[str]:
        """The comparison, the Sinkhorn and top-K figures and the collapse verdict, as text."""
        s = self.sequence
        out = [f"held-out {s.name} ({s.root}), {len(self.pairs)} pairs, baseline {self.baseline}:"]
        for name, r in self.matchers.items():
            out.append(
                f"  {name:32s} matches/pair {r['matches_per_pair']:7.1f}  "
                f"inlier ratio {r['inlier_ratio']:.3f}  "
                f"median GT-F Sampson {r['median_gt_sampson_px2']:.4g} px^2  "
                f"median flow {r['median_flow_px']:.3g} px  "
                f"true error {r.get('median_true_error_px', math.nan):.3g} px  "
                f"far {r.get('far_fraction', math.nan):.2f}  "
                f"{1000 * r['seconds_per_pair']:.0f} ms/pair"
            )
        for name, r in self.transport.items():
            out.append(
                f"  {name:32s} Sinkhorn max marginal error {r['max_sinkhorn_error']:.2g} "
                f"(tol {r['sinkhorn_tol']}), iterations mean {r['sinkhorn_iterations_mean']:.0f} "
                f"max {r['sinkhorn_iterations_max']}, {r['pairs_at_cap']} pairs at the cap; "
                f"matches before top-K {r['matches_before_top_k']:.1f}, "
                f"after (K={r['top_k']}) {r['matches_after_top_k']:.1f}"
            )
        out.append(
            "WARNING: " + self.collapse_warning
            if self.collapse_warning
            else "Stage-1 collapse check: no collapse (matches per pair, failures, flow against SIFT, "
            "Sampson against a uniform assignment)"
        )
        return out

    def to_json(self, estimator: str = "MAGSAC++") -> dict[str, Any]:
        """``held_out`` and ``transport`` of notebook 02's ``metrics.json``."""
        s = self.sequence
        held = {
            "sequence": s.name,
            "root": str(s.root),
            "pairs": [list(p) for p in self.pairs],
            "baseline": int(self.baseline),
            "estimator": estimator,
            "image_size": list(s.image_size),
            "matchers": self.matchers,
            "collapse_warning": self.collapse_warning,
        }
        return {"held_out": held, "transport": self.transport}


def compare_matchers(
    sequence: StereoSequence,
    pairs: Pairs,
    depth: Callable[[int], np.ndarray] | None,
    matchers: Mapping[str, Any],
    *,
    baseline: int,
    grid_hw: tuple[int, int],
    supervised_weight: float,
    learned: Sequence[str] = ("Sparse Epi Matcher", "Sparse Epi Matcher (untrained)"),
    reference: str = "SIFT",
) -> MatcherHeldOut:
    """Every matcher on the same held-out pairs (MAGSAC++ for the inliers), the Sinkhorn and
    top-K of the ``learned`` ones, and the collapse check of the first of them against
    ``reference``; a collapse is also raised as a ``UserWarning``.

    Args:
        sequence, pairs: the held-out sequence and its pairs ``(i, j)``.
        depth: the sequence's depth (frame -> metres), None where it has none.
        matchers: ``{name: matcher}``, with every name of ``learned`` and ``reference``.
        baseline: the pairs' frame gap (recorded).
        grid_hw: the learned matcher's token grid (the uniform assignment of the collapse check).
        supervised_weight: its training's ``supervised_weight`` (chooses the collapse advice).
        learned: the Sparse Epi Matchers among ``matchers``, the trained one first.
        reference: the matcher the collapse check compares the flow with.
    """
    pairs = [tuple(map(int, p)) for p in pairs]
    held = evaluate_matchers([(sequence, pairs, depth)], matchers, estimator="MAGSAC++")
    transport = {name: transport_summary(sequence, pairs, matchers[name]) for name in learned}
    uniform = uniform_assignment_sampson_px2(sequence, pairs, grid_hw)
    collapse = stage1_collapse(
        held[learned[0]], held[reference], supervised_weight=float(supervised_weight), uniform_sampson_px2=uniform
    )
    if collapse:
        warnings.warn(collapse, stacklevel=2)
    return MatcherHeldOut(sequence, pairs, int(baseline), held, transport, collapse)


def _without_keypoints(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if not k.startswith("x")} for r in rows]


@dataclass(frozen=True)
class RefinerHeldOut:
    """What :func:`compare_refiners` measured.

    Attributes:
        sequence: the held-out sequence.
        matcher: the matcher the refiner trained on.
        noise_px: the noise added to the matches before refinement.
        rows: :func:`~epidiff.eval.refine_eval.refinement_per_pair` of the trained refiner on
            ``matcher``'s matches (with the keypoints, for the realignment figure).
        summary: their :func:`~epidiff.eval.refine_eval.summarise_refinement`.
        prior: the same summary of the refiner's non-learned prior alone.
        others: per other matcher, the refiner's summary, ``prior`` and ``per_pair``.
    """

    sequence: StereoSequence
    matcher: str
    noise_px: float
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    prior: dict[str, Any]
    others: dict[str, dict[str, Any]]

    @property
    def initial(self) -> np.ndarray:
        """Mean GT-F Sampson (px^2) per pair of the matches before refinement."""
        return np.array([r["initial_sampson_px2"] for r in self.rows])

    @property
    def refined(self) -> np.ndarray:
        """The same after refinement."""
        return np.array([r["refined_sampson_px2"] for r in self.rows])

    def lines(self) -> list[str]:
        """The held-out means and medians, before and after, and the prior's, as text."""
        s, c = self.summary, self.prior
        out = [
            f"held-out {self.sequence.name}: mean GT-F Sampson {s['mean_initial_sampson_px2']:.4g} -> "
            f"{s['mean_refined_sampson_px2']:.4g} px^2 ({s['reduction_pct']:.1f} % lower), "
            f"{s['pairs_improved']}/{s['pairs']} pairs improved; per-pair median "
            f"{s['median_initial_sampson_px2']:.4g} -> {s['median_refined_sampson_px2']:.4g} px^2 "
            f"({s['median_reduction_pct']:.1f} % lower); Consensus alone "
            f"{c['mean_refined_sampson_px2']:.4g} px^2 ({c['reduction_pct']:.1f} % lower)"
        ]
        for name, o in self.others.items():
            out.append(
                f"  same refiner on {name} matches: {o['mean_initial_sampson_px2']:.4g} -> "
                f"{o['mean_refined_sampson_px2']:.4g} px^2 ({o['reduction_pct']:.1f} % lower), "
                f"{o['pairs_improved']}/{o['pairs']} pairs improved; "
                f"Consensus alone {o['consensus']['reduction_pct']:.1f} % lower"
            )
        return out

    def to_json(self) -> dict[str, Any]:
        """``held_out``, the per-pair Sampson before and after, and ``held_out_other_matchers``
        of notebook 03's ``metrics.json``."""
        held = {
            "sequence": self.sequence.name,
            "root": str(self.sequence.root),
            "noise_px": float(self.noise_px),
            **self.summary,
            "consensus": self.prior,
            "per_pair": _without_keypoints(self.rows),
        }
        return {
            "held_out": held,
            "initial_sampson_px2": self.initial.tolist(),
            "refined_sampson_px2": self.refined.tolist(),
            "held_out_other_matchers": self.others,
        }


def compare_refiners(
    sequence: StereoSequence,
    pairs: Pairs,
    matchers: Mapping[str, Any],
    refiner: Callable[[], Any],
    prior: Callable[[], Any],
    *,
    noise_px: float,
    seed: int,
    max_corr: int | None,
) -> RefinerHeldOut:
    """The trained refiner and its prior alone on the held-out matches of every matcher.

    Args:
        sequence, pairs: the held-out sequence and its pairs ``(i, j)``.
        matchers: ``{name: matcher}``, the matcher the refiner trained on first: its matches
            are all kept, as the evaluation rows see them; the others' are cut to their best
            ``max_corr`` by score, the size of a training pair (SIFT gives thousands).
        refiner: returns the trained refiner (a fresh one, seeded alike, per matcher).
        prior: returns the refiner's non-learned prior (the Consensus refiner).
        noise_px: isotropic noise added to the matches before refinement (px).
        seed: the noise's seed.
        max_corr: the cut of the other matchers' matches (None: none).
    """
    kw = dict(noise_px=float(noise_px), seed=int(seed))
    runs = {}  # name -> (the refiner's rows, the prior's summary)
    for k, (name, matcher) in enumerate(matchers.items()):
        cut = None if k == 0 else max_corr
        rows = refinement_per_pair(sequence, pairs, matcher, refiner(), **kw, max_corr=cut)
        runs[name] = (
            rows,
            summarise_refinement(refinement_per_pair(sequence, pairs, matcher, prior(), **kw, max_corr=cut)),
        )
    (first, (rows, prior_summary)), *rest = runs.items()
    others = {
        name: {**summarise_refinement(o_rows), "consensus": o_prior, "per_pair": _without_keypoints(o_rows)}
        for name, (o_rows, o_prior) in rest
    }
    return RefinerHeldOut(sequence, first, float(noise_px), rows, summarise_refinement(rows), prior_summary, others)


#: The estimators notebook 04 compares on the held-out correspondences.
HELD_OUT_ESTIMATORS = ("8-point", "RANSAC", "MAGSAC++", "DSAC", "DFM", "GraphDiffSVD")


def compare_estimators(
    sequence: StereoSequence, depth: Callable[[int], np.ndarray] | None, parts: Parts, matcher: str, refined: bool
) -> list[ResultRow]:
    """Every estimator of :data:`HELD_OUT_ESTIMATORS` on the correspondences the learned ones
    trained on (``matcher``, DDPM-refined where ``refined``), consecutive pairs, oracle scale."""
    stem = f"{matcher} + DDPM" if refined else matcher
    rows = [f"{stem} + {e}" for e in HELD_OUT_ESTIMATORS]
    held = evaluate_sequence(
        sequence, rows, parts.matcher, parts.refiner, parts.estimator, depth, EvalConfig(scale="oracle")
    )
    return table_rows(held)
