"""Tables I and II as CSV, Markdown, LaTeX and JSON, our values beside the paper's (docs/CONVENTIONS.md).

The columns are the metrics of :mod:`epidiff.eval.results`; the ``.json`` file holds the rows
(:func:`~epidiff.eval.results.write_metrics_json`), the caption and the paper's values, and is
what the report and the README are written from (:func:`read_table_json`, :func:`table_markdown`).
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..errors import DatasetError
from ..io.atomic_files import atomic_write
from .results import COUNTS, METRICS, PAPER_METRICS, ResultRow, fmt_value, read_metrics_json, write_metrics_json

TABLE_IDS = {"I": "I_kitti_seq09_first100", "II": "II_tartanair_neighbourhood_100"}

Paper = Mapping[str, Mapping[str, float]]


def as_row(row: ResultRow | Mapping[str, Any]) -> ResultRow:
    """``row`` as a :class:`~epidiff.eval.results.ResultRow` (a mapping read as a metrics.json row)."""
    return row if isinstance(row, ResultRow) else ResultRow.from_json(row, "table row")


def read_paper_table(path: str | Path, table: str) -> dict[str, dict[str, float]]:
    """The paper's rows of one table from ``paper_tables.csv``.

    Args:
        path: the CSV (columns ``table``, ``method`` and the ``paper`` column of each metric of
            :data:`~epidiff.eval.results.PAPER_METRICS`).
        table: ``"I"``, ``"II"`` or the full table id.

    Returns:
        ``{method: {column: value}}`` in the paper's units.
    """
    path = Path(path)
    table_id = TABLE_IDS.get(table, table)
    if not path.is_file():
        raise DatasetError(f"{path}: paper table CSV not found")
    rows: dict[str, dict[str, float]] = {}
    with path.open(newline="") as fh:
        for rec in csv.DictReader(fh):
            if rec.get("table") == table_id:
                rows[rec["method"]] = {k: float(v) for k, v in rec.items() if k not in ("table", "method")}
    if not rows:
        raise DatasetError(f"{path}: no rows for table {table_id!r}")
    return rows


def merge_with_paper(rows: Sequence[ResultRow | Mapping], paper: Paper) -> list[dict]:
    """One record per row: our columns, ``paper_<key>`` and ``diff_<key>`` (ours - paper).

    Rows the paper does not have (reference rows) get ``None`` in the paper and diff columns; a
    row that solved no pair gets ``None`` in every metric (:meth:`ResultRow.blanked`).
    """
    out = []
    for r in rows:
        row = as_row(r).blanked()
        rec: dict[str, Any] = row.to_json()
        p = paper.get(row.method)
        for m in PAPER_METRICS:
            pv = None if p is None else p[m.paper]
            ours = rec[m.key]
            rec[f"paper_{m.key}"] = pv
            rec[f"diff_{m.key}"] = None if pv is None or ours is None else ours - pv
        out.append(rec)
    return out


def table_markdown(rows: Sequence[ResultRow | Mapping], paper: Paper, caption: str) -> str:
    """The Markdown table: caption, then per row each metric as ``ours / paper (ours - paper)``."""
    head = ["Method", *[m.header for m in METRICS], *COUNTS]
    md = [
        f"**{caption}** Each cell: ours / paper (ours - paper).",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for rec in merge_with_paper(rows, paper):
        cells = [rec["method"]]
        for m in METRICS:
            cell = fmt_value(rec[m.key])
            if rec.get(f"paper_{m.key}") is not None:
                cell += f" / {fmt_value(rec[f'paper_{m.key}'])} ({fmt_value(rec[f'diff_{m.key}'])})"
            cells.append(cell)
        cells += [fmt_value(rec[k]) for k in COUNTS]
        md.append("| " + " | ".join(cells) + " |")
    return "\n".join(md) + "\n"


def table_latex(rows: Sequence[ResultRow | Mapping], paper: Paper, caption: str) -> str:
    """The LaTeX table: ours and the paper's value of each paper metric."""
    tex = [
        "\\begin{table}[t]",
        "\\centering",
        f"\\caption{{{_tex_escape(caption)}}}",
        "\\begin{tabular}{l" + "r" * (2 * len(PAPER_METRICS)) + "}",
        "\\toprule",
        "Method & "
        + " & ".join(f"\\multicolumn{{2}}{{c}}{{{_tex_escape(m.header)}}}" for m in PAPER_METRICS)
        + " \\\\",
        " & " + " & ".join(["ours & paper"] * len(PAPER_METRICS)) + " \\\\",
        "\\midrule",
    ]
    for rec in merge_with_paper(rows, paper):
        vals = []
        for m in PAPER_METRICS:
            vals += [fmt_value(rec[m.key]), fmt_value(rec[f"paper_{m.key}"])]
        tex.append(_tex_escape(rec["method"]) + " & " + " & ".join(vals) + " \\\\")
    tex += ["\\bottomrule", "\\end{tabular}", "\\end{table}"]
    return "\n".join(tex) + "\n"


def write_table(
    rows: Sequence[ResultRow | Mapping], paper: Paper, out_prefix: str | Path, caption: str
) -> dict[str, Path]:
    """Write ``<out_prefix>.json``, then ``.csv``, ``.md`` and ``.tex`` from it (atomically).

    Args:
        rows: the table rows (:class:`~epidiff.eval.results.ResultRow`, or metrics.json rows).
        paper: :func:`read_paper_table` output.
        out_prefix: e.g. ``<out_dir>/table1_kitti``.
        caption: the table caption (dataset, frames, scale mode).

    Returns:
        The four written paths by suffix.
    """
    prefix = Path(out_prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    paths = {s: prefix.with_suffix(s) for s in (".json", ".csv", ".md", ".tex")}
    table = [as_row(r) for r in rows]
    write_metrics_json(
        paths[".json"],
        table,
        caption=caption,
        paper={r.method: dict(paper[r.method]) for r in table if r.method in paper},
    )
    table, paper, caption = read_table_json(paths[".json"])  # every file below from what the JSON holds

    keys = ["method", *[m.key for m in METRICS], *COUNTS]
    keys += [f"paper_{m.key}" for m in PAPER_METRICS] + [f"diff_{m.key}" for m in PAPER_METRICS]
    with atomic_write(paths[".csv"]) as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for rec in merge_with_paper(table, paper):
            w.writerow({k: ("" if rec.get(k) is None else rec.get(k)) for k in keys})
    with atomic_write(paths[".md"]) as fh:
        fh.write(table_markdown(table, paper, caption))
    with atomic_write(paths[".tex"]) as fh:
        fh.write(table_latex(table, paper, caption))
    return paths


def read_table_json(path: str | Path) -> tuple[list[ResultRow], dict[str, dict[str, float]], str]:
    """``(rows, paper, caption)`` of a table's ``.json`` written by :func:`write_table`.

    Raises:
        DatasetError: naming the file: not such a file (:func:`~epidiff.eval.results.read_metrics_json`),
            or no ``caption`` string / ``paper`` mapping.
    """
    rows, rest = read_metrics_json(path)
    caption, paper = rest.get("caption"), rest.get("paper")
    if not isinstance(caption, str) or not isinstance(paper, dict):
        raise DatasetError(f"{path}: a table's JSON needs a 'caption' string and a 'paper' mapping")
    return rows, paper, caption


def _tex_escape(s: str) -> str:
    return s.replace("&", "\\&").replace("%", "\\%").replace("_", "\\_").replace("^", "\\^{}").replace("+", "+")
