"""The ablation of the suite's departures from the paper (``make ablation``, ``scripts/ablation.py``).

``docs/DEVIATIONS.md`` lists every departure with its switch, a parameter ``NN:key.path`` of
notebook ``NN``, and the paper's value of it. The ablation starts from a base profile
(``default``) and, for each departure, builds a *variant*: the base parameters with that one
switch set back to the paper's value, the stage that reads it and every later stage retrained
into ``outputs/ablation/<variant>/`` (their checkpoint parameters pointed there), the earlier
stages' outputs reused from the base run (a switch of the evaluation, notebook 05, retrains
nothing). One more variant, ``all of them``, switches every departure at once (the paper as written, at the base profile's sizes). Each variant is
evaluated by notebook 05 on the rendered sequence of the base profile and, when given, on real
KITTI frames no stage trained on; the rows a departure affects are compared with the base.

This module holds the pieces that need no notebook: the table's rows
(:func:`read_departures`), the parameters of a variant (:func:`variant_parameters`), the rows a
stage's change affects (:func:`affected_rows`), the result table (:func:`ablation_table`,
:func:`write_ablation`, :func:`read_ablation`) and the departures table's "measured effect"
column written from it (:func:`with_measured_effects`).
"""

from __future__ import annotations

import copy
import csv
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError
from .eval.methods import TABLE_I_ROWS
from .eval.results import ATE, RRE, RTE, SAMPSON
from .io.atomic_files import atomic_write

__all__ = [
    "ALL_OF_THEM",
    "DEPARTURES_HEADING",
    "Departure",
    "STAGES",
    "EFFECT_PREFIX",
    "ablation_table",
    "affected_rows",
    "effect_text",
    "read_ablation",
    "read_departures",
    "slug",
    "variant_parameters",
    "variants",
    "with_measured_effects",
    "write_ablation",
]

DEPARTURES_HEADING = "## The departures, one switch each"
_COLUMNS = ["departure", "the paper", "parameter", "paper value", "default value", "measured effect"]
#: The training stages and the evaluation, in pipeline order (notebook numbers).
STAGES = ("02", "03", "04", "05")
#: The name of the variant that switches every departure.
ALL_OF_THEM = "all of them"
#: The table's metrics (metrics.json keys of a notebook-05 row).
METRICS = (RRE.key, RTE.key, ATE.key, SAMPSON.key, "failures")
#: The metric columns of ``ablation.csv``: the base's and the variant's value of each metric.
_METRIC_FIELDS = tuple(f"{m}{s}" for m in METRICS for s in ("_base", ""))


@dataclass(frozen=True)
class Departure:
    """One row of the departures table.

    Attributes:
        name: the departure; nb: the notebook whose parameter switches it (``"02"``);
        path: the key path inside that notebook's parameters; paper_value / default_value: as
        written in the table (YAML); note: the paper-value cell after its value (a size of an
        excerpt profile, for instance); needs: the departures this one is switched together
        with, named in that note as "switched together with A and B" (a paper value that does
        not work beside the suite's value of another switch).
    """

    name: str
    nb: str
    path: tuple[str, ...]
    paper_value: Any
    default_value: Any
    note: str = ""

    @property
    def needs(self) -> tuple[str, ...]:
        """The names after "switched together with" in the note (up to ``)``, ``;`` or ``:``)."""
        m = re.search(r"switched together with ([^);:]+)", self.note)
        return tuple(n.strip() for n in m.group(1).split(" and ")) if m else ()

    @property
    def parameter(self) -> str:
        """``NN:key.path`` as the table writes it."""
        return f"{self.nb}:{'.'.join(self.path)}"


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _code(cell: str, where: str) -> str:
    if cell.count("`") < 2:
        raise ConfigError(f"{where}: expected a `value`, got {cell!r}")
    return cell.split("`")[1]


def _table(text: str, where: str) -> tuple[str, list[str], range]:
    """``text`` split at the departures heading: what precedes it (heading included), the lines
    after it and the range of those that are the table (its first run of ``|`` lines)."""
    head, sep, rest = text.partition(f"\n{DEPARTURES_HEADING}\n")
    if not sep:
        raise ConfigError(f"{where}: no section {DEPARTURES_HEADING!r}")
    lines = rest.split("\n")
    start = next((k for k, ln in enumerate(lines) if ln.startswith("|")), len(lines))
    end = next((k for k in range(start, len(lines)) if not lines[k].startswith("|")), len(lines))
    return head + sep, lines, range(start, end)


