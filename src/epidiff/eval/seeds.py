"""The spread of the table rows over training seeds (``make seeds``, ``scripts/seeds.py``).

One run of the suite trains each learned stage once, from one seed; a difference between two
learned rows smaller than what another seed changes is not a result. ``make seeds`` retrains
stages 02-04 of a profile with other seeds (every other parameter as the profile's run), lets
notebooks 05 and 06 evaluate each, and this module turns the rows of every seed into one table:
per row and metric the mean, the sample standard deviation and the range. Rows that no seed can
change (the classical estimators on SIFT) come out with a spread of zero, which checks that
everything outside training is the same from one run to the next (pymagsac's MAGSAC aside: it
cannot be seeded).

The pieces here need no notebook: the parameters of a seed's run (:func:`seed_parameters`), the
spread (:func:`spread`) and its files (:func:`write_spread`).
"""

from __future__ import annotations

import copy
import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DatasetError
from ..io.atomic_files import atomic_write
from .results import SUMMARY

__all__ = [
    "SEED_METRICS",
    "TRAINING_STAGES",
    "read_spread",
    "seed_parameters",
    "spread",
    "spread_markdown",
    "write_spread",
]

#: The notebooks whose ``seed`` a seed's run changes (the training stages).
TRAINING_STAGES = ("02", "03", "04")
#: The metrics whose spread is reported (metrics.json keys of a table row): the summary metrics and
#: the failures.
SEED_METRICS: tuple[str, ...] = (*(m.key for m in SUMMARY), "failures")
_HEADERS = (*(m.header for m in SUMMARY), "failures")


def _moved(value: Any, old: str, new: str) -> Any:
    """Every string of ``value`` under ``old/`` moved under ``new/``."""
    if isinstance(value, dict):
        return {k: _moved(v, old, new) for k, v in value.items()}
    if isinstance(value, list):
        return [_moved(v, old, new) for v in value]
    if isinstance(value, str) and value.startswith(old + "/"):
        return new + value[len(old) :]
    return value


def seed_parameters(
    base: Mapping[str, Mapping[str, Any]], seed: int, base_prefix: str, prefix: str
) -> dict[str, dict[str, Any]]:
    """The parameters of every notebook of ``base`` for a run trained from ``seed``.

    Args:
        base: ``{NN: parameters}`` of the profile's run, complete (cell and profile merged), for
            the training stages and the evaluations.
        seed: the seed of the training stages (:data:`TRAINING_STAGES`); the evaluations keep
            theirs (no row draws from it).
        base_prefix: where the profile's run writes (``outputs/default``); prefix: where this
            seed's run writes. Every output and checkpoint path under ``base_prefix`` moves
            there; caches and data outside it stay shared.

    Raises:
        ConfigError: ``base`` lacks a training stage, or a training stage has no ``seed``.
    """
    missing = [nb for nb in TRAINING_STAGES if nb not in base]
    if missing:
        raise ConfigError(f"seed_parameters: no parameters of training notebook(s) {missing}")
    if base_prefix.rstrip("/") == prefix.rstrip("/"):
        raise ConfigError(f"seed_parameters: the seed's run must write elsewhere than {base_prefix!r}")
    out = {}
    for nb, params in base.items():
        p = _moved(copy.deepcopy(dict(params)), base_prefix.rstrip("/"), prefix.rstrip("/"))
        if nb in TRAINING_STAGES:
            if "seed" not in p:
                raise ConfigError(f"seed_parameters: notebook {nb} has no parameter 'seed'")
            p["seed"] = int(seed)
        out[nb] = p
    return out


