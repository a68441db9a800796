"""The README speaks to users: short, its result and speed tables generated from the suite's own
output files, and README / docs free of development history and machine paths."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from epidiff.plotting.readme import render_blocks, results_block, update_readme

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: what a development diary looks like: sessions, issues, work rounds, dates of runs, machine
#: loads, and paths of the machine that wrote it or outside the repository
HISTORY = re.compile(
    r"[Ss]ession \d|\b[Ii]ssue #?\d|\b[Rr]ound \d|\b20\d\d-\d\d-\d\d\b|load average|/work/|/root/|"
    r"/home/|\.\./shared|SPEC\.md"
)


def test_readme_is_short():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 250


def test_readme_generated_blocks_match_their_sources():
    text = (ROOT / "README.md").read_text()
    blocks = render_blocks(ROOT)
    assert "results" in blocks
    for name in blocks:
        assert f"<!-- BEGIN generated: {name}" in text, name
    assert update_readme(text, blocks) == text, "README.md is out of date: run python -m epidiff.plotting.readme"


def test_results_block_reads_every_row_of_both_tables():
    from epidiff.eval.tables import read_table_json

    block = results_block(ROOT / "figures")
    assert "**Table I (KITTI)**" in block and "**Table II (TartanAir)**" in block
    for stem in ("table1_kitti", "table2_tartanair"):
        rows, _, _ = read_table_json(ROOT / "figures" / f"{stem}.json")
        for r in rows:
            assert f"| {r.method} |" in block and f"| {r.failures} / {r.pairs} |" in block


def test_results_block_needs_no_markdown(tmp_path):
    """The README's results come from the tables' JSON alone: no REPORT.md, no table .md beside it."""
    import shutil

    for stem in ("table1_kitti", "table2_tartanair"):
        shutil.copy(ROOT / "figures" / f"{stem}.json", tmp_path)
    assert results_block(tmp_path) == results_block(ROOT / "figures")


def test_committed_tables_are_what_their_json_makes(tmp_path):
    """figures/table*.{csv,md,tex} are written from figures/table*.json: rewriting them from the
    JSON gives the committed files byte for byte."""
    from epidiff.eval.tables import read_table_json, write_table

    for stem in ("table1_kitti", "table2_tartanair"):
        rows, paper, caption = read_table_json(ROOT / "figures" / f"{stem}.json")
        paths = write_table(rows, paper, tmp_path / stem, caption)
        for suffix, p in paths.items():
            assert p.read_bytes() == (ROOT / "figures" / f"{stem}{suffix}").read_bytes(), p.name


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_docs_hold_no_development_history(path):
    hits = [f"{k + 1}: {ln.strip()}" for k, ln in enumerate(path.read_text().splitlines()) if HISTORY.search(ln)]
    assert not hits, hits


def test_licence_and_citation():
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    assert "preferred-citation" in (ROOT / "CITATION.cff").read_text()


def test_readme_names_the_paper_profile_fine_tune_frames():
    """The paper profile's TartanAir fine-tune frames, as the README's "Real KITTI and TartanAir"
    steps state them, are those of `params/paper/04.yaml`."""
    import yaml

    frames = yaml.safe_load((ROOT / "params" / "paper" / "04.yaml").read_text())["finetune_frames"]
    text = " ".join((ROOT / "README.md").read_text().split())
    said = re.findall(r'`finetune_frames: "([^"]*)"`', text)
    assert said == [frames], f"README.md gives the fine-tune frames {said}, params/paper/04.yaml {frames!r}"
    last = re.fullmatch(r"-(\d+):", frames)
    if last:  # a range from the end, said in words too
        assert f"the last {last.group(1)} frames of Neighbourhood" in text
