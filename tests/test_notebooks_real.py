"""The paper path on real data: `scripts/reproduce.py --profile paper-mini` runs all seven notebooks
on the real KITTI 06 and TartanAir P000 excerpts (no rendered data), with the paper profile's
settings; only sizes, roots and the device differ from `params/paper` (checked here)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from epidiff import paths
from epidiff.params import resolve
from epidiff.data.ranges import check_disjoint, parse_frame_range
from epidiff.data.tartanair import load_tartanair_trajectory
from epidiff.eval.methods import REFERENCE_ROWS, TABLE_I_ROWS, TABLE_II_ROWS

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "outputs" / "paper-mini"
PROFILE_DATA = ROOT.parent / "shared" / "data"  # the roots params/paper-mini names (relative: ../shared/data)
COLUMNS = ("RRE_deg", "RTE_m", "Sampson_px2", "Sampson_inliers_px2", "Sampson_gt_px2", "ATE_m", "APE_m", "APE_R_deg")

#: Keys that may differ between params/paper and params/paper-mini: sizes of the run...
#: (a key of a `train:` / `task:` mapping is named by its dotted path, a list item by its index)
SIZE_KEYS = {
    "epochs_dsac",
    "epochs_dfm",
    "eval_pairs",
    "eval_frames",
    "n_frames",
    "check_pairs",
    "repeats",
    "eval_first_frame",
    "first_frame",
    "finetune_frames",
    "finetune_test_frames",
    "finetune_epochs",
    "train.epochs",
    "train.max_steps_per_epoch",
    "train.batch_size",
    "task.max_pairs",
    "task.max_val_pairs",
    "task.precise_bn_pairs",
    "task.image_hw",
    "task.frames",
    "task.roots.0.frames",
    # top_k counts matches: it scales with the token grid of the image size (K / tokens is kept)
    "task.model.top_k",
}
#: ... where the data and the outputs are (roots, sequences, files) ...
ROOT_KEYS = {
    "out_dir",
    "root",
    "eval_root",
    "kitti_root",
    "tartanair_root",
    "finetune_root",
    "seq",
    "eval_seq",
    "env",
    "difficulty",
    "traj",
    "dsac_ckpt_out",
    "dfm_ckpt_out",
    "finetune_ckpt_out",
    "matcher_ckpt",
    "ddpm_ckpt",
    "graph_ckpt",
    "dsac_ckpt",
    "dfm_ckpt",
    "depth_cache",
    "table_out",
    "outputs_root",
    "figures_dir",
    "seeds_json",
    "profile",
    "train.ckpt_out",
    "task.root",
    "task.roots.0.root",
    "task.roots.0.seqs",
    "task.matcher_ckpt",
    "task.refiner_ckpt",
    "task.match_cache",
    "task.depth_cache",
}
#: ... and the device (CI has no GPU); nothing of the method.
DEVICE_KEYS = {"device"}


def _profile(name: str, nb: str) -> dict:
    return resolve(name, nb, defaults=True)


def _flat(values: dict, prefix: str = "") -> dict:
    """A profile's values by dotted path: nested mappings and lists of mappings flattened."""
    out = {}
    for k, v in values.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, f"{name}."))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            out.update(_flat({str(i): x for i, x in enumerate(v)}, f"{name}."))
        else:
            out[name] = v
    return out


@pytest.mark.parametrize("nb", [f"0{k}" for k in range(1, 8)])
def test_paper_mini_differs_from_paper_only_in_sizes_roots_and_device(nb):
    paper, mini = _flat(_profile("paper", nb)), _flat(_profile("paper-mini", nb))
    # its own file states what differs from params/paper, which it extends (a list is replaced
    # whole, so an item restates the paper's values beside those it changes) ...
    own = _flat(yaml.safe_load((ROOT / "params" / "paper-mini" / f"{nb}.yaml").read_text()) or {})
    stated = {k for k, v in own.items() if paper.get(k, "<unset>") != v}
    assert stated <= SIZE_KEYS | ROOT_KEYS | DEVICE_KEYS, sorted(stated - SIZE_KEYS - ROOT_KEYS - DEVICE_KEYS)
    # ... and what a run gets
    differ = {k for k in set(paper) | set(mini) if paper.get(k, "<unset>") != mini.get(k, "<unset>")}
    assert differ <= SIZE_KEYS | ROOT_KEYS | DEVICE_KEYS, sorted(differ - SIZE_KEYS - ROOT_KEYS - DEVICE_KEYS)
    assert paper.get("device") == "cuda" and mini.get("device") == "cpu"


