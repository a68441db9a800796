"""The training loop shared by the three EpiDiffVO stages (matcher, DDPM refiner, graph/SVD).

A stage plugs in as a :class:`Task` (model, datasets, collate, per-sample losses, data
description) registered under a name; :func:`train` does the rest: seeding, device, optional
DistributedDataParallel under ``torchrun``, AdamW, gradient clipping, AMP on CUDA, progress
bars, validation every epoch, best-checkpoint selection on the validation ``total`` (the paper
selects on validation loss), atomic checkpoints and exact resumption.

Determinism and resumption (CPU): the model is built right after ``seed_everything(seed)``;
the datasets are built next with the global RNG states put back afterwards
(:func:`epidiff.seeding.preserved_rng`), so a run that fills a match cache and one that reads
it train identically;
the shuffling order and DataLoader worker seeds of epoch ``e`` come from a generator seeded by
``(seed, e, rank)`` alone; the global RNG states (torch, numpy, python; CUDA too) of every rank
are stored in each checkpoint. Resumption is per epoch: ``<stem>.last.pt`` is written at the end
of every epoch, and a run interrupted in epoch ``e`` restarts epoch ``e`` from the end of
epoch ``e - 1``. The resumed run then ends with the same weights and history as an
uninterrupted one (the wall-clock fields ``seconds`` and ``samples_per_s`` aside), provided the
same thread count and hardware.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import json
import logging
import math
import os
import random
import re
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler, Subset

from ..seeding import preserved_rng, seed_everything  # noqa: F401  (re-exported: one seeding for the suite)
from torch.utils.data import default_collate
from tqdm import tqdm

from epidiff.config import to_dict
from epidiff.errors import CheckpointError, ConfigError, DatasetError, EpidiffError
from epidiff.models.registry import describe_model
from epidiff.paths import resolve

from . import checkpoint as ck
from .distributed import (DistInfo, all_gather_objects, barrier, broadcast_object, cleanup_distributed,
                          dist_info_from_env, init_distributed, reduce_sums, resolve_device)

__all__ = ["Task", "TaskBase", "TrainConfig", "TrainResult", "epoch_lr", "register_task", "make_task",
           "registered_tasks", "seed_everything", "train", "to_device", "history_without_timing"]

log = logging.getLogger("epidiff.train")


@runtime_checkable
class Task(Protocol):
    """What a training stage provides. ``loss`` must run the forward pass as ``model(...)`` (the
    DDP wrapper synchronises gradients there) and return per-sample losses ``(B,)`` per key,
    with key ``"total"``; the trainer averages them (``total.mean()`` is back-propagated).

    Optional extras the trainer looks up with ``getattr``: ``on_epoch_end(epoch, last_path)``
    (called on every rank after the end-of-epoch checkpoint is written) and
    ``ddp_find_unused_parameters: bool`` (passed to DistributedDataParallel, default False).
    """

    name: str

    def build_model(self) -> torch.nn.Module: ...
    def train_dataset(self) -> Dataset: ...
    def val_dataset(self) -> Dataset: ...
    def collate(self, items: list) -> Any: ...
    def loss(self, model: torch.nn.Module, batch: Any) -> dict[str, torch.Tensor]: ...
    def describe_data(self) -> dict: ...


class TaskBase:
    """Convenience base: ``collate`` is torch's ``default_collate``; subclasses set ``name``."""

    name: str = "task"

    def collate(self, items: list) -> Any:
        """Stack a list of dataset items with ``torch.utils.data.default_collate``."""
        return default_collate(items)


TaskFactory = Callable[[dict[str, Any]], Task]
_REGISTRY: dict[str, TaskFactory] = {}
# Modules imported on demand by make_task when a name is not registered yet (the only
# modules make_task imports).
_KNOWN_TASK_MODULES: dict[str, str] = {
    "toy": "epidiff.train.toy",
    "matcher": "epidiff.train.tasks.matcher_task",
    "ddpm": "epidiff.train.tasks.ddpm_task",
    "graph": "epidiff.train.tasks.graph_task",
    "dsac": "epidiff.train.tasks.baselines_task",
    "dfm": "epidiff.train.tasks.baselines_task",
}


