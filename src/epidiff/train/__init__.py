"""Training machinery shared by the three EpiDiffVO stages (matcher, DDPM refiner, graph/SVD).

A stage implements the :class:`Task` protocol and registers a factory with
:func:`register_task`; :func:`train` runs it on one process or under ``torchrun`` (DDP).
Checkpoints (:mod:`epidiff.train.checkpoint`) are atomic, carry their provenance and let an
interrupted run resume, per epoch, to the same result. Command line: ``python -m epidiff.train
TASK --params file.yaml`` (or ``--profile PROFILE``).
"""

from .checkpoint import last_path_for, load_checkpoint, load_model_from_checkpoint, save_checkpoint
from .distributed import DistInfo, dist_info_from_env, resolve_device
from ..seeding import seed_everything
from .batches import to_device
from .config import TrainConfig, TrainResult, epoch_lr, history_without_timing
from .loop import train
from .task_registry import Task, TaskBase, make_task, register_task, registered_tasks

__all__ = [
    "Task",
    "TaskBase",
    "TrainConfig",
    "TrainResult",
    "train",
    "epoch_lr",
    "register_task",
    "make_task",
    "registered_tasks",
    "seed_everything",
    "resolve_device",
    "to_device",
    "history_without_timing",
    "load_checkpoint",
    "load_model_from_checkpoint",
    "save_checkpoint",
    "last_path_for",
    "DistInfo",
    "dist_info_from_env",
]