def test_paper_profile_trains_full_epochs_with_a_selecting_top_k():
    p02 = _profile("paper", "02")
    assert p02["train"]["max_steps_per_epoch"] is None  # None: every training pair once per epoch
    height, width = p02["task"]["image_hw"]
    tokens = (height // 24) * (width // 32)
    assert p02["task"]["model"]["top_k"] < tokens
    for nb in ("03", "04"):
        assert _profile("paper", nb)["train"].get("max_steps_per_epoch") is None


@pytest.mark.parametrize("profile", ["paper", "paper-mini"])
def test_tartanair_finetune_frames_exclude_the_table_ii_frames(profile):
    p04, p06 = _profile(profile, "04"), _profile(profile, "06")
    first, n = int(p06.get("first_frame", 0)), int(p06["n_frames"])
    assert p04["finetune_test_frames"] == f"{first}:{first + n}"  # 04 refuses a fine-tune range that overlaps it
    root = paths.resolve(p04["finetune_root"])
    start = parse_frame_range(p04["finetune_frames"], "finetune_frames")[0]
    # the trajectory's frame count (notebook 04 resolves a range from the end against it); where it
    # is absent (params/paper's /data), the shortest one that holds Table II's frames and the
    # fine-tune's: on a longer one, frames counted from the end lie further from frames 0-99
    n_frames = len(load_tartanair_trajectory(root)) if root.is_dir() else first + n + max(0, -start)
    check_disjoint(
        p04["finetune_frames"], p04["finetune_test_frames"], "finetune_frames", "finetune_test_frames", n_frames
    )
    assert p04["finetune_epochs"] >= 1


@pytest.fixture(scope="module")
def mini_run():
    if not (PROFILE_DATA / "kitti_odometry_mini").is_dir() or not (PROFILE_DATA / "tartanair_mini").is_dir():
        pytest.skip(f"real dataset excerpts not found at {PROFILE_DATA} (the roots of params/paper-mini)")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "reproduce.py"), "--profile", "paper-mini", "--force"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return proc.stdout


def _metrics(name: str) -> dict:
    return json.loads((OUT / name / "metrics.json").read_text())


def test_every_notebook_ran_on_the_real_excerpts(mini_run):
    for nb in sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb")):
        assert f"[done] {nb.name}" in mini_run
    m01 = _metrics("01_data_prep")  # notebook 01 on real KITTI 06, frames 0-50
    assert m01["dataset"] == "kitti" and m01["frames"] == 51 and m01["image_size"] == [370, 1226]
    assert abs(m01["baseline_m"] - 0.53715) < 1e-4 and abs(m01["fx"] - 707.0912) < 1e-6
    assert m01["gt_sampson_median_px2"] < 0.5  # the data's README: about 0.2 px^2
    assert m01["depth_valid_fraction"] > 0.8  # SGBM with hole filling
    assert (OUT / "01_data_prep" / "data_check.png").is_file()
    for path in OUT.glob("*/metrics.json"):  # no rendered data anywhere in the run
        assert "rendered" not in path.read_text(), path


def test_each_learned_estimator_trained_on_the_input_its_rows_evaluate(mini_run):
    m04 = _metrics("04_train_graph_svd")
    assert m04["GraphDiffSVD"]["task_params"]["refiner_ckpt"]  # "+ DDPM + GraphDiffSVD": refined matches
    for name in ("DSAC", "DFM"):  # "Sparse Epi Matcher + DSAC", "Deep Fundamental Matrix": raw matches
        assert m04[name]["task_params"]["refiner_ckpt"] is None, name
    ft = m04["GraphDiffSVD (TartanAir fine-tune)"]
    assert ft["task_params"]["data"] == "tartanair" and ft["task_params"]["frames"] == [0, 5]


