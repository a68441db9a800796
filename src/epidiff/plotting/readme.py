"""The README's result and speed tables, generated from the suite's own output files.

``python -m epidiff.plotting.readme`` rewrites every block between
``<!-- BEGIN generated: NAME ... -->`` and ``<!-- END generated: NAME -->`` of ``README.md``:

- ``results``: Tables I and II, our values only, from the tables' rows in ``figures/table1_kitti.json``
  and ``figures/table2_tartanair.json`` (:func:`epidiff.eval.tables.write_table`, copied there by
  notebook 07);
- ``stages``: the per-stage time of a pair, ``figures/bench/stages/bench.json``
  (``python -m epidiff.bench``, ``make speed``);
- ``speed`` and ``epoch-times``: the GPU-check benchmark's ``results.json`` in ``figures/bench/``
  (``python -m epidiff.bench.gpu_check``), per-stage training throughput and the time of one
  epoch over the paper's training pairs.

A test checks that the committed README equals what this module makes of the committed files,
so no number in those blocks is typed by hand.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

from ..errors import DatasetError
from ..eval.results import summary_markdown
from ..eval.tables import read_table_json
from ..paths import repo_root
from .report import TABLE_STEMS, TABLE_TITLES

__all__ = [
    "results_block",
    "stages_block",
    "speed_block",
    "epoch_times_block",
    "render_blocks",
    "update_readme",
    "main",
]

BENCH_RESULTS = Path("figures") / "bench" / "gpu_check" / "results.json"
STAGES_RESULTS = Path("figures") / "bench" / "stages" / "bench.json"
_BLOCK = re.compile(
    r"(<!-- BEGIN generated: (?P<name>[\w-]+)[^>]*-->\n)(?P<body>.*?)(<!-- END generated: (?P=name) -->)", re.S
)


def results_block(figures: Path) -> str:
    """Tables I and II of the tables' JSON files in ``figures``: RRE, RTE, ATE and failures of every row (ours).

    Raises:
        DatasetError: a table's JSON is missing or malformed (naming the file).
    """
    out = []
    for key, heading in TABLE_TITLES.items():
        rows, _, _ = read_table_json(Path(figures) / f"{TABLE_STEMS[key]}.json")
        out += [f"**{heading}**", "", *summary_markdown(rows), ""]
    return "\n".join(out)


def _bench(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: cannot read the benchmark results ({e}); run `make bench`") from e


def _fmt(v: Any, nd: int = 2) -> str:
    return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def _machine(res: dict[str, Any]) -> str:
    m = res.get("machine", {})
    return f"{m.get('device_name', m.get('device', '?'))} (torch {m.get('torch', '?')})"


def stages_block(res: dict[str, Any]) -> str:
    """The per-stage milliseconds per pair of one ``python -m epidiff.bench`` run: one table, a
    row per data set and pipeline row (the run's ``BENCH.md`` has a table per data set)."""
    from ..timing import stages_spent

    m = res["machine"]
    sets = res["datasets"]
    rows = [(label, name, r) for label, d in sets.items() for name, r in d["rows"].items()]
    stages = stages_spent(r for _, _, r in rows)
    head = ["data", "row", "ms / pair", "speed vs SIFT + MAGSAC++", *stages]
    lines = [
        f"Run: `{res['command']}` on {m['cpu']['model']} ({m['threads']} threads, torch {m['torch']}), "
        f"checkpoints of `{res['checkpoints']}`, {res['pairs']} consecutive pairs per row; ms per pair:",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for label, name, r in rows:
        ratio = r.get("ratio_to_baseline")
        cells = [label, name, f"{r['ms_per_pair']:.0f}", "-" if ratio is None else f"{ratio:.2f}x"]
        lines.append("| " + " | ".join(cells + [f"{r['stages_ms'][s]:.0f}" for s in stages]) + " |")
    p = res["profile"]
    lines += ["", f"Slowest stage of the full pipeline ({p['data']}): {p['slowest_stage']}."]
    return "\n".join(lines) + "\n"


def speed_block(res: dict[str, Any]) -> str:
    """Per-stage training speed of one GPU-check run (its per-row evaluation times are in its
    ``REPORT.md``)."""
    lines = [
        f"Run: `{res['command']}` on {_machine(res)}.",
        "",
        "| stage | batch | input | pairs/s | s / step | peak GPU memory (MB) | peak RSS (MB) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, st in res["stages"].items():
        hw = "x".join(str(v) for v in st.get("image_hw") or []) or "-"
        lines.append(
            f"| {name} | {st.get('batch_size', '-')} | {hw} | {_fmt(st.get('steady_pairs_per_s'))} | "
            f"{_fmt(st.get('s_per_step'), 3)} | {_fmt(st.get('peak_gpu_mem_mb'), 0)} | "
            f"{_fmt(st.get('peak_rss_mb'), 0)} |"
        )
    return "\n".join(lines) + "\n"


def epoch_times_block(res: dict[str, Any]) -> str:
    """Time of one `paper` epoch per stage over KITTI 00-08, from the measured rates of one run."""
    lines = [
        f"One `paper` epoch per stage over KITTI 00-08, projected from the rates that `{res['command']}` "
        f"measured on {_machine(res)} (`python -m epidiff.bench.gpu_check --device cuda` gives the GPU's):",
        "",
        "| stage | training pairs | one epoch (h) | the paper's epochs | all epochs (h) | data build, once (h) |",
        "|---|---|---|---|---|---|",
    ]
    for name, p in res["projection"].items():
        build = p.get("data_build_s")
        lines.append(
            f"| {name} | {p.get('train_pairs', '-')} | {_fmt(p['s_per_epoch'] / 3600.0)} | "
            f"{p.get('paper_epochs', '-')} | {_fmt(p.get('hours_paper_epochs'), 1)} | "
            f"{_fmt(None if build is None else build / 3600.0, 1)} |"
        )
    return "\n".join(lines) + "\n"


def render_blocks(root: Path | None = None) -> dict[str, str]:
    """Every generated block, from the files under ``root`` (default: the repository)."""
    root = root or repo_root()
    blocks = {"results": results_block(root / "figures")}
    stages = root / STAGES_RESULTS
    if stages.is_file():
        blocks["stages"] = stages_block(_bench(stages))
    bench = root / BENCH_RESULTS
    if bench.is_file():
        res = _bench(bench)
        blocks["speed"] = speed_block(res)
        blocks["epoch-times"] = epoch_times_block(res)
    return blocks


def update_readme(text: str, blocks: dict[str, str]) -> str:
    """``text`` with the body of each named generated block replaced (blocks not given: kept)."""

    def sub(m: re.Match) -> str:
        name = m.group("name")
        body = blocks.get(name, m.group("body"))
        return m.group(1) + body + m.group(4)

    return _BLOCK.sub(sub, text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when README.md is not up to date")
    a = ap.parse_args(argv)
    path = repo_root() / "README.md"
    try:
        old = path.read_text()
        new = update_readme(old, render_blocks())
    except DatasetError as e:
        print(f"error: {e}")
        return 2
    if a.check:
        print(
            "README.md is up to date"
            if new == old
            else "README.md is out of date: run python -m epidiff.plotting.readme"
        )
        return 0 if new == old else 1
    path.write_text(new)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