def _num(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def spread(rows_by_seed: Mapping[int, Mapping[str, Mapping[str, Any]]]) -> list[dict[str, Any]]:
    """Per row and metric of :data:`SEED_METRICS`: every seed's value, mean, sd, min and max.

    Args:
        rows_by_seed: ``{seed: {row name: metrics.json table row}}`` of one evaluation; the rows
            in the order of the first seed's table.

    Returns:
        Records ``{row, metric, seeds, values, mean, sd, min, max}``; ``sd`` is the sample
        standard deviation (NaN for one seed); a value a seed's row lacks (a row that solved no
        pair) is NaN and left out of the statistics.

    Raises:
        ConfigError: no seed, or a row missing from one seed's table.
    """
    if not rows_by_seed:
        raise ConfigError("spread: no seed")
    seeds = sorted(rows_by_seed)
    names = list(next(iter(rows_by_seed.values())))
    for s in seeds:
        lost = [r for r in names if r not in rows_by_seed[s]]
        if lost:
            raise ConfigError(f"spread: seed {s} has no row(s) {lost}")
    out = []
    for row in names:
        for m in SEED_METRICS:
            vals = np.array([_num(rows_by_seed[s][row].get(m)) for s in seeds])
            ok = vals[np.isfinite(vals)]
            out.append(
                {
                    "row": row,
                    "metric": m,
                    "seeds": seeds,
                    "values": [float(v) for v in vals],
                    "mean": float(ok.mean()) if ok.size else math.nan,
                    # exactly 0 where every seed gave the same value (std's rounding leaves ~1e-17)
                    "sd": (0.0 if ok.min() == ok.max() else float(ok.std(ddof=1))) if ok.size > 1 else math.nan,
                    "min": float(ok.min()) if ok.size else math.nan,
                    "max": float(ok.max()) if ok.size else math.nan,
                }
            )
    return out


def _fmt(v: float) -> str:
    if not math.isfinite(v):
        return "-"
    return f"{v:.0f}" if float(v).is_integer() and abs(v) >= 1 else f"{v:.3g}"


def _cell(rec: Mapping[str, Any]) -> str:
    return f"{_fmt(rec['mean'])} ± {_fmt(rec['sd'])} ({_fmt(rec['min'])}-{_fmt(rec['max'])})"


def spread_markdown(tables: Mapping[str, Sequence[Mapping[str, Any]]], caption: str) -> str:
    """The caption and one Markdown table per evaluation: each row's mean ± sd (min-max) per metric."""
    lines = [caption, ""]
    for ev, recs in tables.items():
        seeds = recs[0]["seeds"] if recs else []
        lines += [f"**{ev}** (seeds {', '.join(map(str, seeds))}: mean ± sd (min-max))", ""]
        lines += ["| row | " + " | ".join(_HEADERS) + " |", "|---|" + "---|" * len(SEED_METRICS)]
        by_row: dict[str, dict[str, Mapping[str, Any]]] = {}
        for r in recs:
            by_row.setdefault(r["row"], {})[r["metric"]] = r
        for row, ms in by_row.items():
            lines.append(f"| {row} | " + " | ".join(_cell(ms[m]) for m in SEED_METRICS) + " |")
        lines.append("")
    return "\n".join(lines)


def read_spread(path: str | Path) -> tuple[str, dict[str, list[dict[str, Any]]]]:
    """``(caption, tables)`` of a ``<stem>.json`` that :func:`write_spread` wrote.

    Raises:
        DatasetError: naming the file: unreadable, not JSON, or without ``caption`` and ``tables``.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: cannot be read as the JSON of make seeds ({exc})") from None
    if (
        not isinstance(data, dict)
        or not isinstance(data.get("caption"), str)
        or not isinstance(data.get("tables"), dict)
    ):
        raise DatasetError(f"{path}: expected the JSON of make seeds, a mapping with 'caption' and 'tables'")
    return data["caption"], data["tables"]


def write_spread(tables: Mapping[str, Sequence[Mapping[str, Any]]], stem: str | Path, caption: str) -> dict[str, Path]:
    """Write ``<stem>.json`` (every record), ``<stem>.csv`` and ``<stem>.md`` (:func:`spread_markdown`).

    Args:
        tables: ``{evaluation: records of} :func:`spread`}``; stem: the files' path without suffix;
        caption: the Markdown's first paragraph (what was run, by which command).
    """
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(stem.with_suffix(".json")) as fh:
        json.dump({"caption": caption, "tables": {k: list(v) for k, v in tables.items()}}, fh, indent=1)
    fields = ["evaluation", "row", "metric", "seeds", "values", "mean", "sd", "min", "max"]
    with atomic_write(stem.with_suffix(".csv")) as fh:
        w = csv.DictWriter(fh, fieldnames=fields, lineterminator="\n")
        w.writeheader()
        for ev, recs in tables.items():
            for r in recs:
                w.writerow(
                    {
                        **r,
                        "evaluation": ev,
                        "seeds": " ".join(map(str, r["seeds"])),
                        "values": " ".join(_fmt(v) for v in r["values"]),
                    }
                )
    with atomic_write(stem.with_suffix(".md")) as fh:
        fh.write(spread_markdown(tables, caption))
    return {s: stem.with_suffix(s) for s in (".json", ".csv", ".md")}