def test_matcher_assignment_is_doubly_stochastic_on_held_out_real_frames(mini_run):
    transport = _metrics("02_train_matcher")["transport"]
    for name in ("Sparse Epi Matcher", "Sparse Epi Matcher (untrained)"):  # trained and untrained
        t = transport[name]
        assert t["pairs"] >= 1 and t["pairs_at_cap"] == 0, (name, t)
        assert t["max_sinkhorn_error"] <= 1e-3 and t["sinkhorn_tol"] == 1e-3, (name, t)
        assert 1 - 1e-3 <= t["row_sum_range"][0] and t["row_sum_range"][1] <= 1 + 1e-3, (name, t)
        assert 1 - 1e-3 <= t["col_sum_range"][0] and t["col_sum_range"][1] <= 1 + 1e-3, (name, t)
        assert t["matches_after_top_k"] <= min(t["matches_before_top_k"], t["top_k"]), (name, t)


def test_training_used_only_training_frames(mini_run):
    s02 = _metrics("02_train_matcher")["data"]
    assert s02["roots"][0]["frames"] == [0, 31]
    for name in ("03_train_ddpm", "04_train_graph_svd"):
        seqs = _metrics(name)["data"]["sequences"]
        assert [s["frames"] for s in seqs] == [31], name
    assert _metrics("05_eval_kitti")["dataset"]["first_frame"] == 31


@pytest.mark.parametrize("nb,rows", [("05_eval_kitti", TABLE_I_ROWS), ("06_eval_tartanair", TABLE_II_ROWS)])
def test_real_tables_have_every_row_and_column(mini_run, nb, rows):
    m = _metrics(nb)
    table = {r["method"]: r for r in m["table"]}
    assert set(rows) | set(REFERENCE_ROWS) <= set(table), set(rows) - set(table)
    assert m["not_implemented"] == []
    md = Path(m["files"][".md"]).read_text()
    for name, r in table.items():
        assert r["pairs"] == m["dataset"]["pairs"] and 0 <= r["failures"] <= r["pairs"]
        if r["failures"] < r["pairs"]:
            # one solved pair after failures only (they repeat no motion): the estimate stands still,
            # then takes one step, a straight line that Umeyama cannot align (ATE '-', absolute_metrics)
            ok = [p["ok"] for p in m["per_pair"] if p["method"] == name]
            line_only = ok == [False] * (len(ok) - 1) + [True]
            for k in COLUMNS:
                if k == "ATE_m" and line_only and r[k] is None:
                    continue
                assert r[k] is not None and math.isfinite(r[k]), (nb, name, k)
        else:  # every pair failed: the table shows '-' and the failure count, never a number
            assert r["RRE_deg"] is None and r["RTE_m"] is None
            line = next(ln for ln in md.splitlines() if ln.startswith(f"| {name} |"))
            assert line.split("|")[2].strip().startswith("-") and line.rstrip(" |").endswith(str(r["failures"]))
    for name in ("SIFT + MAGSAC++",):  # the classical reference row works on the real frames
        assert table[name]["failures"] == 0 and table[name]["RRE_deg"] < 0.5
    assert (OUT / nb / "trajectories.png").is_file()


def test_figures_of_the_real_run(mini_run):
    report = (OUT / "figures" / "REPORT.md").read_text()
    assert "Table I (KITTI)" in report and "Table II (TartanAir)" in report
    assert str(ROOT) not in report and str(ROOT.parent) not in report  # no machine paths in a generated file
    for stem in ("fig_sampson_per_frame", "fig_matches_sparse", "fig_trajectories_kitti", "fig_trajectories_tartanair"):
        assert (OUT / "figures" / f"{stem}.png").stat().st_size > 5_000, stem
