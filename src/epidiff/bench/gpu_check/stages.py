"""Training one stage of the check: its steps timed and logged, its measurements, its loss plot."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from .machine import peak_rss_mb
from .settings import STAGES, WARMUP_STEPS, steps_plan

__all__ = ["StepLog", "train_cfg", "train_stage", "plot_loss"]


class StepLog:
    """A :class:`~epidiff.train.task_registry.Task` wrapper that records every training step (the mean
    total loss of its batch, its batch size, the wall clock when its forward pass is done) and
    every validation batch (batch size and clock); CUDA is synchronised before each clock.
    Everything else is the wrapped task's."""

    def __init__(self, task: Any, sync_cuda: bool) -> None:
        self._task, self._sync = task, sync_cuda
        self.segments: list[list[float]] = []  # per training epoch: step clocks
        self.losses: list[Any] = []
        self.batches: list[int] = []
        self.val_segments: list[list[tuple[float, int]]] = []  # per validation: (clock, batch size)
        self._training: bool | None = None

    def __getattr__(self, name: str) -> Any:
        if name == "_task":
            raise AttributeError(name)
        return getattr(self._task, name)

    def loss(self, model: Any, batch: Any) -> dict:
        import torch

        out = self._task.loss(model, batch)
        if self._sync:
            torch.cuda.synchronize()
        now, n = time.perf_counter(), int(out["total"].shape[0])
        if model.training:
            if self._training is not True:
                self.segments.append([])
            self.segments[-1].append(now)
            self.losses.append(out["total"].detach().float().mean())
            self.batches.append(n)
        else:
            if self._training is not False:
                self.val_segments.append([])
            self.val_segments[-1].append((now, n))
        self._training = bool(model.training)
        return out

    def step_seconds(self) -> list[float]:
        """Wall seconds of the steps after :data:`WARMUP_STEPS` of the first epoch (all steps
        when that leaves none); a step is the time between two consecutive step clocks."""
        diffs = [list(np.diff(s)) for s in self.segments]
        steady = [d for k, seg in enumerate(diffs) for d in (seg[WARMUP_STEPS:] if k == 0 else seg)]
        return steady or [d for seg in diffs for d in seg]

    def val_seconds_per_pair(self) -> float:
        """Validation seconds per pair from the second batch of each validation on (the first
        carries the end-of-training work of the task, e.g. precise BatchNorm); NaN without one."""
        t = sum(seg[k][0] - seg[k - 1][0] for seg in self.val_segments for k in range(1, len(seg)))
        n = sum(seg[k][1] for seg in self.val_segments for k in range(1, len(seg)))
        return t / n if n else float("nan")

    def loss_values(self) -> list[float]:
        import torch

        return torch.stack(self.losses).cpu().tolist() if self.losses else []


def train_cfg(
    s: dict, device: str, ckpt: Path, epochs: int, per_epoch: int, num_workers: int | None
) -> tuple[Any, dict[str, Any]]:
    """The stage's TrainConfig as its notebook builds it from the profile's ``train`` (``seed``
    and ``device`` filled in), and the check's overrides of that mapping."""
    from ...config import from_dict
    from ...train import TrainConfig

    over: dict[str, Any] = {
        "epochs": int(epochs),
        "max_steps_per_epoch": int(per_epoch),
        "ckpt_out": str(ckpt),
        "resume": False,
        "amp": device.startswith("cuda"),
    }
    if num_workers is not None:
        over["num_workers"] = int(num_workers)
    return from_dict(TrainConfig, {**s["train"], "seed": int(s["seed"]), "device": device, **over}), over


