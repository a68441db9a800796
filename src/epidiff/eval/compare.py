"""What a refiner does to the estimator rows: each ``M + R + E`` row beside its ``M + E`` row.

A table row's RRE and RTE are means over the pairs *that row* did not fail (docs/CONVENTIONS.md), so a
refiner that rescues hard pairs can raise them while every pair got better. This module puts the
two rows of one estimator on the same pairs, three ways:

- ``own``: the table's means, each row over its own successful pairs (as in the table);
- ``common``: both rows over the pairs where both succeeded;
- ``all``: both rows over every pair, a failed pair scored with the motion the row's trajectory
  used there (the previous relative motion, identity at the start: :mod:`epidiff.eval.pipeline`),
  i.e. the relative error of the trajectory each row actually reports.

plus failures and ATE. Numbers are computed from the :class:`~epidiff.eval.pipeline.RowResult`
objects of one run; nothing is re-estimated.

An estimator that cannot be seeded (pymagsac's MAGSAC) gives another table row on every run of
the same correspondences. With ``EvalConfig.repeats = R`` the pipeline draws it R times per pair;
:func:`repeated_runs` then reports each such row per run and the refiner effect averaged over the
R runs, the expectation the comparison is about.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..geometry.se3 import invert_T, relative_pose
from .methods import REFINERS, MethodSpec
from .metrics import rre_deg, rte_m
from .pipeline import RowResult, gt_relative, n_runs, rerun_results
from .results import ATE, RRE, RTE, SUMMARY

__all__ = [
    "trajectory_relative_errors",
    "refiner_effect",
    "refiner_effect_markdown",
    "repeated_runs",
    "repeats_markdown",
]


def trajectory_relative_errors(T_gt: np.ndarray, T_est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per consecutive pose pair, RRE (deg) and RTE (m) of the point transform ``X_j = R X_i + t``.

    Args:
        T_gt: ``(N, 4, 4)`` ground-truth camera-to-world poses.
        T_est: ``(N, 4, 4)`` estimated camera-to-world poses of the same frames.

    Returns:
        ``(N - 1,)`` rotation errors in degrees and ``(N - 1,)`` translation errors in metres.
    """
    T_gt, T_est = np.asarray(T_gt, np.float64), np.asarray(T_est, np.float64)
    if T_gt.shape != T_est.shape or T_gt.ndim != 3 or T_gt.shape[1:] != (4, 4):
        raise ValueError(
            f"trajectory_relative_errors: expected two (N, 4, 4) stacks, got {T_gt.shape} and {T_est.shape}"
        )
    # point transform i -> j is inv(T_i_j) with T_i_j = inv(T_w_i) T_w_j
    P_gt = invert_T(relative_pose(T_gt[:-1], T_gt[1:]))
    P_est = invert_T(relative_pose(T_est[:-1], T_est[1:]))
    return rre_deg(P_est[:, :3, :3], P_gt[:, :3, :3]), rte_m(P_est[:, :3, 3], P_gt[:, :3, 3])


def _finite(v) -> float | None:
    return float(v) if v is not None and np.isfinite(v) else None


def _mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else None


