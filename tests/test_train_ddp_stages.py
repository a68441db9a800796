"""Every training stage (matcher, ddpm, graph, dsac, dfm) runs under torchrun with 2 gloo
processes on CPU (issue 7) and writes a loadable checkpoint; one test per stage, tiny data."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest
import yaml

from epidiff.config import from_dict
from epidiff.data.render import RenderConfig, render_kitti_layout
from epidiff.train import load_checkpoint


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes=1",
        "--nproc_per_node=2",
        "--master_addr=127.0.0.1",
        f"--master_port={_free_port()}",
        "-m",
        "epidiff.train",
        task,
        "--params",
        str(params),
        "--no-progress",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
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
        model=dict(sinkhorn_iters=5, top_k=32),
    )
    ckpt = _torchrun("matcher", params, tmp_path)
    assert ckpt["task"] == "matcher" and ckpt["world_size"] == 2 and len(ckpt["history"]) == 1