def register_task(name: str) -> Callable[[TaskFactory], TaskFactory]:
    """Decorator registering ``factory(params: dict) -> Task`` under ``name``.

    Raises:
        ConfigError: ``name`` is already taken by a different factory.
    """
    if not isinstance(name, str) or not name:
        raise ConfigError(f"task name: expected a non-empty string, got {name!r}")

    def deco(factory: TaskFactory) -> TaskFactory:
        old = _REGISTRY.get(name)
        ident = (getattr(factory, "__module__", None), getattr(factory, "__qualname__", None))
        if old is not None and (old.__module__, old.__qualname__) != ident:
            raise ConfigError(f"task {name!r} is already registered by {old.__module__}.{old.__qualname__}")
        _REGISTRY[name] = factory
        return factory

    return deco


def registered_tasks() -> list[str]:
    """Names :func:`make_task` accepts now (importing modules may register more)."""
    return sorted(set(_REGISTRY) | set(_KNOWN_TASK_MODULES))


def make_task(name: str, params: Mapping[str, Any] | None = None) -> Task:
    """Build the task registered as ``name`` from ``params``.

    ``name`` is only looked up: a task not registered yet is imported from the module that
    :data:`_KNOWN_TASK_MODULES` (a constant of this module) names for it, and no other module
    is ever imported, so a name read from a checkpoint cannot run code.

    Raises:
        ConfigError: naming the task and the known names when no such task is registered.
    """
    if not isinstance(name, str):
        raise ConfigError(f"task name: expected a string, got {type(name).__name__}")
    if name not in _REGISTRY and name in _KNOWN_TASK_MODULES:
        try:
            importlib.import_module(_KNOWN_TASK_MODULES[name])
        except ImportError as exc:
            raise ConfigError(f"task {name!r}: its module {_KNOWN_TASK_MODULES[name]} cannot be imported ({exc})") from exc
    if name not in _REGISTRY:
        raise ConfigError(f"task {name!r} is not registered; known: {registered_tasks()} "
                          "(import the module that registers it first)")
    return _REGISTRY[name](dict(params or {}))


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
        _check(isinstance(self.lr_final_ratio, float) and 0 <= self.lr_final_ratio <= 1, "lr_final_ratio",
               "a number in [0, 1]", self.lr_final_ratio)
        _check(isinstance(self.weight_decay, float) and self.weight_decay >= 0, "weight_decay",
               "a number >= 0", self.weight_decay)
        _check(self.grad_clip is None or (isinstance(self.grad_clip, float) and self.grad_clip > 0),
               "grad_clip", "None or a number > 0", self.grad_clip)
        _check(_is_int(self.seed) and 0 <= self.seed < 2**63, "seed", "an integer >= 0", self.seed)
        _check(isinstance(self.device, str), "device", "'cpu', 'cuda' or 'cuda:N'", self.device)
        _check(_is_int(self.num_workers) and self.num_workers >= 0, "num_workers", "an integer >= 0", self.num_workers)
        _check(self.ckpt_out is None or (isinstance(self.ckpt_out, str) and self.ckpt_out != ""),
               "ckpt_out", "a file path", self.ckpt_out)
        _check(self.init_from is None or (isinstance(self.init_from, str) and self.init_from != ""),
               "init_from", "None or a checkpoint path", self.init_from)
        _check(self.max_steps_per_epoch is None or (_is_int(self.max_steps_per_epoch) and self.max_steps_per_epoch >= 1),
               "max_steps_per_epoch", "None or an integer >= 1", self.max_steps_per_epoch)
        _check(_is_int(self.log_every) and self.log_every >= 1, "log_every", "an integer >= 1", self.log_every)
        for f in ("resume", "amp", "deterministic"):
            _check(isinstance(getattr(self, f), bool), f, "true or false", getattr(self, f))


# TrainConfig fields that may change between an interrupted run and its resumption.
_RESUME_FREE_FIELDS = frozenset({"epochs", "device", "num_workers", "ckpt_out", "resume", "log_every"})
_TIMING_KEYS = ("seconds", "samples_per_s")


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


def _epoch_seed(seed: int, epoch: int, rank: int) -> int:
    """Seed of the shuffling / worker-seed generator of one epoch on one rank."""
    return int(np.random.SeedSequence([seed, epoch, rank]).generate_state(1, np.uint64)[0] % 2**63)


