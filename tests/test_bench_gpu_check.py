"""The GPU check's wiring on the CPU (``--quick``) and its refusal of a device this machine lacks."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from epidiff.bench import gpu_check
from epidiff.eval.methods import TABLE_I_ROWS

REPO = Path(__file__).resolve().parents[1]


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@pytest.mark.slow
def test_quick_cpu_run_writes_every_stage_and_row(tmp_path, two_threads):
    out = tmp_path / "gc"
    rc = gpu_check.main(["--quick", "--device", "cpu", "--out", str(out), "--render-workers", "1"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res["stages"]) == set(gpu_check.STAGES) == set(res["projection"])
    for name, s in res["stages"].items():
        assert s["steps"] == gpu_check.QUICK["steps"], name
        assert s["batch_size"] == int(gpu_check.stage_settings(gpu_check.STAGES[name][0])["train"]["batch_size"])
        for k in ("pairs_per_s", "s_per_step", "steady_pairs_per_s", "steady_s_per_step", "peak_rss_mb", "data_s"):
            assert _finite(s[k]) and s[k] > 0 or k == "data_s", (name, k, s[k])
        assert s["peak_gpu_mem_mb"] is None  # CPU run
        assert len(s["loss_per_step"]) == s["steps"] and all(map(_finite, s["loss_per_step"]))
        assert Path(s["plot"]).is_file() and Path(s["plot"]).suffix == ".png"
        p = res["projection"][name]
        for k in ("train_pairs", "val_pairs", "s_per_epoch", "hours_paper_epochs"):
            assert _finite(p[k]) and p[k] > 0, (name, k, p[k])
    assert res["stages"]["matcher"]["image_hw"] == gpu_check.QUICK["image_hw"]
    assert res["projection"]["matcher"]["exact"]
    for row in TABLE_I_ROWS:
        r = res["eval"]["rows"][row]
        assert r["error"] is None, (row, r["error"])
        assert _finite(r["seconds_per_pair"]) and r["seconds_per_pair"] > 0, row
        assert 0 <= r["failures"] <= r["pairs"] == gpu_check.QUICK["frames"] - 1
    report = (out / "REPORT.md").read_text()
    assert "--quick --device cpu" in report and res["machine"]["torch"] in report
    for name in gpu_check.STAGES:
        assert f"| {name} |" in report


def test_paper_epoch_pairs_follow_the_pair_index():
    s02 = gpu_check.stage_settings("02")
    p = gpu_check.paper_epoch_pairs("matcher", s02)
    n = sum(3 * f - 6 for f in gpu_check.KITTI_TRAIN_FRAMES.values())  # max_baseline 3: 3 n - 6 pairs
    assert int(s02["task"]["max_baseline"]) == 3 and p["pairs"] == n
    held = p["val_sequences"]
    assert len(held) == 1 and p["train_pairs"] == n - (3 * gpu_check.KITTI_TRAIN_FRAMES[held[0]] - 6)
    assert p["val_pairs"] == min(int(s02["task"]["max_val_pairs"]), 3 * gpu_check.KITTI_TRAIN_FRAMES[held[0]] - 6)


def test_steps_plan_gives_exactly_the_asked_steps():
    for steps, full in ((300, 148), (300, 1000), (7, 3), (2, 1), (300, 17)):
        e, s = gpu_check.steps_plan(steps, full)
        assert e * s == steps and s <= full


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_is_one_line_exit_2(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "epidiff.bench.gpu_check", "--device", "cuda", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--device" in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert not any(tmp_path.iterdir())  # refused before any work


def test_bad_arguments_are_one_line(capsys):
    assert gpu_check.main(["--device", "cpu", "--steps", "0"]) == 2
    assert gpu_check.main(["--device", "cpu", "--image-hw", "100", "128"]) == 2
    assert gpu_check.main(["--device", "cpu", "--steps", "x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and err[0].endswith("--steps: expected an integer >= 1, got 0")
    assert "--image-hw" in err[1] and "--steps" in err[2]
