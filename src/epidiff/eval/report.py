"""One evaluation notebook run end to end: rows -> metrics.json, trajectories, table files.

Used by notebooks 05 (Table I) and 06 (Table II) so both are the same code.
"""

from __future__ import annotations

import math
import platform
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from ..data.types import StereoSequence
from ..devices import cpu_description
from ..errors import ConfigError
from . import parts as parts_mod
from .compare import refiner_effect, repeated_runs
from .methods import REFERENCE_ROWS, REFINERS
from .params import TABLES
from .pipeline import EvalConfig, evaluate_sequence, per_pair_table, table_rows, write_trajectories
from .results import write_metrics_json
from .tables import read_paper_table, write_table


def resolve_methods(methods: str | Sequence[str], table: str) -> tuple[list[str], list[str]]:
    """The rows to run and the table rows this library version cannot build yet.

    ``"all"`` means every row of the table plus the classical reference rows; rows whose parts do
    not exist yet are returned separately (and reported in metrics.json), never silently dropped.
    An explicitly requested row that cannot be built raises ConfigError.
    """
    if isinstance(methods, str):
        if methods.strip().lower() == "all":
            return parts_mod.split_available(list(TABLES[table]) + list(REFERENCE_ROWS))
        methods = [m.strip() for m in methods.split(";") if m.strip()]
    methods = list(methods)
    if not methods:
        raise ConfigError("methods: empty; give 'all' or a list of row names")
    ok, missing = parts_mod.split_available(methods)
    if missing:
        raise ConfigError(f"methods: this version cannot build {missing} (parts not implemented)")
    return ok, []


def _finite_or_none(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _final(p: str | Path, out: Path, final_dir: str | Path | None) -> Path:
    """``p`` as it will be named after the commit: under ``final_dir`` where it lies under ``out``."""
    p = Path(p)
    if final_dir is None:
        return p
    try:
        return Path(final_dir) / p.resolve().relative_to(out.resolve())
    except ValueError:
        return p


def run_evaluation(
    seq: StereoSequence,
    table: str,
    methods: str | Sequence[str],
    parts_cfg: parts_mod.PartsConfig,
    eval_cfg: EvalConfig,
    depth,
    out_dir: str | Path,
    paper_csv: str | Path,
    table_out: str | Path,
    caption: str,
    dataset_info: dict,
    final_dir: str | Path | None = None,
) -> dict:
    """Evaluate, then write ``out_dir/metrics.json``, ``out_dir/trajectories/`` and the table files.

    Args:
        final_dir: where ``out_dir`` will be once the run is committed (``out_dir`` being the
            temporary folder of :func:`epidiff.io.run_folders.run_folder`): the file paths recorded in
            metrics.json that lie under ``out_dir`` name that final location. None: ``out_dir``.

    Returns:
        The metrics.json content, its ``"table"`` as :class:`~epidiff.eval.results.ResultRow`
        objects (plus ``"results"``: the :class:`RowResult` objects, and ``"T_gt"``, not saved).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, missing = resolve_methods(methods, table)
    t0 = time.perf_counter()
    p = parts_mod.Parts(parts_cfg)
    results = evaluate_sequence(seq, rows, p.matcher, p.refiner, p.estimator, depth, eval_cfg)
    wall = time.perf_counter() - t0
    frames = [0] + [pr.j for pr in results[0].pairs] if results else [0]
    T_gt = seq.T_w_c[frames]
    write_trajectories(results, T_gt, seq.times[frames], out / "trajectories")
    table_recs = [r.blanked() for r in table_rows(results)]  # no solved pair: '-' throughout
    paper = read_paper_table(paper_csv, table)
    table_paths = write_table(table_recs, paper, table_out, caption)
    n_pairs = len(results[0].pairs) if results else 0
    sections = {
        "not_implemented": missing,
        "dataset": dataset_info
        | {"frames": len(frames), "pairs": n_pairs, "stride": eval_cfg.stride, "scale": eval_cfg.scale},
        "timing": {
            "wall_s": wall,
            "pairs_per_s_all_rows": n_pairs / wall if wall > 0 else None,
            "per_row_s": {r.spec.name: r.seconds for r in results},
            "machine": platform.processor() or platform.machine(),
            "cpu": cpu_description(),
        },
        "per_pair": [{k: _finite_or_none(v) for k, v in rec.items()} for rec in per_pair_table(results)],
        "files": {k: str(_final(v, out, final_dir)) for k, v in table_paths.items()},
        # each "M + DDPM + E" (and "M + Consensus + E") row beside its "M + E" row on the same pairs
        "refiner_effect": {ref: refiner_effect(results, T_gt, ref) for ref in REFINERS},
        # eval_cfg.repeats > 1: the rows of an estimator that cannot be seeded, per run, and the
        # refiner effect on them averaged over the runs (None when nothing was repeated)
        "repeats": repeated_runs(results, T_gt),
        # parts_cfg.refiner_guard: per refiner, the pairs it refined and those that kept their
        # raw matches (epidiff.refiners.guard; empty without a guard)
        "refiner_guard": {name: g.report() for name, g in p.guarded.items()},
    }
    write_metrics_json(out / "metrics.json", table_recs, **sections)
    metrics = {"table": table_recs, **sections, "results": results}
    metrics["T_gt"] = np.linalg.inv(T_gt[0]) @ T_gt
    return metrics