def _seed_worker(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: torch seeds each worker; make numpy and random follow."""
    s = torch.initial_seed() % 2**32
    np.random.seed(s)
    random.seed(s)


def to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor inside ``batch`` (dicts, lists, tuples, dataclasses) to ``device``."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=device.type == "cuda")
    if isinstance(batch, Mapping):
        moved = {k: to_device(v, device) for k, v in batch.items()}
        try:
            return type(batch)(moved)  # type: ignore[call-arg]
        except TypeError:
            return moved
    if isinstance(batch, tuple) and hasattr(batch, "_fields"):
        return type(batch)(*(to_device(v, device) for v in batch))
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    if dataclasses.is_dataclass(batch) and not isinstance(batch, type):
        return dataclasses.replace(batch, **{f.name: to_device(getattr(batch, f.name), device)
                                             for f in dataclasses.fields(batch) if f.init})
    return batch


def _per_sample(losses: Any, task_name: str) -> None:
    """Check ``losses`` is ``{key: (B,) tensor}`` with ``"total"`` and one B for all keys."""
    if not isinstance(losses, Mapping) or "total" not in losses:
        raise EpidiffError(f"task {task_name!r}: loss() must return a dict of per-sample tensors with "
                           f"key 'total', got {type(losses).__name__} {list(losses) if isinstance(losses, Mapping) else ''}")
    n = None
    for k, v in losses.items():
        if not isinstance(v, torch.Tensor) or v.ndim != 1 or (n is not None and v.shape[0] != n):
            shape = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise EpidiffError(f"task {task_name!r}: loss()[{k!r}] must be a (B,) tensor of per-sample "
                               f"losses with one B for every key, got {shape}")
        n = v.shape[0]


def _accumulate(sums: dict[str, torch.Tensor], counts: dict[str, int], losses: Mapping[str, torch.Tensor]) -> None:
    for k, v in losses.items():
        s = v.detach().double().sum()
        sums[k] = sums[k] + s if k in sums else s
        counts[k] = counts.get(k, 0) + int(v.shape[0])


def _means(sums: dict[str, torch.Tensor], counts: dict[str, int], device: torch.device) -> tuple[dict[str, float], int]:
    """Global mean per key over all ranks, and the global number of samples of ``total``."""
    g_sums, g_counts = reduce_sums({k: float(v) for k, v in sums.items()}, counts, device)
    means = {k: (g_sums[k] / g_counts[k] if g_counts[k] else float("nan")) for k in g_sums}
    return means, g_counts.get("total", 0)


def _jsonable(x: Any) -> Any:
    return json.loads(json.dumps(x))


def _check_resume(ckpt: Mapping[str, Any], task_name: str, cfg: TrainConfig, params: dict, path: Path) -> None:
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
    diff = sorted(k for k in new_cfg if k not in _RESUME_FREE_FIELDS and _jsonable(old_cfg[k]) != _jsonable(new_cfg[k]))
    if diff:
        problems.append("TrainConfig differs in " + ", ".join(
            f"{k} ({old_cfg[k]!r} -> {new_cfg[k]!r})" for k in diff))
    if problems:
        raise CheckpointError(f"{path}: cannot resume: {'; '.join(problems)} (resume=false starts afresh)")


@contextlib.contextmanager
def _determinism(on: bool) -> Iterator[None]:
    """Deterministic torch algorithms and cuDNN while training; previous settings restored."""
    if not on:
        yield
        return
    prev = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
            torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark)
    torch.use_deterministic_algorithms(True)
    torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(prev[0], warn_only=prev[1])
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = prev[2], prev[3]


def _check_task(task: Any) -> None:
    missing = [a for a in ("name", "build_model", "train_dataset", "val_dataset", "collate", "loss",
                           "describe_data") if not hasattr(task, a)]
    if missing:
        raise TypeError(f"task: {type(task).__name__} does not implement the Task protocol, missing {missing}")


def train(task: Task, cfg: TrainConfig, params: dict | None = None, progress: bool = True) -> TrainResult:
    """Train ``task``'s model; one process, or every process of a ``torchrun`` launch.

    Args:
        task: the stage to train (see :class:`Task`).
        cfg: loop parameters.
        params: the task's parameters, stored in checkpoints so that
            ``load_model_from_checkpoint`` can rebuild the task (default: ``task.params`` if
            the task has that attribute, else ``{}``). Must be JSON-able.
        progress: tqdm progress bars (always off on ranks other than 0).

    Returns:
        The :class:`TrainResult` (identical on every rank).

    Raises:
        ConfigError: bad configuration (``ckpt_out`` missing, ``batch_size`` not divisible by
            ``WORLD_SIZE``, ``device`` unavailable, ``amp`` without CUDA).
        DatasetError: an empty training or validation set.
        CheckpointError: ``resume`` found a checkpoint that is invalid or incompatible.
        EpidiffError: the task's ``loss`` broke its contract or gave a non-finite loss.
    """
    _check_task(task)
    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"cfg: expected TrainConfig, got {type(cfg).__name__}")
    if cfg.ckpt_out is None:
        raise ConfigError("TrainConfig.ckpt_out: required (path of the best checkpoint)")
    if cfg.deterministic and cfg.device.startswith("cuda"):
        # deterministic cuBLAS needs this before the first CUDA call of the process
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    info = dist_info_from_env()
    if cfg.batch_size % info.world_size:
        raise ConfigError(f"TrainConfig.batch_size={cfg.batch_size} is the global batch and must be divisible "
                          f"by WORLD_SIZE={info.world_size}")
    device = resolve_device(cfg.device, info)
    if cfg.amp and device.type != "cuda":
        raise ConfigError(f"TrainConfig.amp=True needs a CUDA device, got device={cfg.device!r}")
    if params is None:
        params = dict(getattr(task, "params", None) or {})
    owned = init_distributed(info, device)
    try:
        with _determinism(cfg.deterministic):
            return _Loop(task, cfg, dict(params), progress, info, device).run()
    finally:
        cleanup_distributed(owned)


class _Loop:
    """State of one training run (internal; :func:`train` is the entry point)."""

    def __init__(self, task: Task, cfg: TrainConfig, params: dict, progress: bool, info: DistInfo,
                 device: torch.device) -> None:
        self.task, self.cfg, self.params, self.info, self.device = task, cfg, params, info, device
        self.show = progress and info.is_main
        self.best_path = resolve(cfg.ckpt_out)  # type: ignore[arg-type]
        self.last_path = ck.last_path_for(self.best_path)
        self.history: list[dict[str, float]] = []
        self.best_val, self.best_epoch, self.epoch, self.step = math.inf, 0, 0, 0
        self.git = ck.git_commit() if info.is_main else "unknown"
        self.amp_dtype = None
        if cfg.amp:
            self.amp_dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16

    def _say(self, msg: str) -> None:
        if self.info.is_main:
            tqdm.write(msg) if self.show else log.info(msg)

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type="cuda", dtype=self.amp_dtype)

    def _build(self) -> None:
        cfg, info = self.cfg, self.info
        seed_everything(cfg.seed)
        self.model = self.task.build_model().to(self.device)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.scaler = (torch.amp.GradScaler("cuda") if self.amp_dtype == torch.float16 else None)
        if info.rank:
            seed_everything(cfg.seed + info.rank)  # different dropout / augmentation per rank
        with preserved_rng():  # a match-cache miss may build a network: no draw of it reaches training
            train_ds, val_ds = self.task.train_dataset(), self.task.val_dataset()
        for what, ds in (("train_dataset", train_ds), ("val_dataset", val_ds)):
            if len(ds) == 0:  # type: ignore[arg-type]
                raise DatasetError(f"task {self.task.name!r}: {what}() is empty")
        per_proc = cfg.batch_size // info.world_size
        self.gen = torch.Generator()
        if info.enabled:
            self.sampler: Any = DistributedSampler(train_ds, num_replicas=info.world_size, rank=info.rank,
                                                   shuffle=True, seed=cfg.seed)
            val_ds = Subset(val_ds, range(info.rank, len(val_ds), info.world_size))  # type: ignore[arg-type]
        else:
            self.sampler = RandomSampler(train_ds, generator=self.gen)
        common = dict(collate_fn=self.task.collate, num_workers=cfg.num_workers,
                      pin_memory=self.device.type == "cuda", worker_init_fn=_seed_worker)
        self.train_loader = DataLoader(train_ds, batch_size=per_proc, sampler=self.sampler,
                                       generator=self.gen, **common)
        self.val_loader = DataLoader(val_ds, batch_size=per_proc, shuffle=False, **common)

    def _init_weights(self) -> None:
        path = resolve(self.cfg.init_from)  # type: ignore[arg-type]
        ckpt = ck.load_checkpoint(path, map_location="cpu")
        if ckpt.get("task") != self.task.name:
            raise CheckpointError(f"{path}: init_from holds a {ckpt.get('task')!r} checkpoint, "
                                  f"expected one of task {self.task.name!r}")
        try:
            self.model.load_state_dict(ckpt["model"], strict=True)
        except (RuntimeError, KeyError) as exc:
            raise CheckpointError(f"{path}: init_from weights do not fit task {self.task.name!r}: {exc}") from exc
        self._say(f"{self.task.name}: weights initialised from {path}")

    def _resume(self) -> None:
        ckpt = None
        if self.info.is_main and self.last_path.is_file():
            ckpt = ck.load_checkpoint(self.last_path, map_location="cpu")
            _check_resume(ckpt, self.task.name, self.cfg, self.params, self.last_path)
        ckpt = broadcast_object(ckpt)
        if ckpt is None:
            self._say(f"resume: no {self.last_path} yet, starting afresh")
            return
        try:
            self.model.load_state_dict(ckpt["model"], strict=True)
            self.opt.load_state_dict(ckpt["optimizer"])
            if self.scaler is not None and ckpt.get("scaler") is not None:
                self.scaler.load_state_dict(ckpt["scaler"])
        except (RuntimeError, ValueError, KeyError) as exc:
            raise CheckpointError(f"{self.last_path}: does not fit task {self.task.name!r}: {exc}") from exc
        self.history = list(ckpt["history"])
        self.best_val, self.best_epoch = float(ckpt["best_val"]), int(ckpt["best_epoch"])
        self.epoch, self.step = int(ckpt["epoch"]), int(ckpt["global_step"])
        rng = ckpt["rng"]
        if len(rng) == self.info.world_size:
            ck.restore_rng_state(rng[self.info.rank], self.device)
        else:
            self._say(f"resume: checkpoint from {len(rng)} process(es), now {self.info.world_size}: "
                      "RNG states re-seeded (training continues, not bit-identical)")
            seed_everything(self.cfg.seed + 1_000_003 * self.epoch + self.info.rank)
        self._say(f"resumed {self.task.name!r} from {self.last_path} after epoch {self.epoch}")

    def run(self) -> TrainResult:
        if self.info.is_main:
            for p in (self.best_path, self.last_path):
                ck.remove_stale_temporaries(p)
        self._build()
        if self.cfg.init_from is not None:
            self._init_weights()
        if self.cfg.resume:
            self._resume()
        model = self.model
        if self.info.enabled:
            ids = [self.device.index] if self.device.type == "cuda" else None
            model = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=ids,
                find_unused_parameters=bool(getattr(self.task, "ddp_find_unused_parameters", False)))
        hook = getattr(self.task, "on_epoch_end", None)
        while self.epoch < self.cfg.epochs:
            epoch = self.epoch + 1
            for group in self.opt.param_groups:
                group["lr"] = epoch_lr(self.cfg, epoch)
            t0 = time.perf_counter()
            train_means, n_train, t_train = self._train_epoch(model, epoch)
            val_means = self._validate(epoch)
            row: dict[str, float] = {"epoch": epoch}
            row.update({f"train_{k}": v for k, v in train_means.items()})
            row.update({f"val_{k}": v for k, v in val_means.items()})
            row.update(lr=float(self.opt.param_groups[0]["lr"]), seconds=time.perf_counter() - t0,
                       samples_per_s=n_train / max(t_train, 1e-9))
            self.history.append(row)
            self.epoch = epoch
            improved = val_means["total"] < self.best_val
            if improved:
                self.best_val, self.best_epoch = val_means["total"], epoch
            self._save(improved)
            self._say(f"{self.task.name} epoch {epoch}/{self.cfg.epochs}: train_total {row['train_total']:.6g} "
                      f"val_total {row['val_total']:.6g}{' (best)' if improved else ''} "
                      f"{row['samples_per_s']:.1f} samples/s")
            if hook is not None:
                hook(epoch, self.last_path)
        return TrainResult(history=list(self.history), best_path=self.best_path, last_path=self.last_path,
                           best_val=self.best_val, best_epoch=self.best_epoch)

    def _train_epoch(self, model: torch.nn.Module, epoch: int) -> tuple[dict[str, float], int, float]:
        cfg = self.cfg
        self.gen.manual_seed(_epoch_seed(cfg.seed, epoch, self.info.rank))
        if isinstance(self.sampler, DistributedSampler):
            self.sampler.set_epoch(epoch)
        model.train()
        n_steps = len(self.train_loader)
        if cfg.max_steps_per_epoch is not None:
            n_steps = min(n_steps, cfg.max_steps_per_epoch)
        sums: dict[str, torch.Tensor] = {}
        counts: dict[str, int] = {}
        t0 = time.perf_counter()
        bar = tqdm(islice(self.train_loader, n_steps), total=n_steps, disable=not self.show, leave=False,
                   desc=f"{self.task.name} {epoch}/{cfg.epochs} train", dynamic_ncols=True)
        for i, batch in enumerate(bar):
            batch = to_device(batch, self.device)
            with self._autocast():
                losses = self.task.loss(model, batch)
            _per_sample(losses, self.task.name)
            loss = losses["total"].float().mean()
            self.opt.zero_grad(set_to_none=True)
            if self.scaler is not None:
                self.scaler.scale(loss).backward()
                self.scaler.unscale_(self.opt)
            else:
                loss.backward()
            if cfg.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
            if self.scaler is not None:
                self.scaler.step(self.opt)
                self.scaler.update()
            else:
                self.opt.step()
            self.step += 1
            _accumulate(sums, counts, losses)
            if (i + 1) % cfg.log_every == 0 or i + 1 == n_steps:
                running = float(sums["total"]) / counts["total"]
                if not math.isfinite(running):
                    raise EpidiffError(f"task {self.task.name!r}: non-finite training loss at epoch {epoch}, "
                                       f"step {i + 1} (global step {self.step})")
                bar.set_postfix(total=f"{running:.4g}")
        if not counts:
            raise DatasetError(f"task {self.task.name!r}: epoch {epoch} had no training batch")
        t_train = time.perf_counter() - t0
        means, n = _means(sums, counts, self.device)
        return means, n, t_train

    @torch.no_grad()
    def _validate(self, epoch: int) -> dict[str, float]:
        self.model.eval()
        sums: dict[str, torch.Tensor] = {}
        counts: dict[str, int] = {}
        for batch in tqdm(self.val_loader, disable=not self.show, leave=False, dynamic_ncols=True,
                          desc=f"{self.task.name} {epoch}/{self.cfg.epochs} val"):
            batch = to_device(batch, self.device)
            with self._autocast():
                losses = self.task.loss(self.model, batch)
            _per_sample(losses, self.task.name)
            _accumulate(sums, counts, losses)
        means, n = _means(sums, counts, self.device)
        if n == 0:
            raise DatasetError(f"task {self.task.name!r}: validation at epoch {epoch} saw no sample")
        return means

    def _save(self, improved: bool) -> None:
        rng = all_gather_objects(ck.capture_rng_state(self.device))  # collective: every rank
        if self.info.is_main:
            state = {
                "task": self.task.name, "task_params": self.params, "train_config": to_dict(self.cfg),
                "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
                "optimizer": self.opt.state_dict(),
                "scaler": self.scaler.state_dict() if self.scaler is not None else None,
                "epoch": self.epoch, "global_step": self.step, "rng": rng, "history": self.history,
                "best_val": self.best_val, "best_epoch": self.best_epoch, "git_commit": self.git,
                "data": self.task.describe_data(), "world_size": self.info.world_size,
            }
            described = describe_model(self.model)
            if described is not None:  # lets epidiff.models.load_model rebuild it without the task
                state["model_name"], state["model_config"] = described
            if improved:
                ck.save_checkpoint(self.best_path, state)
            ck.save_checkpoint(self.last_path, state)
        barrier()


def history_without_timing(history: Sequence[Mapping[str, float]]) -> list[dict[str, float]]:
    """``history`` without the wall-clock fields (what a resumed run reproduces exactly)."""
    return [{k: v for k, v in row.items() if k not in _TIMING_KEYS} for row in history]
