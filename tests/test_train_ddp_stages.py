"""Every training stage (matcher, ddpm, graph, dsac, dfm) runs under torchrun with 2 gloo
processes on CPU and writes a loadable checkpoint; one test per stage, tiny data."""

from __future__ import annotations

import pytest
import yaml

from epidiff.config import from_dict
from epidiff.data.render import RenderConfig, render_kitti_layout
from epidiff.train import load_checkpoint
from helpers import run_torchrun


@pytest.fixture(scope="module")
def tiny_render(tmp_path_factory):
    root = tmp_path_factory.mktemp("render") / "kitti"
    render_kitti_layout(
        root, seqs=("00", "01"), cfg=from_dict(RenderConfig, height=96, width=320, n_frames=6), progress=False
    )
    return root


SYNTH = dict(data="synthetic", synthetic_pairs=8, synthetic_points=48)
STAGES = {
    "ddpm": dict(SYNTH, model=dict(d_model=16, n_layers=1, num_steps=10, ddim_steps=2)),
    "graph": dict(SYNTH, model=dict(d_model=16, n_layers=1)),
    "dsac": dict(SYNTH),
    "dfm": dict(SYNTH),
}


def _torchrun(task: str, task_params: dict, tmp) -> dict:
    params = tmp / f"{task}.yaml"
    train = {
        "epochs": 1,
        "batch_size": 4,
        "lr": 1e-3,
        "seed": 0,
        "ckpt_out": str(tmp / f"{task}.pt"),
        "max_steps_per_epoch": 1,
    }
    params.write_text(yaml.safe_dump({"train": train, "task": task_params}))
    run_torchrun(task, params, timeout=300)
    return load_checkpoint(tmp / f"{task}.pt")


@pytest.mark.parametrize("task", sorted(STAGES))
def test_stage_trains_under_torchrun_2_processes(task, tmp_path):
    ckpt = _torchrun(task, STAGES[task], tmp_path)
    assert ckpt["task"] == task and ckpt["world_size"] == 2
    assert len(ckpt["history"]) == 1


def test_matcher_trains_under_torchrun_2_processes(tiny_render, tmp_path):
    params = dict(
        roots=[{"layout": "kitti", "root": str(tiny_render), "seqs": ["00", "01"]}],
        image_hw=[96, 320],
        max_baseline=1,
        val_fraction=0.5,
        model=dict(top_k=32),
    )
    ckpt = _torchrun("matcher", params, tmp_path)
    assert ckpt["task"] == "matcher" and ckpt["world_size"] == 2 and len(ckpt["history"]) == 1