def refiner_effect(results: Sequence[RowResult], T_gt: np.ndarray, refiner: str = "DDPM") -> list[dict]:
    """One record per row ``M + refiner + E`` whose ``M + E`` row is among ``results``.

    Args:
        results: the rows of one :func:`~epidiff.eval.pipeline.evaluate_sequence` run (with their
            trajectories; ``row`` summaries give ATE).
        T_gt: ``(N, 4, 4)`` ground-truth poses of the evaluated frames (any origin).
        refiner: the refiner part whose effect is reported.

    Returns:
        Records ``{"estimator", "base", "refined", "pairs", "common_pairs", "failures",
        RRE, "RRE_common_deg", "RRE_all_deg", RTE, "RTE_common_m", "RTE_all_m", ATE}`` (the
        metrics by their :mod:`epidiff.eval.results` keys); each metric is ``[base, refined]``
        (None where undefined, e.g. no common pair).
    """
    by_parts = {(r.spec.matcher, r.spec.refiner, r.spec.estimator): r for r in results}
    gt = gt_relative(np.asarray(T_gt, np.float64))
    out = []
    for r in results:
        s: MethodSpec = r.spec
        base = by_parts.get((s.matcher, None, s.estimator))
        if s.refiner != refiner or base is None:
            continue
        if [(p.i, p.j) for p in base.pairs] != [(p.i, p.j) for p in r.pairs]:
            raise ValueError(f"refiner_effect: rows {base.spec.name!r} and {s.name!r} cover different pairs")
        ok_b = np.array([p.ok for p in base.pairs], bool)
        ok_r = np.array([p.ok for p in r.pairs], bool)
        both = ok_b & ok_r
        rec = {
            "estimator": s.estimator,
            "base": base.spec.name,
            "refined": s.name,
            "pairs": len(r.pairs),
            "common_pairs": int(both.sum()),
            "failures": [int((~ok_b).sum()), int((~ok_r).sum())],
        }
        for m, attr, common in ((RRE, "rre_deg", "RRE_common_deg"), (RTE, "rte_m", "RTE_common_m")):
            vb = np.array([getattr(p, attr) for p in base.pairs], float)
            vr = np.array([getattr(p, attr) for p in r.pairs], float)
            rec[m.key] = [_mean(vb[ok_b]), _mean(vr[ok_r])]
            rec[common] = [_mean(vb[both]), _mean(vr[both])]
        for row in (base, r):
            if row.T_w_c is None or len(row.T_w_c) != len(gt):
                raise ValueError(f"refiner_effect: row {row.spec.name!r} has no trajectory of {len(gt)} poses")
        errs = [trajectory_relative_errors(gt, row.T_w_c) for row in (base, r)]
        rec["RRE_all_deg"] = [_mean(e[0]) for e in errs]
        rec["RTE_all_m"] = [_mean(e[1]) for e in errs]
        rec[ATE.key] = [_finite((row.row or {}).get(ATE.key)) for row in (base, r)]  # None: not alignable
        out.append(rec)
    return out


def _mean_over_runs(records: Sequence[dict]) -> dict:
    """One :func:`refiner_effect` record per run of the same rows -> their mean (metrics ``[base,
    refined]`` averaged over the runs where defined), with ``runs`` and ``refined_lower``: in how
    many runs the refined row's all-pairs RRE / RTE was below the unrefined one's."""
    out = dict(records[0]) | {"runs": len(records)}
    for key, v in records[0].items():
        if isinstance(v, list):
            cols = np.array([[np.nan if x is None else x for x in r[key]] for r in records], float)
            out[key] = [_mean(cols[:, 0]), _mean(cols[:, 1])]
    out["common_pairs"] = float(np.mean([r["common_pairs"] for r in records]))
    out["refined_lower"] = {
        key: int(sum(r[key][0] is not None and r[key][1] is not None and r[key][1] < r[key][0] for r in records))
        for key in ("RRE_all_deg", "RTE_all_m")
    }
    return out