def read_departures(path: str | Path) -> list[Departure]:
    """The rows of the table under :data:`DEPARTURES_HEADING` of ``docs/DEVIATIONS.md``.

    Raises:
        ConfigError: naming the file: no such section, a header other than the six columns,
            a row with another number of cells, a parameter not written ``NN:key.path`` or a
            value that is not YAML.
    """
    path = Path(path)
    _, lines, table = _table(path.read_text(), str(path))
    block = [lines[k] for k in table]
    if len(block) < 2 or _cells(block[0]) != _COLUMNS:
        raise ConfigError(f"{path}: the departures table must have the columns {_COLUMNS}")
    out = []
    for ln in block[2:]:
        cells = _cells(ln)
        where = f"{path}, row {cells[0]!r}"
        if len(cells) != len(_COLUMNS):
            raise ConfigError(f"{where}: {len(cells)} cells, expected {len(_COLUMNS)}")
        row = dict(zip(_COLUMNS, cells))
        nb, _, key = _code(row["parameter"], where).partition(":")
        if not (len(nb) == 2 and nb.isdigit() and key):
            raise ConfigError(f"{where}: parameter {row['parameter']!r}: expected `NN:key.path`")
        try:
            paper = yaml.safe_load(_code(row["paper value"], where))
            default = yaml.safe_load(_code(row["default value"], where))
        except yaml.YAMLError as exc:
            raise ConfigError(f"{where}: a value is not YAML ({exc})") from None
        note = row["paper value"].split("`", 2)[2].strip() if row["paper value"].count("`") >= 2 else ""
        out.append(Departure(row["departure"], nb, tuple(key.split(".")), paper, default, note.lstrip("` ")))
    return out


def variants(departures: Sequence[Departure]) -> list[tuple[str, list[Departure]]]:
    """The ablation's variants: each departure with those it is switched together with
    (:attr:`Departure.needs`), then :data:`ALL_OF_THEM`.

    Raises:
        ConfigError: a departure needs one the table does not have (both named).
    """
    by_name = {d.name: d for d in departures}
    out = []
    for d in departures:
        unknown = [n for n in d.needs if n not in by_name]
        if unknown:
            raise ConfigError(f"departure {d.name!r} is switched together with {unknown}: no such departure")
        out.append((d.name, [d, *(by_name[n] for n in d.needs)]))
    return out + [(ALL_OF_THEM, list(departures))]


def slug(name: str) -> str:
    """A folder name for a variant: ``"DSAC guarded refinement"`` -> ``"dsac-guarded-refinement"``."""
    s = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")
    return s or "variant"


def _set(params: dict, path: Sequence[str], value: Any, where: str) -> None:
    node = params
    for k, key in enumerate(path[:-1]):
        nxt = node.get(key)
        if not isinstance(nxt, dict):
            raise ConfigError(f"{where}: {'.'.join(path[: k + 1])} is not a mapping of the parameters")
        node = nxt
    node[path[-1]] = copy.deepcopy(value)


def _redirect(value: Any, old: str, new: str, stages: Sequence[str]) -> Any:
    """Every string of ``value`` under ``old`` + ``NN_`` (NN in ``stages``) moved under ``new``."""
    if isinstance(value, dict):
        return {k: _redirect(v, old, new, stages) for k, v in value.items()}
    if isinstance(value, list):
        return [_redirect(v, old, new, stages) for v in value]
    if isinstance(value, str) and any(value.startswith(f"{old}/{nb}_") for nb in stages):
        return new + value[len(old) :]
    return value


