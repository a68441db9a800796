"""Import path of the training loop's public names (:mod:`epidiff.train.loop` and the modules it uses).

Tasks, their registry and the static task table: :mod:`epidiff.train.task_registry`;
:class:`TrainConfig`, :class:`TrainResult`, the schedule: :mod:`epidiff.train.config`; moving
batches: :mod:`epidiff.train.batches`; the loop itself: :mod:`epidiff.train.loop`.
"""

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
    "epoch_lr",
    "register_task",
    "make_task",
    "registered_tasks",
    "seed_everything",
    "train",
    "to_device",
    "history_without_timing",
]