def repeated_runs(results: Sequence[RowResult], T_gt: np.ndarray) -> dict | None:
    """Every repeated (non-deterministic) row per run, and the refiner effect over the runs.

    Args:
        results: the rows of one :func:`~epidiff.eval.pipeline.evaluate_sequence` call with
            ``EvalConfig.repeats > 1``.
        T_gt: ``(N, 4, 4)`` ground-truth poses of the evaluated frames (any origin).

    Returns:
        None when nothing was repeated; else ``{"runs": R, "rows": {row: {the keys of the
        SUMMARY metrics and "failures": [one value per run]}}, "refiner_effect": {refiner: [records]}}`` where
        each record is the mean over the R runs of the :func:`refiner_effect` record of a row pair
        with a repeated row in it (plus ``runs`` and ``refined_lower``).
    """
    n = n_runs(results)
    if n == 1:
        return None
    runs = [rerun_results(results, k, T_gt) for k in range(n)]
    repeated = {r.spec.name for r in results if r.reruns}
    rows = {
        r.spec.name: {
            key: [_finite(run[idx].row[key]) for run in runs] for key in (*(m.key for m in SUMMARY), "failures")
        }
        for idx, r in enumerate(results)
        if r.reruns
    }
    effect = {}
    for ref in REFINERS:
        per_run = [
            [rec for rec in refiner_effect(run, T_gt, ref) if {rec["base"], rec["refined"]} & repeated] for run in runs
        ]
        if per_run[0]:
            effect[ref] = [_mean_over_runs([recs[k] for recs in per_run]) for k in range(len(per_run[0]))]
    return {"runs": n, "rows": rows, "refiner_effect": effect}


def _pair(v: list, digits: int) -> str:
    f = lambda x: "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"  # noqa: E731
    return f"{f(v[0])} -> {f(v[1])}"


def refiner_effect_markdown(records: Sequence[dict]) -> str:
    """A markdown table of :func:`refiner_effect` records (``base -> refined`` per cell)."""
    head = (
        "| estimator | failures | RRE own (deg) | RRE common (deg) | RRE all (deg) | RTE own (m) "
        f"| RTE common (m) | RTE all (m) | {ATE.header} | common pairs |"
    )
    lines = [head, "|" + "---|" * 10]
    for r in records:
        f = r["failures"]  # counts, or their mean over runs (repeats)
        lines.append(
            f"| {r['estimator']} | {_pair(f, 0 if isinstance(f[0], int) else 1)} | {_pair(r[RRE.key], 3)} "
            f"| {_pair(r['RRE_common_deg'], 3)} "
            f"| {_pair(r['RRE_all_deg'], 3)} | {_pair(r[RTE.key], 3)} | {_pair(r['RTE_common_m'], 3)} "
            f"| {_pair(r['RTE_all_m'], 3)} | {_pair(r[ATE.key], 2)} | {r['common_pairs']:.4g} / {r['pairs']} |"
        )
    return "\n".join(lines)


def repeats_markdown(rep: dict | None) -> str:
    """Markdown of :func:`repeated_runs`: each repeated row over the runs (mean, min .. max), then
    the refiner effect averaged over them ("" when nothing was repeated)."""
    if not rep:
        return ""

    def stat(v: list, digits: int) -> str:
        x = np.array([np.nan if a is None else a for a in v], float)
        x = x[np.isfinite(x)]
        return "-" if not len(x) else f"{x.mean():.{digits}f} ({x.min():.{digits}f} .. {x.max():.{digits}f})"

    n = rep["runs"]
    digits = {RRE: 3, RTE: 3, ATE: 2}  # per SUMMARY metric (3 for one not named here)
    head = ["row", *(m.header for m in SUMMARY), "failures"]
    lines = [
        f"Rows of an estimator that cannot be seeded, over {n} runs on the same correspondences: mean (min .. max).",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    lines += [
        "| " + " | ".join([name, *(stat(v[m.key], digits.get(m, 3)) for m in SUMMARY), stat(v["failures"], 1)]) + " |"
        for name, v in rep["rows"].items()
    ]
    for ref, recs in rep["refiner_effect"].items():
        lower = "; ".join(
            f"{r['estimator']}: RRE all lower in {r['refined_lower']['RRE_all_deg']} / {n}, "
            f"RTE all lower in {r['refined_lower']['RTE_all_m']} / {n} runs"
            for r in recs
        )
        lines += ["", f"{ref} vs no refiner, mean over the {n} runs ({lower}):", "", refiner_effect_markdown(recs)]
    return "\n".join(lines)
