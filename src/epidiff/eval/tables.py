"""Tables I and II as CSV, Markdown and LaTeX, our values beside the paper's (docs/CONVENTIONS.md)."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Mapping, Sequence

from ..errors import DatasetError
from ..io.atomic import atomic_write

#: The table's columns: (metrics.json key, paper CSV column, header).
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("RRE_deg", "RRE_deg", "RRE (deg)"),
    ("RTE_m", "RTE_m", "RTE (m)"),
    ("Sampson_px2", "Sampson", "Sampson (px^2)"),
    ("ATE_m", "ATE_m", "ATE (m)"),
    ("APE_m", "APE_m", "APE (m)"),
    ("APE_R_deg", "APE_R_deg", "APE-R (deg)"),
)
EXTRA_COLUMNS: tuple[tuple[str, str], ...] = (
    ("Sampson_inliers_px2", "Sampson inliers (px^2)"),
    ("Sampson_gt_px2", "Sampson GT-F (px^2)"),
    ("t_rel_pct", "KITTI t_rel (%)"),
    ("r_rel_deg_per_100m", "KITTI r_rel (deg/100 m)"),
    ("pairs", "pairs"),
    ("failures", "failures"),
)

TABLE_IDS = {"I": "I_kitti_seq09_first100", "II": "II_tartanair_neighbourhood_100"}

#: The keys of a table row measured on solved pairs: ``None`` (shown ``-``) in a row that solved none.
METRIC_KEYS: tuple[str, ...] = tuple(c[0] for c in COLUMNS) + (
    "Sampson_inliers_px2",
    "Sampson_gt_px2",
    "t_rel_pct",
    "r_rel_deg_per_100m",
)


def blank_unsolved(row: Mapping) -> dict:
    """``row`` with every metric of :data:`METRIC_KEYS` set to ``None`` when it solved no pair.

    A row whose every pair failed has a trajectory that stands still; its APE and APE-R would
    measure only the ground truth's motion, not the method. ``pairs`` and ``failures`` stay.

    Args:
        row: a metrics.json table row (``pairs``, ``failures`` and the metric keys).
    """
    out = dict(row)
    pairs, failures = row.get("pairs"), row.get("failures")
    if isinstance(pairs, int) and pairs > 0 and failures == pairs:
        out.update({k: None for k in METRIC_KEYS if k in out})
    return out


def read_paper_table(path: str | Path, table: str) -> dict[str, dict[str, float]]:
    """The paper's rows of one table from ``paper_tables.csv``.

    Args:
        path: the CSV (columns ``table, method, RRE_deg, RTE_m, Sampson, ATE_m, APE_m, APE_R_deg``).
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


def _fmt(v: float | int | None, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}f}"


def merge_with_paper(rows: Sequence[Mapping], paper: Mapping[str, Mapping[str, float]]) -> list[dict]:
    """One record per row: our columns, ``paper_<col>`` and ``diff_<col>`` (ours - paper).

    Rows the paper does not have (reference rows) get ``None`` in the paper and diff columns; a
    row that solved no pair gets ``None`` in every metric (:func:`blank_unsolved`).
    """
    out = []
    for r in rows:
        rec = blank_unsolved(r)
        p = paper.get(r["method"])
        for key, pkey, _ in COLUMNS:
            pv = None if p is None else p[pkey]
            rec[f"paper_{key}"] = pv
            ours = rec.get(key)
            rec[f"diff_{key}"] = None if pv is None or ours is None else ours - pv
        out.append(rec)
    return out


def write_table(
    rows: Sequence[Mapping], paper: Mapping[str, Mapping[str, float]], out_prefix: str | Path, caption: str
) -> dict[str, Path]:
    """Write ``<out_prefix>.csv``, ``.md`` and ``.tex`` (atomically).

    Args:
        rows: metrics.json table rows (``method`` plus the keys of :data:`COLUMNS` and
            :data:`EXTRA_COLUMNS`).
        paper: :func:`read_paper_table` output.
        out_prefix: e.g. ``<out_dir>/table1_kitti``.
        caption: the table caption (dataset, frames, scale mode).

    Returns:
        The three written paths by suffix.
    """
    merged = merge_with_paper(rows, paper)
    prefix = Path(out_prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    keys = ["method"] + [c[0] for c in COLUMNS] + [c[0] for c in EXTRA_COLUMNS]
    keys += [f"paper_{c[0]}" for c in COLUMNS] + [f"diff_{c[0]}" for c in COLUMNS]
    paths = {s: prefix.with_suffix(s) for s in (".csv", ".md", ".tex")}

    with atomic_write(paths[".csv"]) as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for rec in merged:
            w.writerow({k: ("" if rec.get(k) is None else rec.get(k)) for k in keys})

    head = ["Method"] + [h for _, _, h in COLUMNS] + [h for _, h in EXTRA_COLUMNS]
    md = [
        f"**{caption}** Each cell: ours / paper (ours - paper).",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for rec in merged:
        cells = [rec["method"]]
        for key, _, _ in COLUMNS:
            cell = _fmt(rec.get(key))
            if rec[f"paper_{key}"] is not None:
                cell += f" / {_fmt(rec[f'paper_{key}'])} ({_fmt(rec[f'diff_{key}'])})"
            cells.append(cell)
        cells += [_fmt(rec.get(k)) for k, _ in EXTRA_COLUMNS]
        md.append("| " + " | ".join(cells) + " |")
    with atomic_write(paths[".md"]) as fh:
        fh.write("\n".join(md) + "\n")

    tex = [
        "\\begin{table}[t]",
        "\\centering",
        f"\\caption{{{_tex_escape(caption)}}}",
        "\\begin{tabular}{l" + "r" * (2 * len(COLUMNS)) + "}",
        "\\toprule",
        "Method & " + " & ".join(f"\\multicolumn{{2}}{{c}}{{{_tex_escape(h)}}}" for _, _, h in COLUMNS) + " \\\\",
        " & " + " & ".join(["ours & paper"] * len(COLUMNS)) + " \\\\",
        "\\midrule",
    ]
    for rec in merged:
        vals = []
        for key, _, _ in COLUMNS:
            vals += [_fmt(rec.get(key)), _fmt(rec[f"paper_{key}"])]
        tex.append(_tex_escape(rec["method"]) + " & " + " & ".join(vals) + " \\\\")
    tex += ["\\bottomrule", "\\end{tabular}", "\\end{table}"]
    with atomic_write(paths[".tex"]) as fh:
        fh.write("\n".join(tex) + "\n")
    return paths


def _tex_escape(s: str) -> str:
    return s.replace("&", "\\&").replace("%", "\\%").replace("_", "\\_").replace("^", "\\^{}").replace("+", "+")
