"""Training tasks: the :class:`Task` protocol a stage implements, and the registry of task names.

A stage plugs in as a :class:`Task` (model, datasets, collate, per-sample losses, data
description) whose factory :func:`register_task` records under a name; :func:`make_task`
builds it from that name, importing only the modules of a fixed table.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import torch
from torch.utils.data import Dataset, default_collate

from epidiff.errors import ConfigError
from epidiff.registry import Registry

__all__ = ["Task", "TaskBase", "register_task", "registered_tasks", "make_task", "check_task"]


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
#: Task factories by name (:class:`epidiff.registry.Registry`, the registry type of every kind).
_REGISTRY: Registry = Registry("task")
# Modules imported on demand by make_task when a name is not registered yet (the only
# modules make_task imports).
_KNOWN_TASK_MODULES: dict[str, str] = {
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
    return _REGISTRY.register(name)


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
            raise ConfigError(
                f"task {name!r}: its module {_KNOWN_TASK_MODULES[name]} cannot be imported ({exc})"
            ) from exc
    if name not in _REGISTRY:
        raise ConfigError(
            f"task {name!r} is not registered; known: {registered_tasks()} (import the module that registers it first)"
        )
    return _REGISTRY[name](dict(params or {}))


def check_task(task: Any) -> None:
    """Raise ``TypeError`` naming what ``task`` lacks of the :class:`Task` protocol."""
    missing = [
        a
        for a in ("name", "build_model", "train_dataset", "val_dataset", "collate", "loss", "describe_data")
        if not hasattr(task, a)
    ]
    if missing:
        raise TypeError(f"task: {type(task).__name__} does not implement the Task protocol, missing {missing}")