def variant_parameters(
    base: Mapping[str, dict], departures: Sequence[Departure], base_prefix: str, variant_prefix: str
) -> tuple[list[str], dict[str, dict]]:
    """The stages a variant runs and their parameters.

    Args:
        base: ``{NN: parameters}`` of stages 02-05, complete (the notebook's parameters cell
            overlaid with the profile's file), as the base run used them.
        departures: the switches set back to the paper's value.
        base_prefix: where the base run writes (``outputs/default``); variant_prefix: where
            this variant writes (``outputs/ablation/<slug>``).

    Returns:
        ``(stages, params)``: from the earliest stage a departure touches to 05, and their
        parameters, every output and checkpoint path of those stages moved from
        ``base_prefix`` to ``variant_prefix`` (paths of the earlier stages, caches and data
        stay: the variant reads the base run's outputs there).

    Raises:
        ConfigError: no departure, a departure of a notebook that is neither a training stage
            nor the evaluation, or a key path that is not inside the notebook's parameters.
    """
    if not departures:
        raise ConfigError("variant_parameters: no departure")
    for d in departures:
        if d.nb not in STAGES:
            raise ConfigError(f"{d.parameter}: the ablation switches parameters of notebooks {STAGES}")
    first = min(d.nb for d in departures)
    stages = [nb for nb in STAGES if nb >= first]
    params = {}
    for nb in stages:
        if nb not in base:
            raise ConfigError(f"variant_parameters: no base parameters of notebook {nb}")
        params[nb] = _redirect(copy.deepcopy(dict(base[nb])), base_prefix, variant_prefix, stages)
    for d in departures:
        _set(params[d.nb], d.path, d.paper_value, d.parameter)
    return stages, params


def affected_rows(departures: Sequence[Departure]) -> list[str]:
    """The Table I rows whose result a variant can change.

    A Stage-1 switch (02) changes every row of the learned matcher; Stage 2 (03) the DDPM rows
    (GraphDiffSVD trains on refined matches); in notebook 04 the DSAC and DFM settings their
    rows, a key of ``task`` that the DSAC and DFM tasks take too (the training noise and
    outliers, :func:`epidiff.train.tasks.baselines_task.baseline_params`) the rows of all
    three, and every other switch the GraphDiffSVD row (the TartanAir fine-tune only Table II:
    no row here); an evaluation switch (05) the DDPM rows.
    """
    from .train.tasks.baselines_task import GRAPH_ONLY

    stage3 = [r for r in TABLE_I_ROWS if r.endswith(("GraphDiffSVD", "DSAC")) or r == "Deep Fundamental Matrix"]
    rows: list[str] = []
    for d in departures:
        if d.nb == "02":
            sel = [r for r in TABLE_I_ROWS if "Sparse Epi Matcher" in r or r == "Deep Fundamental Matrix"]
        elif d.nb in ("03", "05"):
            sel = [r for r in TABLE_I_ROWS if "DDPM" in r]
        elif d.path[0] == "dsac_model":
            sel = [r for r in TABLE_I_ROWS if r.endswith("DSAC")]
        elif d.path[0] == "dfm_model":
            sel = ["Deep Fundamental Matrix"]
        elif d.path[0].startswith("finetune"):
            sel = []
        elif d.path[0] == "task" and len(d.path) == 2 and (d.path[1] not in GRAPH_ONLY or d.path[1] == "outlier_ratio"):
            sel = stage3
        else:
            sel = [r for r in TABLE_I_ROWS if r.endswith("GraphDiffSVD")]
        rows += [r for r in sel if r not in rows]
    return [r for r in TABLE_I_ROWS if r in rows]


