"""A training notebook's stage: train one task into a notebook's run folder, and what its
``metrics.json`` records of the training.

Notebooks 02-04 write into a :class:`~epidiff.io.run_folders.RunFolder`: training writes its
checkpoints beside the run, in ``<out_dir>.resume/`` (where ``resume`` finds ``.last.pt`` after
a kill), and the best checkpoint is adopted into the run folder, which replaces ``out_dir`` in
one step when the notebook finishes. :func:`train_stage` does these steps for one task.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from epidiff.config import from_dict, to_dict
from epidiff.io.run_folders import RunFolder

from .config import TrainConfig, TrainResult
from .loop import train
from .task_registry import Task

__all__ = ["StageRun", "train_stage"]


@dataclass(frozen=True)
class StageRun:
    """One trained task of a training notebook.

    Attributes:
        task: the task trained.
        config: the trainer's configuration (seed, device and the checkpoint path filled in).
        result: what :func:`~epidiff.train.train` returned (``best_path`` is the checkpoint as
            training wrote it, usable before the run folder is committed).
        checkpoint: where the best checkpoint lies once the run folder is committed.
    """

    task: Task
    config: TrainConfig
    result: TrainResult
    checkpoint: Path

    @property
    def train_seconds(self) -> float:
        """Wall time of the training epochs of this run (resumed epochs included)."""
        return float(sum(h["seconds"] for h in self.result.history))

    def summary(self, name: str) -> str:
        """One line: the best epoch, its validation loss, the training time, the checkpoint."""
        r = self.result
        return (
            f"{name}: best epoch {r.best_epoch} (val_total {r.best_val:.4g}), {self.train_seconds:.1f} s of "
            f"training; checkpoint {r.best_path}"
        )

    def to_json(self) -> dict[str, Any]:
        """The training's record in ``metrics.json``: history, best epoch and validation loss,
        training time, the committed and the last checkpoint, the task's parameters and the
        trainer's configuration."""
        r = self.result
        return {
            "history": r.history,
            "best_epoch": r.best_epoch,
            "best_val_total": r.best_val,
            "train_seconds": self.train_seconds,
            "checkpoint": str(self.checkpoint),
            "last_checkpoint": str(r.last_path),
            "task_params": getattr(self.task, "params", {}),
            "train_config": to_dict(self.config),
        }


def train_stage(
    run: RunFolder,
    task: Task,
    train_params: Mapping[str, Any],
    *,
    seed: int,
    device: str,
    ckpt_out: str | os.PathLike[str] | None = None,
    ckpt_param: str = "train.ckpt_out",
    progress: bool = True,
    **fields: Any,
) -> StageRun:
    """Train ``task`` into ``run`` and adopt its best checkpoint into the run folder.

    Args:
        run: the notebook's run folder.
        task: the task to train.
        train_params: the notebook's ``train`` mapping (:class:`TrainConfig` fields; its
            ``ckpt_out`` and ``resume`` say where the checkpoint goes and whether to resume).
        seed, device: the notebook's, set in the trainer's configuration.
        ckpt_out: the checkpoint parameter of this task when it is not ``train_params``'s
            ``ckpt_out`` (a second model of the notebook).
        ckpt_param: that parameter's name, for the errors.
        progress: tqdm progress bars.
        **fields: further :class:`TrainConfig` fields for this task (``epochs``, ``init_from``).

    Returns:
        The :class:`StageRun`.

    Raises:
        ConfigError: an unknown trainer field or a bad checkpoint path (naming the parameter).
    """
    dst = train_params["ckpt_out"] if ckpt_out is None else ckpt_out
    work = run.train_path(dst, train_params["resume"], param=ckpt_param)
    values = {**train_params, **fields, "seed": int(seed), "device": device, "ckpt_out": str(work)}
    cfg = from_dict(TrainConfig, values)
    result = train(task, cfg, progress=progress)
    return StageRun(task, cfg, result, run.final_path(run.adopt(result.best_path, dst)))
