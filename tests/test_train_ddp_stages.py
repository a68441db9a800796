"""Every training stage (matcher, ddpm, graph, dsac, dfm) runs under torchrun with 2 gloo
processes on CPU and writes a loadable checkpoint; tiny data, all five in one launch."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from epidiff.config import from_dict
from epidiff.data.render import RenderConfig, render_kitti_layout
from epidiff.train import load_checkpoint
from helpers import run_torchrun_stages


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


def _params_file(task: str, task_params: dict, tmp) -> Path:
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
    return params


def test_every_stage_trains_under_torchrun_2_processes(tiny_render, tmp_path):
    matcher = dict(
        roots=[{"layout": "kitti", "root": str(tiny_render), "seqs": ["00", "01"]}],
        image_hw=[96, 320],
        max_baseline=1,
        val_fraction=0.5,
        model=dict(top_k=32),
    )
    stages = {**STAGES, "matcher": matcher}
    run_torchrun_stages({t: _params_file(t, p, tmp_path) for t, p in stages.items()}, timeout=600)
    for task in stages:
        ckpt = load_checkpoint(tmp_path / f"{task}.pt")
        assert ckpt["task"] == task and ckpt["world_size"] == 2, task
        assert len(ckpt["history"]) == 1, task
