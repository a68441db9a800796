"""A toy task that SIGKILLs its own process after one epoch's checkpoint: the hard crash of the
resumption test, kept out of the toy task itself.

``python -m epidiff.train toy_crash --import toy_crash --set task.die_after_epoch=N`` (with this
folder on ``PYTHONPATH``) trains the ``"toy"`` task and, once the checkpoint of epoch ``N`` is
written, kills itself at its next training step (a crash in the middle of epoch ``N + 1``). Its
checkpoints are the ``"toy"`` task's: ``die_after_epoch`` is not stored in them.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import torch

from epidiff.train import register_task
from toy_task import ToyRegressionTask


class CrashingToyTask(ToyRegressionTask):
    """:class:`toy_task.ToyRegressionTask` that dies after epoch ``die_after_epoch``."""

    def __init__(self, params: dict[str, Any] | None = None) -> None:
        params = dict(params or {})
        self.die_after_epoch = params.pop("die_after_epoch", None)
        super().__init__(params)
        self._armed = False

    def loss(self, model: torch.nn.Module, batch: Any) -> dict[str, torch.Tensor]:
        """The toy loss; SIGKILL first once armed (training steps only)."""
        if self._armed and model.training:
            os.kill(os.getpid(), signal.SIGKILL)
        return super().loss(model, batch)

    def on_epoch_end(self, epoch: int, last_path: Path) -> None:
        """Arm the crash once the checkpoint of epoch ``die_after_epoch`` exists."""
        if epoch == self.die_after_epoch:
            self._armed = True


@register_task("toy_crash")
def make_crashing_toy_task(params: dict[str, Any]) -> CrashingToyTask:
    """Factory registered as ``"toy_crash"`` (its checkpoints name the ``"toy"`` task)."""
    return CrashingToyTask(params)
