"""Notebook 07: figures and the reproduction report from saved outputs only (never trains or evaluates).

Every number in the report is read from a notebook's ``metrics.json`` or table file; a missing
output is named in the report with the notebook that makes it.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import Mapping

import matplotlib.pyplot as plt
import numpy as np

from ..data.kitti import read_kitti_poses
from ..eval.compare import refiner_effect_markdown, repeats_markdown
from ..eval.results import ResultRow, summary_markdown
from ..eval.seeds import read_spread, spread_markdown
from ..eval.tables import read_table_json, table_markdown
from ..paths import repo_root
from ..eval.methods import slugify
from ..io.atomic_files import atomic_write, remove_stale_temps

NOTEBOOK_OF = {
    "01": "01_data_prep",
    "02": "02_train_matcher",
    "03": "03_train_ddpm",
    "04": "04_train_graph_svd",
    "05": "05_eval_kitti",
    "06": "06_eval_tartanair",
}


def load_metrics(out_dirs: Mapping[str, Path]) -> dict[str, dict | None]:
    """``{"01": metrics or None, ...}`` from each notebook's ``out_dir/metrics.json``."""
    res = {}
    for k, d in out_dirs.items():
        p = Path(d) / "metrics.json"
        res[k] = json.loads(p.read_text()) if p.is_file() else None
    return res


def read_paper_sampson_per_frame(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The paper's figure values: (initial, refined) Sampson per frame pair."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return (
        np.array([float(r["initial_sparse_sampson"]) for r in rows]),
        np.array([float(r["ddpm_refined_sampson"]) for r in rows]),
    )


def plot_sampson_per_frame(
    initial: np.ndarray, refined: np.ndarray, paper: tuple[np.ndarray, np.ndarray], label: str
) -> plt.Figure:
    """Sampson error per frame pair, initial sparse matches vs DDPM refinement (ours beside the paper)."""
    fig, ax = plt.subplots(1, 2, figsize=(12, 3.8))
    for a, (ini, ref, title) in zip(ax, ((initial, refined, f"ours ({label})"), (*paper, "paper"))):
        k = np.arange(len(ini))
        a.plot(k, ini, "o-", label="initial sparse matches")
        a.plot(k, ref, "s-", label="after DDPM refinement")
        a.set_xlabel("frame pair")
        a.set_ylabel("Sampson error (px$^2$)")
        red = 100 * (1 - np.mean(ref) / np.mean(ini))
        a.set_title(f"{title}: mean reduction {red:.1f} %")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    return fig