def _num(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def ablation_table(
    base: Mapping[str, Mapping[str, Mapping[str, Any]]],
    variants: Sequence[tuple[str, str, Sequence[str], Mapping[str, Mapping[str, Mapping[str, Any]]]]],
) -> list[dict[str, Any]]:
    """One record per (variant, evaluation, affected row): the variant's metrics and the base's.

    Args:
        base: ``{evaluation: {row: metrics.json table row}}`` of the base run.
        variants: ``(name, parameter, rows, {evaluation: {row: table row}})`` per variant.

    Returns:
        Records with ``variant, parameter, evaluation, row``, each metric of :data:`METRICS`
        and ``<metric>_base``; a row the variant does not have gives NaN.
    """
    out = []
    for name, parameter, rows, results in variants:
        for ev, base_rows in base.items():
            for row in rows:
                rec = {"variant": name, "parameter": parameter, "evaluation": ev, "row": row}
                got = (results.get(ev) or {}).get(row) or {}
                ref = base_rows.get(row) or {}
                for m in METRICS:
                    rec[m] = _num(got.get(m))
                    rec[f"{m}_base"] = _num(ref.get(m))
                out.append(rec)
    return out


def _fmt(v: float) -> str:
    if not math.isfinite(v):
        return "-"
    return f"{v:.0f}" if float(v).is_integer() and abs(v) >= 1 else f"{v:.4g}"


def write_ablation(records: Sequence[Mapping[str, Any]], stem: str | Path, caption: str) -> dict[str, Path]:
    """Write ``<stem>.csv`` (every field) and ``<stem>.md`` (base -> variant per metric)."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    fields = ["variant", "parameter", "evaluation", "row", *_METRIC_FIELDS]
    with atomic_write(stem.with_suffix(".csv")) as fh:
        w = csv.DictWriter(fh, fieldnames=fields, lineterminator="\n")
        w.writeheader()
        for r in records:
            w.writerow({k: r.get(k) for k in fields})
    head = ["departure switched to the paper", "parameter", "evaluation", "row", *METRICS]
    lines = [caption, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in records:
        cells = [r["variant"], f"`{r['parameter']}`" if r["parameter"] else "", r["evaluation"], r["row"]]
        cells += [f"{_fmt(r[f'{m}_base'])} -> {_fmt(r[m])}" for m in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    with atomic_write(stem.with_suffix(".md")) as fh:
        fh.write("\n".join(lines) + "\n")
    return {".csv": stem.with_suffix(".csv"), ".md": stem.with_suffix(".md")}


def read_ablation(path: str | Path) -> list[dict[str, Any]]:
    """The records of a ``<stem>.csv`` of :func:`write_ablation`, the metrics as floats (NaN
    where empty).

    Raises:
        ConfigError: the file is missing or lacks a column :func:`write_ablation` writes.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: not found (run `make ablation` first)")
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    need = ["variant", "parameter", "evaluation", "row", *_METRIC_FIELDS]
    if rows and [k for k in need if k not in rows[0]]:
        raise ConfigError(f"{path}: expected the columns {need}")
    return [{k: (float(v) if v else math.nan) if k in _METRIC_FIELDS else v for k, v in r.items()} for r in rows]


#: How a "measured effect" cell written from the ablation begins.
EFFECT_PREFIX = "`make ablation`:"
#: What separates it from a measurement written by hand before, which is kept.
_EARLIER = " Earlier: "


def effect_text(records: Sequence[Mapping[str, Any]], departure: str) -> str | None:
    """The "measured effect" cell of ``departure`` from the ablation's records: per evaluation
    and affected row, RRE, ATE and failures of the suite -> switched to the paper's value; None
    where the records hold no such variant (or it affects no row)."""
    recs = [r for r in records if r["variant"] == departure]
    if not recs:
        return None
    parts = []
    for ev in dict.fromkeys(r["evaluation"] for r in recs):
        rows = [
            f"{r['row']} RRE {_fmt(r[f'{RRE.key}_base'])} -> {_fmt(r[RRE.key])} deg, ATE "
            f"{_fmt(r[f'{ATE.key}_base'])} -> {_fmt(r[ATE.key])} m, failures {_fmt(r['failures_base'])} -> "
            f"{_fmt(r['failures'])}"
            for r in recs
            if r["evaluation"] == ev
        ]
        parts.append(f"{ev}: " + "; ".join(rows))
    return f"{EFFECT_PREFIX} " + "; ".join(parts)


def with_measured_effects(text: str, records: Sequence[Mapping[str, Any]]) -> str:
    """``docs/DEVIATIONS.md``'s ``text`` with the "measured effect" of every departure the
    ablation's ``records`` hold written from them (:func:`effect_text`); a measurement written by
    hand before stays after "Earlier:", a bare "not measured" goes; a cell written from an
    earlier ablation that ``records`` no longer hold goes back to its hand-written part. Applying
    it twice gives the same text."""
    head, lines, table = _table(text, "with_measured_effects")
    col = _COLUMNS.index("measured effect")
    for k in table:
        cells = _cells(lines[k])
        if len(cells) != len(_COLUMNS):
            continue
        effect, old = effect_text(records, cells[0]), cells[col]
        if old.startswith(EFFECT_PREFIX):  # written from an ablation before: its hand-written rest
            old = old.split(_EARLIER, 1)[1] if _EARLIER in old else "not measured"
        # no longer measured by the ablation: only what was written by hand
        new = old if effect is None else effect + (f"{_EARLIER}{old}" if old != "not measured" else "")
        if new != cells[col]:
            cells[col] = new
            lines[k] = "| " + " | ".join(cells) + " |"
    return head + "\n".join(lines)