def train_stage(
    stage: str, task: Any, s: dict, device: str, ckpt: Path, steps: int, num_workers: int | None, plots: Path
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Build the stage's data, train it for ``steps`` steps, measure it, plot its loss; returns the
    measurements and the check's overrides of the profile's ``train`` (:func:`train_cfg`)."""
    import torch

    from ...train import train

    t0 = time.perf_counter()
    n_train, n_val = len(task.train_dataset()), len(task.val_dataset())  # datasets built (and matched) once, here
    data_s = time.perf_counter() - t0
    batch = int(s["train"]["batch_size"])
    epochs, per_epoch = steps_plan(steps, math.ceil(n_train / batch))
    cfg, over = train_cfg(s, device, ckpt, epochs, per_epoch, num_workers)
    cuda = device.startswith("cuda")
    dev = torch.device(device)
    if cuda:
        torch.cuda.synchronize(dev)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(dev)
    log = StepLog(task, cuda)
    t1 = time.perf_counter()
    res = train(log, cfg, params=task.params, progress=True)
    if cuda:
        torch.cuda.synchronize(dev)
    wall = time.perf_counter() - t1
    hist = res.history
    batches = np.array(log.batches, float)
    per_ep_n = [
        sum(log.batches[sum(len(x) for x in log.segments[:k]) :][: len(seg)]) for k, seg in enumerate(log.segments)
    ]
    t_train = [n / h["samples_per_s"] for n, h in zip(per_ep_n, hist)]
    over_s = [h["seconds"] - t for h, t in zip(hist, t_train)]  # validation + end-of-epoch work
    val_pair_s = log.val_seconds_per_pair()
    if not math.isfinite(val_pair_s):  # one batch per validation: all of it counted per pair (an upper bound)
        val_pair_s, fixed_s = float(np.mean(over_s)) / n_val, 0.0
    else:
        fixed_s = max(float(np.mean(over_s)) - n_val * val_pair_s, 0.0)
    steady = log.step_seconds()
    steady_s = float(np.mean(steady)) if steady else float("nan")
    losses = log.loss_values()
    plot = plot_loss(stage, losses, hist, per_epoch, plots / f"loss_{stage}")
    rec = {
        "task": stage,
        "profile": f"params/paper/{STAGES[stage][0]}.yaml",
        "batch_size": batch,
        "image_hw": list(getattr(getattr(task, "cfg", None), "image_hw", ())) or None,
        "steps": len(log.batches),
        "epochs": epochs,
        "steps_per_epoch": per_epoch,
        "train_pairs": n_train,
        "val_pairs": n_val,
        "amp": cfg.amp,
        "num_workers": cfg.num_workers,
        "pairs_per_s": float(batches.sum() / sum(t_train)),
        "s_per_step": float(sum(t_train) / len(log.batches)),
        "steady_s_per_step": steady_s,
        "steady_pairs_per_s": float(batch / steady_s),
        "val_s_per_pair": val_pair_s,
        "epoch_fixed_s": fixed_s,
        "val_s_per_epoch": float(np.mean(over_s)),
        "peak_gpu_mem_mb": torch.cuda.max_memory_allocated(dev) / 2**20 if cuda else None,
        "peak_gpu_reserved_mb": torch.cuda.max_memory_reserved(dev) / 2**20 if cuda else None,
        "peak_rss_mb": peak_rss_mb(),
        "data_s": data_s,
        "data_s_per_pair": data_s / (n_train + n_val),
        "train_wall_s": wall,
        "loss_per_step": losses,
        "history": hist,
        "checkpoint": str(res.best_path),
        "plot": str(plot),
    }
    return rec, over


def plot_loss(stage: str, losses: list[float], hist: list[dict], per_epoch: int, path: Path) -> Path:
    from ...plotting import save_figure
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    ax.plot(np.arange(1, len(losses) + 1), losses, lw=1, label="train total, per step")
    ends = [per_epoch * h["epoch"] for h in hist]
    ax.plot(ends, [h["train_total"] for h in hist], "o", label="train total, epoch mean")
    ax.plot(ends, [h["val_total"] for h in hist], "s", label="val total")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(f"{stage}: {len(losses)} steps")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, formats=("png",))[0]
