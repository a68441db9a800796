"""Pieces shared by several test modules (pytest puts ``tests/`` on the import path)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch


def load_script(name: str, module_name: str):
    """``scripts/<name>.py`` imported as module ``module_name`` (a fresh module each call)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        module_name, Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def checkpoint_state(model: torch.nn.Module, task: str, task_params: dict, **extra) -> dict:
    """A complete training-checkpoint state as ``save_checkpoint`` wants it."""
    return dict(
        task=task,
        task_params=task_params,
        train_config={},
        model=model.state_dict(),
        optimizer={},
        epoch=1,
        global_step=1,
        rng={},
        history=[],
        best_val=0.0,
        best_epoch=1,
        git_commit="unknown",
        data={},
        world_size=1,
        **extra,
    )


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_torchrun(task: str, params: Path, timeout: float, imports: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """``python -m epidiff.train TASK --params PARAMS [--import M ...]`` under torchrun: 2 gloo processes
    on this node, one thread each (``imports``: modules of tests/ that register tasks); fails the test
    (with the tail of both streams) unless it exits 0."""
    extra = [a for m in imports for a in ("--import", m)]
    return _torchrun(["-m", "epidiff.train", task, "--params", str(params), "--no-progress", *extra], timeout)


def run_torchrun_stages(stages: dict[str, Path], timeout: float) -> subprocess.CompletedProcess:
    """The training command of every ``{task: params}`` in turn, in ONE torchrun launch of 2 gloo
    processes (``tests/train_stages_script.py``); fails the test unless it exits 0."""
    script = Path(__file__).with_name("train_stages_script.py")
    return _torchrun([str(script), *(f"{t}={p}" for t, p in stages.items())], timeout)


def _torchrun(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    tests = str(Path(__file__).resolve().parent)  # the tasks tests/ registers (--import)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (tests, env.get("PYTHONPATH")) if p)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc_per_node=2"]
    cmd += ["--master_addr=127.0.0.1", f"--master_port={free_port()}", *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def noisy_box_pair(seed: int, outliers: float = 0.2, sigma_px: float = 0.7):
    """A 300-point synthetic two-view pair (``two_view`` of a box scene) with Gaussian pixel noise and
    a fraction of uniform outliers in image j: ``(view, x0, x1, bad)``, ``bad`` the outlier mask."""
    from epidiff.train.tasks.synthetic import BoxScene, two_view

    rng = np.random.default_rng(seed)
    v = two_view(rng, 300, BoxScene(y_half=5.0), rot_sigma=0.05, t_sigma=0.3)
    x0 = v.x0 + rng.normal(0, sigma_px, v.x0.shape)
    x1 = v.x1 + rng.normal(0, sigma_px, v.x1.shape)
    bad = rng.random(len(x0)) < outliers
    x1[bad] = rng.uniform([0, 0], [640, 480], (int(bad.sum()), 2))
    return v, x0, x1, bad


def tiny_kitti_sequence(root: Path, seq: str = "10"):
    """A three-frame 120x320 KITTI-layout rendering under ``root``, loaded with its depth."""
    from epidiff.config import from_dict
    from epidiff.data.kitti import load_kitti_sequence
    from epidiff.data.render import RenderConfig, render_kitti_layout

    cfg = from_dict(RenderConfig, {"n_frames": 3, "height": 120, "width": 320, "texture_size": 128, "seed": 2})
    render_kitti_layout(root, [seq], cfg, progress=False)
    return load_kitti_sequence(root, seq, depth=True)
