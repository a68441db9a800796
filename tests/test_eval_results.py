"""Typed results: one row type, one serializer, the metric names defined once in the package."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from epidiff.errors import DatasetError
from epidiff.eval.results import (
    ATE,
    METRICS,
    SUMMARY,
    ResultRow,
    fmt_value,
    metric,
    read_metrics_json,
    summary_markdown,
    write_metrics_json,
)
from epidiff.eval.tables import read_paper_table, read_table_json, table_markdown, write_table
from epidiff.resources import PAPER_TABLES_CSV

ROOT = Path(__file__).resolve().parents[1]


def _row(method: str = "SIFT + RANSAC", failures: int = 1, **values) -> ResultRow:
    vals = {m.key: 0.5 + k for k, m in enumerate(METRICS)} | values
    return ResultRow(method, 9, failures, vals, seconds=1.25)


def test_a_row_reads_back_from_metrics_json_as_written(tmp_path):
    rows = [_row(), _row("SIFT + MAGSAC++", 0, **{ATE.key: float("nan")})]
    p = write_metrics_json(tmp_path / "metrics.json", rows, dataset={"frames": 10})
    back, rest = read_metrics_json(p)
    assert back == rows and rest == {"dataset": {"frames": 10}}
    assert back[1][ATE.key] is None  # NaN (not alignable) is stored as null, read as None
    assert json.loads(p.read_text())["table"][0] == rows[0].to_json()


def test_an_older_row_without_the_newer_metrics_reads_with_none(tmp_path):
    rec = {"method": "SIFT + RANSAC", "pairs": 4, "failures": 0, SUMMARY[0].key: 0.25}
    (tmp_path / "metrics.json").write_text(json.dumps({"table": [rec]}))
    (row,), _ = read_metrics_json(tmp_path / "metrics.json")
    assert row[SUMMARY[0].key] == 0.25 and row.seconds is None
    assert all(row[m.key] is None for m in METRICS if m is not SUMMARY[0])


@pytest.mark.parametrize(
    "rec, named",
    [
        ({"pairs": 1, "failures": 0}, "'method'"),
        ({"method": "A", "pairs": "9", "failures": 0}, "'pairs'"),
        ({"method": "A", "pairs": 9, "failures": -1}, "'failures'"),
        ({"method": "A", "pairs": 9, "failures": 0, ATE.key: "1.0"}, repr(ATE.key)),
    ],
)
def test_a_bad_row_names_the_file_and_the_field(tmp_path, rec, named):
    p = tmp_path / "metrics.json"
    p.write_text(json.dumps({"table": [rec]}))
    with pytest.raises(DatasetError, match=re.escape(str(p))) as e:
        read_metrics_json(p)
    assert named in str(e.value)


def test_a_file_without_a_table_is_refused(tmp_path):
    p = tmp_path / "metrics.json"
    p.write_text(json.dumps({"rows": []}))
    with pytest.raises(DatasetError, match="'table' list"):
        read_metrics_json(p)
    with pytest.raises(DatasetError, match="not found"):
        read_metrics_json(tmp_path / "missing.json")


def test_unknown_metric_and_lookup():
    with pytest.raises(ValueError, match="unknown metrics"):
        ResultRow("A", 1, 0, {"nope": 1.0})
    with pytest.raises(KeyError, match="not a metric"):
        metric("nope")
    assert metric(ATE.key) is ATE
    assert _row().get("nope", "default") == "default"


def test_a_row_that_solved_no_pair_is_blanked_but_keeps_its_counts():
    r = _row(failures=9)
    b = r.blanked()
    assert all(b[m.key] is None for m in METRICS) and (b.pairs, b.failures) == (9, 9)
    assert _row(failures=8).blanked() == _row(failures=8)


def test_the_table_files_are_written_from_the_json(tmp_path):
    """The table's .md is what its .json makes: the report and README read only the JSON."""
    paper = read_paper_table(PAPER_TABLES_CSV, "I")
    rows = [_row("Sparse Epi Matcher + RANSAC"), _row("SIFT + RANSAC", 9)]
    paths = write_table(rows, paper, tmp_path / "t", "cap")
    back, paper_back, caption = read_table_json(paths[".json"])
    assert back == rows and caption == "cap"
    assert set(paper_back) == {"Sparse Epi Matcher + RANSAC"}  # the paper's values of our rows only
    assert paths[".md"].read_text() == table_markdown(back, paper_back, caption)
    head = paths[".md"].read_text().splitlines()[2]
    assert all(f"| {m.header} |" in head for m in METRICS)


def test_summary_markdown_has_the_summary_metrics_and_failures_of_pairs():
    lines = summary_markdown([_row()], spec=".2f")
    assert lines[0] == "| row | " + " | ".join(m.header for m in SUMMARY) + " | failures |"
    cells = [c.strip() for c in lines[2].strip("|").split("|")]
    assert cells[0] == "SIFT + RANSAC" and cells[-1] == "1 / 9"
    assert cells[1:-1] == [fmt_value(_row()[m.key], ".2f") for m in SUMMARY]
    assert fmt_value(None) == "-" and fmt_value(math.nan) == "-" and fmt_value(3) == "3"


def test_each_metric_key_and_header_is_written_once_in_the_package():
    """A metric's key and header are string literals only in epidiff.eval.results (and the
    paper's CSV header, which is data): changing ATE's name touches one line."""
    sources = {p: p.read_text() for p in [*(ROOT / "src").rglob("*.py"), *(ROOT / "scripts").rglob("*.py")]}
    for nb in (ROOT / "notebooks").glob("*.ipynb"):
        cells = json.loads(nb.read_text())["cells"]
        sources[nb] = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    for m in METRICS:
        for text in (m.key, m.header):
            literal = re.compile(r"""["']""" + re.escape(text) + r"""["']""")
            where = [p.relative_to(ROOT).as_posix() for p, s in sources.items() if literal.search(s)]
            assert where == ["src/epidiff/eval/results.py"], (text, where)
