"""Tests of the training notebooks' library steps: a stage trained into a run folder
(epidiff.train.stage_runs), the Stage-3 baselines' and the TartanAir fine-tune's parameters, and
notebook 03's held-out refiner comparison (epidiff.eval.held_out)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import toy_task  # noqa: F401  (registers the "toy" task)
from epidiff.config import from_dict
from epidiff.data.render import RenderConfig, render_tartanair_layout
from epidiff.errors import ConfigError
from epidiff.eval.held_out import compare_refiners
from epidiff.eval.matcher_eval import consecutive_pairs, true_positions
from epidiff.io import run_folder
from epidiff.io.run_checks import MARKER
from epidiff.matchers.base import Correspondences
from epidiff.train import make_task
from epidiff.train.checkpoint import load_checkpoint
from epidiff.train.stage_runs import train_stage
from epidiff.train.tasks.baselines_task import GRAPH_ONLY, baseline_params
from epidiff.train.tasks.graph_task import tartanair_finetune_params
from helpers import tiny_kitti_sequence

TRAIN = {"epochs": 2, "batch_size": 8, "lr": 1e-2, "resume": False, "log_every": 100}
TOY = {"n_train": 16, "n_val": 8}


def test_a_stage_trains_beside_the_run_and_its_best_checkpoint_lands_in_out_dir(tmp_path):
    out = tmp_path / "04_train_graph_svd"
    run = run_folder(out, "04_train_graph_svd")
    train = {**TRAIN, "ckpt_out": str(out / "graph.pt")}
    first = train_stage(run, make_task("toy", TOY), train, seed=3, device="cpu", progress=False)
    # a second model of the notebook: its own checkpoint parameter and epochs
    second = train_stage(
        run, make_task("toy", TOY), train, seed=3, device="cpu", ckpt_out=out / "dsac.pt", progress=False, epochs=1
    )
    assert first.result.best_path.parent == tmp_path / "04_train_graph_svd.resume"
    assert first.config.seed == 3 and first.config.ckpt_out == str(first.result.best_path)
    assert [h["epoch"] for h in second.result.history] == [1]
    rec = first.to_json()
    assert set(rec) == {
        "history",
        "best_epoch",
        "best_val_total",
        "train_seconds",
        "checkpoint",
        "last_checkpoint",
        "task_params",
        "train_config",
    }
    assert rec["train_seconds"] == pytest.approx(sum(h["seconds"] for h in first.result.history))
    assert rec["task_params"] == first.task.params and rec["train_config"]["epochs"] == 2
    json.dumps(rec)  # JSON-able as metrics.json needs it
    line = first.summary("GraphDiffSVD")
    assert (
        line.startswith(f"GraphDiffSVD: best epoch {first.result.best_epoch} ") and str(first.result.best_path) in line
    )
    run.commit()
    assert first.checkpoint == out / "graph.pt" and second.checkpoint == out / "dsac.pt"
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "dsac.pt", "graph.pt"]
    assert load_checkpoint(out / "graph.pt")["epoch"] == first.result.best_epoch


def test_a_bad_checkpoint_path_names_its_parameter(tmp_path):
    out = tmp_path / "04_train_graph_svd"
    run = run_folder(out, "04_train_graph_svd")
    with pytest.raises(ConfigError, match="^dfm_ckpt_out: .* is out_dir itself"):
        train_stage(
            run,
            make_task("toy", TOY),
            {**TRAIN, "ckpt_out": str(out / "graph.pt")},
            seed=0,
            device="cpu",
            ckpt_out=out,
            ckpt_param="dfm_ckpt_out",
            progress=False,
        )
    run.abort()


def test_baselines_take_the_graph_tasks_data_keys_and_their_own_model():
    graph = {
        "data": "kitti",
        "root": "r",
        "max_corr": 64,
        "sigma_px": 0.5,
        "outlier_ratio": 0.2,
        "refiner_ckpt": "ddpm.pt",
        "depth_cache": "c",
        "model": {"k_knn": 8},
    }
    dsac = {"hypotheses": 16}
    p = baseline_params(graph, dsac)
    assert not set(GRAPH_ONLY) - {"model"} & set(p)
    assert p == {"data": "kitti", "root": "r", "max_corr": 64, "sigma_px": 0.5, "outlier_fraction": 0.2, "model": dsac}
    assert p["model"] is not dsac and graph["model"] == {"k_knn": 8}  # copies, nothing changed


@pytest.fixture(scope="module")
def tartan_root(tmp_path_factory):
    cfg = from_dict(RenderConfig, {"n_frames": 6, "height": 480, "width": 640, "texture_size": 64, "seed": 1})
    root = tmp_path_factory.mktemp("tartan_ft")
    render_tartanair_layout(root, cfg, progress=False)
    return root / "neighborhood" / "Easy" / "P000"


def test_the_finetune_moves_the_graph_task_to_tartanair_frames_outside_the_test_frames(tartan_root):
    graph = {"data": "kitti", "root": "kitti", "seqs": ["00"], "frames": "0:50", "depth_cache": "c", "sigma_px": 0.5}
    p = tartanair_finetune_params(graph, str(tartan_root), "-3:", "0:3")
    assert p == {
        **graph,
        "data": "tartanair",
        "root": str(tartan_root),
        "frames": "-3:",
        "seqs": None,
        "depth_cache": None,
    }
    assert graph["data"] == "kitti"
    # "-4:" of 6 frames is 2:6, which shares frame 2 with the test frames 0:3
    with pytest.raises(ConfigError, match="finetune_frames.*finetune_test_frames"):
        tartanair_finetune_params(graph, str(tartan_root), "-4:", "0:3")


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return tiny_kitti_sequence(tmp_path_factory.mktemp("kitti_ho"))


class _ExactMatcher:
    """A grid of frame i matched to its exact position in frame i + 1 (rendered depth), scored by
    its row so that a cut to the best N keeps the top rows."""

    def __init__(self, seq) -> None:
        self.seq, self.frame = seq, 0

    def match(self, img0, img1):
        i = next(k for k in range(len(self.seq)) if np.array_equal(self.seq.load_left(k), img0))
        H, W = self.seq.image_size
        u, v = np.meshgrid(np.arange(4, W, 16.0), np.arange(4, H, 16.0))
        x0 = np.c_[u.ravel(), v.ravel()]
        x1, ok = true_positions(x0, self.seq.load_depth(i), self.seq.K, self.seq.T_i_j(i, i + 1))
        return Correspondences(x0[ok], x1[ok], -x0[ok, 1])


class _Counted:
    """A refiner that leaves the matches as they are and counts how many were made."""

    made = 0

    def __init__(self) -> None:
        _Counted.made += 1

    def refine(self, img0, img1, corr, K):
        return corr


class _Halve:
    """A refiner that halves the noise the comparison adds (it knows the exact grid's noise-free x1)."""

    def __init__(self, matcher) -> None:
        self.matcher = matcher

    def refine(self, img0, img1, corr, K):
        exact = self.matcher.match(img0, img1)
        n = len(corr)  # the noisy matches are the exact ones in the same order, maybe cut
        x0 = exact.x0[np.argsort(-exact.scores, kind="stable")][:n] if n < len(exact) else exact.x0
        x1 = exact.x1[np.argsort(-exact.scores, kind="stable")][:n] if n < len(exact) else exact.x1
        return Correspondences((corr.x0 + x0) / 2, (corr.x1 + x1) / 2, corr.scores)


def test_the_refiner_comparison_runs_the_refiner_and_its_prior_on_every_matcher(seq):
    pairs = consecutive_pairs(seq, 2)
    exact = _ExactMatcher(seq)
    matchers = {"exact": exact, "other": _ExactMatcher(seq)}
    _Counted.made = 0
    held = compare_refiners(
        seq, pairs, matchers, refiner=lambda: _Halve(exact), prior=_Counted, noise_px=1.0, seed=4, max_corr=10
    )
    assert _Counted.made == 2, "a fresh prior per matcher"
    full = len(exact.match(seq.load_left(0), seq.load_left(1)))
    assert full > 10 and held.rows[0]["n"] == full, "the trained-on matcher's matches are all kept"
    assert [r["n"] for r in held.others["other"]["per_pair"]] == [10, 10], "the others' cut to max_corr"
    # the prior changes nothing; halving the noise of both points quarters the Sampson distance
    assert held.prior["reduction_pct"] == pytest.approx(0.0, abs=1e-9)
    assert held.summary["mean_initial_sampson_px2"] > 0.1
    for s in (held.summary, held.others["other"]):
        assert s["reduction_pct"] == pytest.approx(75.0, abs=1.0) and s["pairs_improved"] == 2
    np.testing.assert_allclose(held.initial, [r["initial_sampson_px2"] for r in held.rows])
    rec = held.to_json()
    assert set(rec) == {"held_out", "initial_sampson_px2", "refined_sampson_px2", "held_out_other_matchers"}
    assert not any(k.startswith("x") for r in rec["held_out"]["per_pair"] for k in r), "no keypoints in the JSON"
    assert rec["held_out"]["noise_px"] == 1.0 and rec["held_out"]["consensus"] == held.prior
    lines = held.lines()
    assert lines[0].startswith(f"held-out {seq.name}: mean GT-F Sampson") and "other matches" in lines[1]
