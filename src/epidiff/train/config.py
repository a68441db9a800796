"""Training-loop parameters and results: :class:`TrainConfig` (checked), :class:`TrainResult`, the
learning-rate schedule, and which parameters a resumed run may change.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from epidiff.config import to_dict
from epidiff.errors import CheckpointError, ConfigError

__all__ = ["TrainConfig", "TrainResult", "epoch_lr", "history_without_timing", "check_resume"]


_FLOAT_RE = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def _check(cond: bool, field: str, expected: str, got: Any) -> None:
    if not cond:
        raise ConfigError(f"TrainConfig.{field}: expected {expected}, got {got!r}")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


@dataclass(frozen=True)
class TrainConfig:
    """Training-loop parameters (build with ``epidiff.config.from_dict``; unknown keys raise).

    Attributes:
        epochs: number of epochs (>= 1).
        batch_size: GLOBAL batch size; each of the ``WORLD_SIZE`` processes takes
            ``batch_size // WORLD_SIZE`` (must divide).
        lr: AdamW learning rate (the peak of the schedule).
        lr_schedule: ``"constant"``, or ``"cosine"``: epoch e of E runs at
            ``lr (r + (1 - r) (1 + cos(pi (e - 1) / E)) / 2)``, r = ``lr_final_ratio`` (Loshchilov &
            Hutter 2017, without restarts; a function of the epoch, so resuming continues it).
        lr_final_ratio: r, the fraction of ``lr`` the cosine schedule approaches.
        weight_decay: AdamW decoupled weight decay.
        grad_clip: max global L2 norm of the gradients; None = no clipping.
        seed: seed of every RNG (model init, shuffling, workers).
        device: ``"cpu"``, ``"cuda"`` (``cuda:LOCAL_RANK`` under torchrun) or ``"cuda:N"``.
        num_workers: DataLoader worker processes per training process.
        ckpt_out: best checkpoint path (relative paths are under the repository root); the
            end-of-epoch checkpoint goes beside it as ``<stem>.last.pt``. Required.
        resume: continue from ``<stem>.last.pt`` when it exists (fresh start otherwise).
        init_from: a checkpoint of this task's model whose weights start the training (a
            fine-tune, e.g. Stage 3 on TartanAir from its KITTI checkpoint); the optimizer,
            history and epochs start afresh. A resumed run takes the weights of its
            ``.last.pt`` instead. None: the task's initialisation.
        max_steps_per_epoch: cap on optimisation steps per epoch; None = the full epoch.
        log_every: steps between progress-bar / log updates of the running loss.
        amp: mixed precision (bfloat16 autocast, float16 + GradScaler without bf16); CUDA only.
        deterministic: ``torch.use_deterministic_algorithms(True)`` and deterministic cuDNN
            (CPU training is deterministic either way).
    """

    epochs: int = 10
    batch_size: int = 8
    lr: float = 1e-4
    lr_schedule: str = "constant"
    lr_final_ratio: float = 0.01
    weight_decay: float = 0.0
    grad_clip: float | None = None
    seed: int = 0
    device: str = "cpu"
    num_workers: int = 0
    ckpt_out: str | None = None
    resume: bool = False
    init_from: str | None = None
    max_steps_per_epoch: int | None = None
    log_every: int = 10
    amp: bool = False
    deterministic: bool = False

    def __post_init__(self) -> None:
        for f in ("lr", "lr_final_ratio", "weight_decay", "grad_clip"):
            v = getattr(self, f)
            if _is_int(v) or (isinstance(v, str) and _FLOAT_RE.match(v.strip())):
                # ints, and YAML 1.1 readers' strings such as "1e-4" (yaml.safe_load, papermill)
                object.__setattr__(self, f, float(v))
        _check(_is_int(self.epochs) and self.epochs >= 1, "epochs", "an integer >= 1", self.epochs)
        _check(_is_int(self.batch_size) and self.batch_size >= 1, "batch_size", "an integer >= 1", self.batch_size)
        _check(isinstance(self.lr, float) and self.lr > 0 and math.isfinite(self.lr), "lr", "a number > 0", self.lr)
        _check(self.lr_schedule in ("constant", "cosine"), "lr_schedule", "'constant' or 'cosine'", self.lr_schedule)
        _check(
            isinstance(self.lr_final_ratio, float) and 0 <= self.lr_final_ratio <= 1,
            "lr_final_ratio",
            "a number in [0, 1]",
            self.lr_final_ratio,
        )
        _check(
            isinstance(self.weight_decay, float) and self.weight_decay >= 0,
            "weight_decay",
            "a number >= 0",
            self.weight_decay,
        )
        _check(
            self.grad_clip is None or (isinstance(self.grad_clip, float) and self.grad_clip > 0),
            "grad_clip",
            "None or a number > 0",
            self.grad_clip,
        )
        _check(_is_int(self.seed) and 0 <= self.seed < 2**63, "seed", "an integer >= 0", self.seed)
        _check(isinstance(self.device, str), "device", "'cpu', 'cuda' or 'cuda:N'", self.device)
        _check(_is_int(self.num_workers) and self.num_workers >= 0, "num_workers", "an integer >= 0", self.num_workers)
        _check(
            self.ckpt_out is None or (isinstance(self.ckpt_out, str) and self.ckpt_out != ""),
            "ckpt_out",
            "a file path",
            self.ckpt_out,
        )
        _check(
            self.init_from is None or (isinstance(self.init_from, str) and self.init_from != ""),
            "init_from",
            "None or a checkpoint path",
            self.init_from,
        )
        _check(
            self.max_steps_per_epoch is None or (_is_int(self.max_steps_per_epoch) and self.max_steps_per_epoch >= 1),
            "max_steps_per_epoch",
            "None or an integer >= 1",
            self.max_steps_per_epoch,
        )
        _check(_is_int(self.log_every) and self.log_every >= 1, "log_every", "an integer >= 1", self.log_every)
        for f in ("resume", "amp", "deterministic"):
            _check(isinstance(getattr(self, f), bool), f, "true or false", getattr(self, f))


# TrainConfig fields that may change between an interrupted run and its resumption.
RESUME_FREE_FIELDS = frozenset({"epochs", "device", "num_workers", "ckpt_out", "resume", "log_every"})
TIMING_KEYS = ("seconds", "samples_per_s")


@dataclass
class TrainResult:
    """What :func:`train` returns.

    Attributes:
        history: one dict per epoch: ``epoch`` (1-based), ``train_<key>`` and ``val_<key>`` (mean
            per-sample loss of each key over the epoch, all ranks), ``lr``, ``seconds`` (wall
            time of the epoch) and ``samples_per_s`` (training samples per second, all ranks).
        best_path: checkpoint of the epoch with the lowest ``val_total``.
        last_path: checkpoint written at the end of the last epoch.
        best_val: the lowest ``val_total``.
        best_epoch: its epoch.
    """

    history: list[dict[str, float]]
    best_path: Path
    last_path: Path
    best_val: float
    best_epoch: int = 0


def epoch_lr(cfg: TrainConfig, epoch: int) -> float:
    """Learning rate of epoch ``epoch`` (1-based) under ``cfg.lr_schedule``."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    r = cfg.lr_final_ratio
    return cfg.lr * (r + (1 - r) * 0.5 * (1 + math.cos(math.pi * (epoch - 1) / cfg.epochs)))