def trajectories_from_outputs(eval_dir: Path, metrics: dict) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Ground truth and every row's trajectory from an evaluation notebook's written files."""
    tdir = Path(eval_dir) / "trajectories"
    gt = read_kitti_poses(tdir / "gt.kitti.txt")
    rows = {r["method"]: read_kitti_poses(tdir / f"{slugify(r['method'])}.kitti.txt") for r in metrics["table"]}
    return gt, rows


def copy_figure(src_stem: Path, dst_dir: Path, name: str) -> list[Path]:
    """Copy ``src_stem.png`` / ``.pdf`` (a figure a notebook saved) to ``dst_dir/name.*``."""
    out = []
    for suf in (".png", ".pdf"):
        s = Path(src_stem).with_suffix(suf)
        if s.is_file():
            d = Path(dst_dir) / f"{name}{suf}"
            with atomic_write(d, "wb") as fh:
                fh.write(s.read_bytes())
            out.append(d)
    return out


#: The table files notebook 07 copies into ``figures_dir``: notebook -> file stem there.
TABLE_STEMS = {"05": "table1_kitti", "06": "table2_tartanair"}
#: The report's section of each table (and the README's heading of it): notebook -> title.
TABLE_TITLES = {"05": "Table I (KITTI)", "06": "Table II (TartanAir)"}


def copy_tables(metrics: Mapping[str, dict | None], figures_dir: Path) -> dict[str, list[Path]]:
    """Copy the table files of notebooks 05/06 (their metrics.json ``files``) to ``figures_dir``.

    The evaluation notebooks write their tables under their own ``out_dir``; these copies,
    ``figures_dir/table1_kitti.{csv,md,tex}`` and ``table2_tartanair.*``, are the report's.
    Returns ``{notebook: written paths}`` (``[]`` where the notebook's outputs are missing).
    """
    fdir = Path(figures_dir)
    fdir.mkdir(parents=True, exist_ok=True)
    res: dict[str, list[Path]] = {}
    for key, stem in TABLE_STEMS.items():
        m = metrics.get(key)
        res[key] = []
        for suffix, src in ((m or {}).get("files") or {}).items():
            src = Path(src)
            if not src.is_file():
                continue
            dst = fdir / f"{stem}{suffix}"
            if src.resolve() != dst.resolve():
                with atomic_write(dst, "wb") as fh:
                    fh.write(src.read_bytes())
            res[key].append(dst)
    return res


DEPARTURES_HEADING = "## The departures, one switch each"


def departures_section(deviations: Path) -> str:
    """The departures table of ``docs/DEVIATIONS.md`` (one source for the docs and the report).

    Raises:
        ValueError: the file has no such section (named, with the heading looked for).
    """
    text = Path(deviations).read_text()
    m = re.search(rf"^{re.escape(DEPARTURES_HEADING)}\n(.*?)(?=^## |\Z)", text, flags=re.S | re.M)
    if m is None:
        raise ValueError(f"{deviations}: no section {DEPARTURES_HEADING!r}")
    return m.group(1).strip()


def _missing(key: str) -> str:
    return f"_Not available: run `notebooks/{NOTEBOOK_OF[key]}.ipynb` (or `make reproduce`) first._"


def _fmt(v) -> str:
    return "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))


def _training_summary(key: str, m: dict) -> list[str]:
    """Markdown lines summarising a training notebook's metrics.json (held-out evaluation)."""
    held = m.get("held_out") or {}
    if key == "02":
        out = [
            f"Held-out `{held.get('sequence')}`, {len(held.get('pairs', []))} pairs, training "
            f"{_fmt(m.get('train_seconds'))} s, best epoch {m.get('best_epoch')}.",
            "",
            "| matcher | matches/pair | inlier ratio | median GT-F Sampson (px^2) |",
            "|---|---|---|---|",
        ]
        for name, r in held.get("matchers", {}).items():
            out.append(
                f"| {name} | {_fmt(r.get('matches_per_pair'))} | {_fmt(r.get('inlier_ratio'))} | "
                f"{_fmt(r.get('median_gt_sampson_px2'))} |"
            )
        return out
    if key == "03":
        return [
            f"Held-out `{held.get('sequence')}` ({held.get('pairs')} pairs, noise {held.get('noise_px')} px): mean "
            f"GT-F Sampson {_fmt(held.get('mean_initial_sampson_px2'))} -> {_fmt(held.get('mean_refined_sampson_px2'))} "
            f"px^2 ({_fmt(held.get('reduction_pct'))} %), {held.get('pairs_improved')} pairs improved; training "
            f"{_fmt(m.get('train_seconds'))} s."
        ]
    rows = [ResultRow.from_json(r, "04_train_graph_svd metrics.json held_out") for r in held.get("rows", [])]
    return [
        f"Held-out `{held.get('sequence')}`, {held.get('frames')} frames, scale {held.get('scale')}.",
        "",
        *summary_markdown(rows, spec=".4g", failures_header="failures / pairs"),
    ]


def _shown(path: object) -> str:
    """A path as the report shows it: relative to the repository when it lies inside it, and
    without the machine-specific part otherwise (the folder's last two names)."""
    if not path:
        return "-"
    p = Path(str(path)).resolve()
    try:
        return str(p.relative_to(repo_root().resolve()))
    except ValueError:
        return str(Path(*p.parts[-2:]))


def write_report(
    path: Path,
    profile: str,
    metrics: Mapping[str, dict | None],
    figures: Mapping[str, list[Path]],
    deviations: Path,
    commands: list[str],
    seeds: Path | None = None,
) -> Path:
    """Write ``REPORT.md``: data, both tables beside the paper, the spread over training seeds,
    training summaries, figures, commands.

    Args:
        seeds: the JSON ``make seeds`` wrote (:func:`epidiff.eval.seeds.write_spread`); None or a
            missing file: the section says how to measure it.
    """
    path = Path(path)
    lines = [
        f"# EpiDiffVO reproduction report (profile `{profile}`)",
        "",
        "Generated by `notebooks/07_figures.ipynb` from the saved outputs of notebooks 01-06; every "
        "number below is read from their `metrics.json` and table files.",
        "",
    ]
    m01 = metrics.get("01")
    lines += ["## Data", ""]
    if m01:
        lines += [
            f"- dataset `{m01['dataset']}` at `{_shown(m01['root'])}`; checked sequence `{m01['sequence']}`: "
            f"{m01['frames']} frames, {m01['image_size'][0]}x{m01['image_size'][1]} px, baseline "
            f"{m01['baseline_m']:.4f} m, fx {m01['fx']:.2f}",
            f"- ground-truth-F Sampson of SIFT matches (median over pairs): {m01['gt_sampson_median_px2']:.4f} px^2",
            f"- training pair index: {m01['pairs']} pairs",
            "",
        ]
    else:
        lines += [_missing("01"), ""]
    for key, title in TABLE_TITLES.items():
        lines += [f"## {title}", ""]
        m = metrics.get(key)
        if not m:
            lines += [_missing(key), ""]
            continue
        tj = (m.get("files") or {}).get(".json")  # the table's rows: absent from a run of an older version
        if tj is None:
            lines += [_missing(key), ""]
            continue
        tj = Path(tj)
        lines += [table_markdown(*read_table_json(tj)).strip() if tj.is_file() else f"_table file {tj} missing_", ""]
        d = m["dataset"]
        lines += [
            f"Data: `{_shown(d.get('root'))}`, {d['frames']} frames, {d['pairs']} pairs, scale `{d['scale']}`. "
            f"Wall time {m['timing']['wall_s']:.1f} s for all rows."
        ]
        if m.get("not_implemented"):
            lines += ["", f"Rows not built by this library version: {', '.join(m['not_implemented'])}."]
        lines += [""]
        for ref, recs in (m.get("refiner_effect") or {}).items():
            if recs:
                lines += [
                    f"**{ref} vs no refiner, same matcher and estimator** (own: each row over its own "
                    "successful pairs, as in the table; common: the pairs both rows solved; all: every pair, "
                    "a failure scored with the motion its trajectory repeats there):",
                    "",
                    refiner_effect_markdown(recs),
                    "",
                ]
        if m.get("repeats"):
            lines += [repeats_markdown(m["repeats"]), ""]
    lines += ["## Spread over training seeds", ""]
    if seeds is not None and Path(seeds).is_file():
        caption, tables = read_spread(seeds)
        lines += [spread_markdown(tables, caption).strip(), ""]
    else:
        lines += [
            "_Not measured for this run: `make seeds` retrains stages 02-04 from other seeds and gives each "
            "row's mean, standard deviation and range; until then a difference between two learned rows "
            "may be one seed's._",
            "",
        ]
    lines += ["## Training", ""]
    for key in ("02", "03", "04"):
        m = metrics.get(key)
        lines += [f"### {NOTEBOOK_OF[key]}", ""]
        if not m:
            lines += [_missing(key), ""]
            continue
        lines += _training_summary(key, m) + [""]
    lines += ["## Figures", ""]
    for name, paths in figures.items():
        pngs = [p for p in paths if p.suffix == ".png"]
        if pngs:
            lines += [f"### {name}", "", f"![{name}]({pngs[0].name})", ""]
        else:
            lines += [f"### {name}", "", "_not available (its source notebook has not run)_", ""]
    lines += [
        "## Commands",
        "",
        "```bash",
        *commands,
        "```",
        "",
        "## Departures from the paper (docs/DEVIATIONS.md)",
        "",
        departures_section(deviations),
        "",
    ]
    with atomic_write(path) as fh:
        fh.write("\n".join(lines))
    return path


def make_all_figures(
    metrics: Mapping[str, dict | None], out_dirs: Mapping[str, Path], figures_dir: Path, paper_sampson_csv: Path
) -> dict[str, list[Path]]:
    """Every figure of the paper from saved outputs, as PNG and PDF in ``figures_dir``.

    Returns ``{figure name: written paths}``; a figure whose inputs are missing maps to ``[]``.
    """
    from .figures import plot_trajectories, save_figure
    from .schematics import plot_block_diagram, plot_noise_illustration

    fdir = Path(figures_dir)
    fdir.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(fdir)  # half-written figures of a killed earlier run
    figs: dict[str, list[Path]] = {}
    m03 = metrics.get("03")
    if m03 and m03.get("initial_sampson_px2"):
        fig = plot_sampson_per_frame(
            np.asarray(m03["initial_sampson_px2"], float),
            np.asarray(m03["refined_sampson_px2"], float),
            read_paper_sampson_per_frame(paper_sampson_csv),
            m03.get("matcher", "held-out"),
        )
        figs["Sampson per frame pair: initial vs DDPM"] = save_figure(fig, fdir / "fig_sampson_per_frame")
    else:
        figs["Sampson per frame pair: initial vs DDPM"] = []
    figs["Matching (a): sparse matches"] = copy_figure(
        Path(out_dirs["02"]) / "sparse_matches", fdir, "fig_matches_sparse"
    )
    figs["Matching (b): DDPM-realigned keypoints"] = copy_figure(
        Path(out_dirs["03"]) / "realigned_keypoints", fdir, "fig_matches_realigned"
    )
    for key, name, stem in (
        ("06", "Trajectories, Table II methods (TartanAir)", "fig_trajectories_tartanair"),
        ("05", "Trajectories, Table I methods (KITTI)", "fig_trajectories_kitti"),
    ):
        m = metrics.get(key)
        if m:
            gt, rows = trajectories_from_outputs(Path(out_dirs[key]), m)
            figs[name] = save_figure(plot_trajectories(gt, rows, title=name), fdir / stem)
        else:
            figs[name] = []
    figs["Pipeline block diagram (schematic)"] = save_figure(plot_block_diagram(), fdir / "fig_block_diagram")
    figs["Noise illustration (schematic)"] = save_figure(plot_noise_illustration(), fdir / "fig_noise")
    return figs
