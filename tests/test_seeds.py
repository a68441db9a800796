"""The spread over training seeds (epidiff.eval.seeds, scripts/seeds.py): a seed's parameters, the statistics, the files."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from epidiff.errors import ConfigError, DatasetError
from epidiff.eval.results import ATE, RRE, RTE
from epidiff.eval.seeds import SEED_METRICS, seed_parameters, spread, write_spread
from epidiff.params import resolve

ROOT = Path(__file__).resolve().parents[1]


def test_a_seed_run_retrains_into_its_own_folder_with_only_the_training_seed_changed():
    base = {nb: resolve("default", nb, defaults=True) for nb in ("02", "03", "04", "05", "06")}
    got = seed_parameters(base, 7, "outputs/default", "outputs/seeds/default/seed7")
    for nb in ("02", "03", "04"):
        assert got[nb]["seed"] == 7 and base[nb]["seed"] == 0
        assert got[nb]["out_dir"] == base[nb]["out_dir"].replace("outputs/default", "outputs/seeds/default/seed7")
        assert got[nb]["train"]["ckpt_out"].startswith("outputs/seeds/default/seed7/")
    assert got["05"]["seed"] == base["05"]["seed"]  # no row of the evaluation draws from it
    assert got["05"]["ddpm_ckpt"] == "outputs/seeds/default/seed7/03_train_ddpm/ddpm.pt"
    assert got["04"]["task"]["refiner_ckpt"].startswith("outputs/seeds/default/seed7/03_")
    # the data and the caches stay shared (the caches are keyed by the checkpoints' contents)
    assert got["03"]["task"]["match_cache"] == base["03"]["task"]["match_cache"]
    assert got["05"]["kitti_root"] == base["05"]["kitti_root"]
    flat = json.dumps(got)
    assert "outputs/default/" not in flat
    with pytest.raises(ConfigError, match="training notebook"):
        seed_parameters({"05": base["05"]}, 1, "outputs/default", "outputs/x")
    with pytest.raises(ConfigError, match="elsewhere"):
        seed_parameters(base, 1, "outputs/default", "outputs/default/")


def _row(rre, failures=0):
    if rre is None:  # a row that solved no pair (blank_unsolved)
        return {RRE.key: None, RTE.key: None, ATE.key: None, "failures": failures}
    return {RRE.key: rre, RTE.key: 2 * rre, ATE.key: 3 * rre, "failures": failures}


def test_spread_is_mean_sample_sd_and_range_per_row_and_metric():
    by_seed = {
        2: {"a": _row(0.3), "b": _row(1.0), "c": _row(0.1)},
        0: {"a": _row(0.1, 1), "b": _row(1.0), "c": _row(0.1)},
        1: {"a": _row(0.2), "b": _row(1.0), "c": _row(0.1)},
    }
    recs = {(r["row"], r["metric"]): r for r in spread(by_seed)}
    assert {m for _, m in recs} == set(SEED_METRICS) and [r for r, _ in recs][:1] == ["a"]
    a = recs["a", RRE.key]
    assert a["seeds"] == [0, 1, 2] and a["values"] == [0.1, 0.2, 0.3]
    assert math.isclose(a["mean"], 0.2) and math.isclose(a["sd"], np.std([0.1, 0.2, 0.3], ddof=1))
    assert (a["min"], a["max"]) == (0.1, 0.3)
    assert recs["b", RTE.key]["sd"] == 0.0  # a row no seed changes
    assert recs["c", RRE.key]["sd"] == 0.0  # exactly, though the mean of three 0.1 is not 0.1
    assert recs["a", "failures"]["values"] == [1.0, 0.0, 0.0]
    one = spread({0: {"a": _row(None)}})  # a row that solved nothing: NaN, left out
    assert all(math.isnan(r["mean"]) and math.isnan(r["sd"]) for r in one if r["metric"] != "failures")
    with pytest.raises(ConfigError, match="seed 1 has no row"):
        spread({0: {"a": _row(0.1)}, 1: {}})
    with pytest.raises(ConfigError, match="no seed"):
        spread({})


def test_the_files_hold_every_record(tmp_path):
    tables = {"Table I": spread({0: {"a": _row(0.1)}, 1: {"a": _row(0.3)}})}
    paths = write_spread(tables, tmp_path / "seeds", "caption line")
    data = json.loads(paths[".json"].read_text())
    assert data["caption"] == "caption line" and data["tables"]["Table I"] == json.loads(json.dumps(tables["Table I"]))
    md = paths[".md"].read_text()
    assert md.startswith("caption line") and "| a | 0.2 ± 0.141 (0.1-0.3) |" in md
    assert len(paths[".csv"].read_text().splitlines()) == 1 + len(SEED_METRICS)


def test_the_command_checks_its_seeds():
    run = [sys.executable, str(ROOT / "scripts" / "seeds.py")]
    bad = subprocess.run([*run, "--seeds", "3 1", "--dry-run"], capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and "the first seed must be the profile's training seed 0" in bad.stderr
    ok = subprocess.run([*run, "--seeds", "0 5", "--dry-run"], capture_output=True, text=True, cwd=ROOT)
    assert ok.returncode == 0 and "seed 5: notebooks" in ok.stdout and "outputs/seeds/default/seed5" in ok.stdout


def test_the_report_shows_the_spread_or_says_how_to_measure_it(tmp_path):
    from epidiff.plotting.report import write_report

    deviations = ROOT / "docs" / "DEVIATIONS.md"
    paths = write_spread({"Table I": spread({0: {"a": _row(0.1)}, 1: {"a": _row(0.3)}})}, tmp_path / "seeds", "Cap.")
    with_seeds = write_report(tmp_path / "R1.md", "x", {}, {}, deviations, [], seeds=paths[".json"]).read_text()
    section = with_seeds.split("## Spread over training seeds")[1].split("\n## ")[0]
    assert "Cap." in section and "| a | 0.2 ± 0.141 (0.1-0.3) |" in section
    without = write_report(tmp_path / "R2.md", "x", {}, {}, deviations, [], seeds=tmp_path / "none.json").read_text()
    assert "_Not measured for this run: `make seeds`" in without.split("## Spread over training seeds")[1]
    (tmp_path / "bad.json").write_text("[1]")
    with pytest.raises(DatasetError, match="bad.json: expected the JSON of make seeds"):
        write_report(tmp_path / "R3.md", "x", {}, {}, deviations, [], seeds=tmp_path / "bad.json")
