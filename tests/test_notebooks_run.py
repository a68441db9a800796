"""`make reproduce PROFILE=ci`: all seven notebooks through papermill with params/ci, then checks
on what they wrote: complete tables without NaN, figures, evo-readable trajectories,
ATE equal to evo's on the written files, the report; and that a second run writes the same rendered
data, checkpoints and Table I bit for bit (pymagsac's MAGSAC rows and wall-clock fields aside)."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from epidiff.estimators import ESTIMATORS
from epidiff.eval.methods import REFERENCE_ROWS, TABLE_I_ROWS, TABLE_II_ROWS, parse_method, slugify
from epidiff.train.config import TIMING_KEYS
from epidiff.train.tasks.match_cache import tree_sha256

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "outputs" / "ci"
COLUMNS = ("RRE_deg", "RTE_m", "Sampson_px2", "Sampson_inliers_px2", "Sampson_gt_px2", "ATE_m", "APE_m", "APE_R_deg")


def _script(name: str, *args: str) -> str:
    """Run ``scripts/<name>`` from the repository root and return its stdout; a failure shows
    the tail of its output."""
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / name), *args], cwd=ROOT, capture_output=True, text=True, timeout=1500
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return proc.stdout


@pytest.fixture(scope="module")
def ci_run():
    return _script("reproduce.py", "--profile", "ci", "--force")


def _metrics(name: str) -> dict:
    return json.loads((OUT / name / "metrics.json").read_text())


def test_every_notebook_ran_and_was_saved(ci_run):
    for nb in sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb")):
        assert (OUT / "executed" / nb.name).is_file(), nb.name
        assert f"[done] {nb.name}" in ci_run


def test_data_prep(ci_run):
    m = _metrics("01_data_prep")
    assert m["frames"] == 12 and m["image_size"] == [160, 512]
    assert m["baseline_m"] == pytest.approx(0.54, abs=1e-9)
    assert m["gt_sampson_median_px2"] < 1.0  # exact rendered poses: sub-pixel epipolar residuals
    assert (OUT / "01_data_prep" / "data_check.png").stat().st_size > 10_000


@pytest.mark.parametrize("nb,rows", [("05_eval_kitti", TABLE_I_ROWS), ("06_eval_tartanair", TABLE_II_ROWS)])
def test_tables_have_every_row_and_column(ci_run, nb, rows):
    m = _metrics(nb)
    names = [r["method"] for r in m["table"]]
    assert set(rows) | set(REFERENCE_ROWS) <= set(names), set(rows) - set(names)
    assert m["not_implemented"] == []
    for r in m["table"]:
        for k in COLUMNS:
            assert r[k] is not None and math.isfinite(r[k]), (nb, r["method"], k)
        assert r["pairs"] == m["dataset"]["pairs"] and r["failures"] < r["pairs"]
    for suffix in (".csv", ".md", ".tex"):
        assert Path(m["files"][suffix]).stat().st_size > 0
    assert (OUT / nb / "trajectories.png").is_file() and (OUT / nb / "per_pair_errors.png").is_file()
    # every "Sparse Epi Matcher + DDPM + E" row is set beside "Sparse Epi Matcher + E" on the same pairs
    effect = m["refiner_effect"]
    assert [r["estimator"] for r in effect["DDPM"]] == ["RANSAC", "MAGSAC", "MAGSAC++", "DSAC"]
    assert [r["estimator"] for r in effect["Consensus"]] == ["MAGSAC++"]
    table = {r["method"]: r for r in m["table"]}
    for r in effect["DDPM"] + effect["Consensus"]:
        assert r["failures"] == [table[r["base"]]["failures"], table[r["refined"]]["failures"]]
        assert r["RRE_deg"] == pytest.approx([table[r["base"]]["RRE_deg"], table[r["refined"]]["RRE_deg"]])
        assert all(v is not None and math.isfinite(v) for v in r["RRE_all_deg"] + r["RTE_all_m"])
    # the ci profile draws MAGSAC twice per pair in Table I (once in Table II): every MAGSAC row
    # per run, the table holding run 0
    rep = m["repeats"]
    if nb == "06_eval_tartanair":
        assert rep is None  # nothing repeated
        return
    assert rep["runs"] == 2 and set(rep["rows"]) == {n for n in table if n.endswith("+ MAGSAC")}
    for name, per_run in rep["rows"].items():
        assert per_run["failures"][0] == table[name]["failures"] and len(per_run["RRE_deg"]) == 2
        assert per_run["RRE_deg"][0] == table[name]["RRE_deg"]  # the table holds the first run
    assert [r["estimator"] for r in rep["refiner_effect"]["DDPM"]] == ["MAGSAC"]


@pytest.mark.parametrize("nb", ["05_eval_kitti", "06_eval_tartanair"])
def test_ate_equals_evo_on_written_trajectories(ci_run, nb):
    from evo.core import metrics as evo_metrics
    from evo.tools import file_interface

    m = _metrics(nb)
    tdir = OUT / nb / "trajectories"
    gt = file_interface.read_kitti_poses_file(str(tdir / "gt.kitti.txt"))
    for row in m["table"]:
        est = file_interface.read_kitti_poses_file(str(tdir / f"{slugify(row['method'])}.kitti.txt"))
        est.align(gt, correct_scale=False)
        ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
        ape.process_data((gt, est))
        assert ape.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(row["ATE_m"], abs=1e-6)
        tum = np.loadtxt(tdir / f"{slugify(row['method'])}.tum.txt")
        assert tum.shape == (row["pairs"] + 1, 8)


def test_training_notebooks_wrote_checkpoints_and_curves(ci_run):
    for nb, ckpts in (
        ("02_train_matcher", ["matcher.pt"]),
        ("03_train_ddpm", ["ddpm.pt"]),
        ("04_train_graph_svd", ["graph.pt", "dsac.pt", "dfm.pt"]),
    ):
        for c in ckpts:
            assert (OUT / nb / c).is_file() and (OUT / f"{nb}.resume" / c.replace(".pt", ".last.pt")).is_file()
        assert list((OUT / nb).glob("loss_curves*.png")), nb
        assert not list((OUT / nb).glob(".*.tmp")), "half-written file left behind"
    m03 = _metrics("03_train_ddpm")
    assert len(m03["initial_sampson_px2"]) == len(m03["refined_sampson_px2"]) > 0


def test_figures_and_report(ci_run):
    figs = OUT / "figures"
    for stem in (
        "fig_sampson_per_frame",
        "fig_matches_sparse",
        "fig_matches_realigned",
        "fig_trajectories_tartanair",
        "fig_trajectories_kitti",
        "fig_block_diagram",
        "fig_noise",
    ):
        assert (figs / f"{stem}.png").stat().st_size > 5_000 and (figs / f"{stem}.pdf").is_file(), stem
    report = (figs / "REPORT.md").read_text()
    assert str(ROOT) not in report  # repository-relative paths only: no machine paths in a generated file
    assert "Table I (KITTI)" in report and "Table II (TartanAir)" in report and "Not available" not in report
    assert "Sparse Epi Matcher + DDPM + GraphDiffSVD" in report
    assert report.count("**DDPM vs no refiner, same matcher and estimator**") == 2  # Tables I and II
    assert report.count("cannot be seeded, over 2 runs") == 1  # the MAGSAC rows per run, Table I


def test_several_sequences_evaluate_in_parallel_processes(ci_run, tmp_path):
    """scripts/eval_kitti_sequences.py: notebook 05 once per sequence, two worker processes."""
    _script(
        "eval_kitti_sequences.py",
        *("--seqs", "9", "10", "--workers", "2", "--profile", "ci", "--out", str(tmp_path)),
        *("-p", "n_frames", "4", "-p", "methods", "SIFT + MAGSAC++"),
    )
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["tables"]) == {"09", "10"} and not summary["failures"]
    for rows in summary["tables"].values():
        assert rows[0]["method"] == "SIFT + MAGSAC++" and rows[0]["pairs"] == 3
    assert (tmp_path / "summary.md").read_text().count("SIFT + MAGSAC++") == 2


def _seeded_rows(csv_path: Path) -> list[str]:
    """The lines of a table but those of an estimator without a seed (pymagsac's MAGSAC)."""
    head, *rows = csv_path.read_text().splitlines()
    est = {name: ESTIMATORS.get(parse_method(name).estimator) for name in (r.split(",", 1)[0] for r in rows)}
    return [head] + [r for r in rows if getattr(est[r.split(",", 1)[0]], "deterministic", True)]


def _checkpoint_sha256(path: Path) -> str:
    """Everything a checkpoint holds, its history's wall-clock fields aside."""
    import torch

    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    ckpt["history"] = [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in ckpt["history"]]
    return tree_sha256(ckpt)


def _snapshot(out: Path) -> dict[str, object]:
    """What a second run of the same commit must write again bit for bit."""
    files = sorted(p for p in (out / "data").rglob("*") if p.is_file())
    return {
        "rendered": {str(p.relative_to(out)): p.read_bytes() for p in files},
        "checkpoints": {str(p.relative_to(out)): _checkpoint_sha256(p) for p in sorted(out.glob("0[234]_*/*.pt"))},
        "table I": _seeded_rows(out / "05_eval_kitti" / "table1_kitti.csv"),
    }


def test_a_second_run_writes_the_same_data_checkpoints_and_table(ci_run):
    # last in this module: the first run's outputs move aside, notebooks 01-05 run again from
    # nothing (no stamp, no cache under outputs/ci) and must write the same bytes; the first
    # run's outputs are put back afterwards
    first = _snapshot(OUT)
    assert len(first["rendered"]) > 50 and len(first["checkpoints"]) >= 4 and len(first["table I"]) > 10
    aside = OUT.with_name("ci.first-run")
    shutil.rmtree(aside, ignore_errors=True)
    OUT.rename(aside)
    try:
        _script("reproduce.py", "--profile", "ci", "--only", "01", "02", "03", "04", "05")
        second = _snapshot(OUT)
    finally:
        shutil.rmtree(OUT, ignore_errors=True)
        aside.rename(OUT)
    assert sorted(second["rendered"]) == sorted(first["rendered"])
    assert [k for k in first["rendered"] if first["rendered"][k] != second["rendered"][k]] == []
    assert second["checkpoints"] == first["checkpoints"]
    assert second["table I"] == first["table I"]
