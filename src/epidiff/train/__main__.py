"""Command line: ``python -m epidiff.train TASK --params file.yaml [--set key=value ...]``.

The YAML file holds two mappings: ``train:`` (the :class:`~epidiff.train.TrainConfig` fields)
and ``task:`` (the task's parameters); both are optional, no other top-level key is allowed.
``--set`` overrides one value: ``train.lr=3e-4``, ``task.data.max_baseline=3`` (dotted path
into nested task parameters) or a bare ``lr=3e-4`` (a TrainConfig field name goes to
``train``, anything else to ``task``); values are parsed as YAML (``1e-3`` is a float).
``--import MODULE`` imports a module that registers further tasks; ``TASK`` may also be
``package.module:name`` (the module typed on the command line is imported, then ``name`` looked
up). Only the command line imports modules: a task name read from a checkpoint never does.

The same command runs under torchrun, on one node or several::

    python -m epidiff.train ddpm --params p.yaml                          # one process
    torchrun --nproc_per_node=4 -m epidiff.train ddpm --params p.yaml     # 4 GPUs (device: cuda)
    torchrun --nnodes=2 --nproc_per_node=8 --rdzv_backend=c10d --rdzv_endpoint=HOST:29500 \\
        --rdzv_id=job1 -m epidiff.train ddpm --params p.yaml              # 2 nodes x 8 GPUs

``--profile PROFILE`` (instead of ``--params``) trains a task with what its notebook gets under a
parameter profile (:func:`epidiff.params.resolve`: ``matcher`` notebook 02, ``ddpm`` 03, ``graph``
04), its ``seed`` and ``device`` included; run it from the repository root, where the profiles'
relative paths point::

    python -m epidiff.train ddpm --profile default --set ddim_steps=5

Rank 0 prints a JSON summary (best/last checkpoint, best validation loss) on stdout. Exit
status 2 on a bad argument or a configuration, data or checkpoint error (one line
``python -m epidiff.train: error: ...`` on stderr).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import logging
import re
import sys
from pathlib import Path
from typing import Any

import yaml

from epidiff.cli import ArgumentParser, one_line
from epidiff.config import from_dict
from epidiff.errors import ConfigError, EpidiffError

from .distributed import dist_info_from_env
from .config import TrainConfig
from .loop import train
from .task_registry import make_task

_TRAIN_FIELDS = {f.name for f in dataclasses.fields(TrainConfig)}


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-3`` / ``3E5`` as floats (YAML 1.2, not 1.1)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"), list("-+0123456789")
)


def parse_value(text: str, key: str = "value") -> Any:
    """A ``--set`` value as YAML (``true``, ``3``, ``1e-3``, ``[1, 2]``, ``null``, strings).

    Raises:
        ConfigError: naming ``key``: the text is not valid YAML.
    """
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        reason = getattr(exc, "problem", None) or one_line(exc)
        raise ConfigError(f"--set {key}={text}: the value is not valid YAML ({reason})") from None


def load_params(path: str | Path | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read ``(train, task)`` mappings from a params YAML file (empty when ``path`` is None).

    Raises:
        ConfigError: naming the file: unreadable, not a mapping, an unknown top-level key, or
            ``train``/``task`` not mappings.
    """
    if path is None:
        return {}, {}
    p = Path(path)
    try:
        doc = yaml.load(p.read_text(encoding="utf-8"), Loader=_Loader)
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"--params {p}: cannot read ({exc})") from exc
    doc = doc or {}
    if not isinstance(doc, dict):
        raise ConfigError(f"--params {p}: expected a mapping with 'train' and 'task', got {type(doc).__name__}")
    unknown = sorted(set(doc) - {"train", "task"})
    if unknown:
        raise ConfigError(f"--params {p}: unknown top-level key(s) {unknown}; expected 'train' and 'task'")
    out = []
    for key in ("train", "task"):
        sub = doc.get(key) or {}
        if not isinstance(sub, dict):
            raise ConfigError(f"--params {p}: '{key}' must be a mapping, got {type(sub).__name__}")
        out.append(dict(sub))
    return out[0], out[1]


def apply_override(train_p: dict[str, Any], task_p: dict[str, Any], item: str) -> None:
    """Apply one ``--set key=value`` in place (see the module docstring for the key forms)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected key=value")
    key, text = item.split("=", 1)
    parts = key.strip().split(".")
    if parts[0] in ("train", "task") and len(parts) > 1:
        section, parts = parts[0], parts[1:]
    else:
        section = "train" if len(parts) == 1 and parts[0] in _TRAIN_FIELDS else "task"
    if any(not s for s in parts):
        raise ConfigError(f"--set {item!r}: empty key component")
    if section == "train" and len(parts) != 1:
        raise ConfigError(f"--set {item!r}: TrainConfig has no nested fields")
    node = train_p if section == "train" else task_p
    for name in parts[:-1]:
        node = node.setdefault(name, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set {item!r}: {name!r} is not a mapping")
    node[parts[-1]] = parse_value(text, key.strip())


#: The notebook whose ``train`` / ``task`` parameters a task takes under ``--profile``.
PROFILE_NOTEBOOKS = {"matcher": "02", "ddpm": "03", "graph": "04"}


def profile_params(profile: str, task: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(train, task)`` of task ``task`` as its notebook builds them under ``profile``: the
    resolved mappings with the notebook's ``seed`` and ``device`` (``task`` also ``data_seed``)."""
    from epidiff.params import resolve

    if task not in PROFILE_NOTEBOOKS:
        raise ConfigError(
            f"--profile: task {task!r} has no notebook of its own; expected one of {sorted(PROFILE_NOTEBOOKS)}"
        )
    p = resolve(profile, PROFILE_NOTEBOOKS[task], defaults=True)
    seed, device = int(p["seed"]), p["device"]
    return {**p["train"], "seed": seed, "device": device}, {**p["task"], "device": device, "data_seed": seed}


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    ap = ArgumentParser(prog="python -m epidiff.train", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "task", help="registered task name (matcher, ddpm, graph, dsac, dfm, or one --import registers) or module:name"
    )
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--params", help="YAML file with 'train:' and 'task:' mappings")
    src.add_argument("--profile", help="a parameter profile: what the task's notebook gets under it")
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one parameter (repeatable)",
    )
    ap.add_argument(
        "--import",
        dest="imports",
        action="append",
        default=[],
        metavar="MODULE",
        help="import a module that registers tasks (repeatable)",
    )
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    info = dist_info_from_env()
    logging.basicConfig(level=logging.INFO if info.is_main else logging.WARNING, format="%(message)s")
    try:
        for mod in args.imports:
            importlib.import_module(mod)
        train_p, task_p = profile_params(args.profile, args.task) if args.profile else load_params(args.params)
        for item in args.overrides:
            apply_override(train_p, task_p, item)
        cfg = from_dict(TrainConfig, train_p)
        task_name = args.task
        if ":" in task_name:
            module, task_name = task_name.split(":", 1)
            importlib.import_module(module)
        task = make_task(task_name, task_p)
        params = getattr(task, "params", None)
        result = train(task, cfg, params=dict(params) if params is not None else task_p, progress=not args.no_progress)
    except EpidiffError as exc:
        print(f"python -m epidiff.train: error: {one_line(exc)}", file=sys.stderr)
        return 2
    if info.is_main:
        print(
            json.dumps(
                {
                    "task": task.name,
                    "best_path": str(result.best_path),
                    "last_path": str(result.last_path),
                    "best_val": result.best_val,
                    "best_epoch": result.best_epoch,
                    "epochs": len(result.history),
                }
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