def history_without_timing(history: Sequence[Mapping[str, float]]) -> list[dict[str, float]]:
    """``history`` without the wall-clock fields (what a resumed run reproduces exactly)."""
    return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in history]


def _jsonable(x: Any) -> Any:
    return json.loads(json.dumps(x))


def check_resume(ckpt: Mapping[str, Any], task_name: str, cfg: TrainConfig, params: dict, path: Path) -> None:
    """Raise ``CheckpointError`` when checkpoint ``ckpt`` at ``path`` is not a run of this task and configuration."""
    problems = []
    if ckpt["task"] != task_name:
        problems.append(f"task {ckpt['task']!r} != {task_name!r}")
    if _jsonable(ckpt["task_params"]) != _jsonable(params):
        old, new = ckpt["task_params"], params
        diff = sorted(k for k in set(old) | set(new) if _jsonable(old.get(k)) != _jsonable(new.get(k)))
        problems.append(f"task parameters differ in {diff}")
    new_cfg = to_dict(cfg)
    # a field added after the checkpoint was written ran at its default there
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    old_cfg = {k: ckpt["train_config"].get(k, defaults.get(k)) for k in new_cfg}
    diff = sorted(k for k in new_cfg if k not in RESUME_FREE_FIELDS and _jsonable(old_cfg[k]) != _jsonable(new_cfg[k]))
    if diff:
        problems.append("TrainConfig differs in " + ", ".join(f"{k} ({old_cfg[k]!r} -> {new_cfg[k]!r})" for k in diff))
    if problems:
        raise CheckpointError(f"{path}: cannot resume: {'; '.join(problems)} (resume=false starts afresh)")
