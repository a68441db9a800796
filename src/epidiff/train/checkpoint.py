"""Training checkpoints: atomic, self-describing, strictly validated on load.

A checkpoint is one ``torch.save`` file holding a plain dict (see :data:`REQUIRED_KEYS`):
the model's ``state_dict`` (unwrapped from DDP, on the CPU), the optimizer (and AMP scaler)
state, the number of completed epochs and optimisation steps, the RNG states of every rank
(torch, CUDA, numpy's global generator, Python's ``random``), the per-epoch history, the
best validation loss so far, the ``TrainConfig`` and task parameters, the task name, the git
commit of the repository, the task's data description and the epidiff and torch versions.
When the model is a network of :data:`epidiff.models.registry.MODELS`, ``model_name`` and
``model_config`` are stored too, so :func:`epidiff.models.load_model` rebuilds it without the
task.
Only tensors and plain Python values are stored, so loading uses ``weights_only=True`` (no
arbitrary pickles are executed).

Files are written through :func:`epidiff.io.atomic_files.atomic_write`: bytes go to a hidden
temporary file in the same folder that is renamed over the target only once complete, so a
checkpoint path always holds either the previous complete file or the new complete file.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from epidiff import __version__ as EPIDIFF_VERSION
from epidiff.errors import CheckpointError, ConfigError
from epidiff.io.atomic_files import atomic_write
from epidiff.models.registry import TRAIN_CHECKPOINT_FORMAT, check_finite_weights

from .task_registry import make_task

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "REQUIRED_KEYS",
    "last_path_for",
    "git_commit",
    "capture_rng_state",
    "restore_rng_state",
    "save_checkpoint",
    "load_checkpoint",
    "load_model_from_checkpoint",
    "remove_stale_temporaries",
]

FORMAT = TRAIN_CHECKPOINT_FORMAT
FORMAT_VERSION = 1
REQUIRED_KEYS: tuple[str, ...] = (
    "format",
    "format_version",
    "task",
    "task_params",
    "train_config",
    "model",
    "optimizer",
    "epoch",
    "global_step",
    "rng",
    "history",
    "best_val",
    "best_epoch",
    "git_commit",
    "data",
    "epidiff_version",
    "torch_version",
    "world_size",
)


def last_path_for(best_path: str | os.PathLike[str]) -> Path:
    """``<stem>.last.pt`` beside the best checkpoint ``<stem>.pt`` (any suffix is replaced)."""
    p = Path(best_path)
    return p.with_name(f"{p.stem}.last.pt")


def git_commit(where: str | os.PathLike[str] | None = None) -> str:
    """``git rev-parse HEAD`` of the repository holding ``where`` (default: this package).

    Returns:
        The 40-hex commit, or ``"unknown"`` outside a git work tree, without commits, or
        without a ``git`` executable.
    """
    cwd = Path(where) if where is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    sha = out.stdout.strip()
    return sha if out.returncode == 0 and len(sha) == 40 else "unknown"


def capture_rng_state(device: torch.device | None = None) -> dict[str, Any]:
    """This process's RNG states as tensors and plain values (``weights_only``-loadable).

    Args:
        device: when CUDA, that device's generator state is included too.

    Returns:
        ``{"torch": ByteTensor, "cuda": ByteTensor | None, "numpy": dict, "python": tuple}``;
        numpy's legacy global MT19937 state is stored as a dict of ints and a uint32 list.
    """
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    cuda = None
    if device is not None and device.type == "cuda":
        cuda = torch.cuda.get_rng_state(device)
    return {
        "torch": torch.get_rng_state(),
        "cuda": cuda,
        "numpy": {
            "kind": str(kind),
            "keys": [int(k) for k in keys],
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": random.getstate(),
    }


def restore_rng_state(state: Mapping[str, Any], device: torch.device | None = None) -> None:
    """Inverse of :func:`capture_rng_state` (the CUDA part only when ``device`` is CUDA)."""
    torch.set_rng_state(state["torch"].cpu())
    if device is not None and device.type == "cuda" and state.get("cuda") is not None:
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)
    n = state["numpy"]
    np.random.set_state(
        (n["kind"], np.asarray(n["keys"], dtype=np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def _check_json(name: str, value: Any, path: Path) -> None:
    try:
        json.dumps(value, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(
            f"{path}: {name} must be JSON-able (plain dicts, lists, numbers, strings), got {exc}"
        ) from None


def remove_stale_temporaries(path: str | os.PathLike[str]) -> list[Path]:
    """Delete temporary files a killed writer of ``path`` left behind (``.<name>.*.tmp``).

    Returns:
        The files removed.
    """
    p = Path(path)
    removed = []
    if p.parent.is_dir():
        for tmp in p.parent.glob(f".{p.name}.*.tmp"):
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def save_checkpoint(path: str | os.PathLike[str], state: Mapping[str, Any]) -> Path:
    """Write a checkpoint dict atomically, after checking it is complete.

    Args:
        path: target file (its folder is created).
        state: every key of :data:`REQUIRED_KEYS` except ``format``, ``format_version``,
            ``epidiff_version`` and ``torch_version``, which are added here; optionally
            ``model_name`` and ``model_config`` (see the module docstring).

    Returns:
        The path written.

    Raises:
        CheckpointError: a required key is missing or a description is not JSON-able.
    """
    p = Path(path)
    payload = dict(state)
    payload.update(
        format=FORMAT,
        format_version=FORMAT_VERSION,
        epidiff_version=str(EPIDIFF_VERSION),
        torch_version=str(torch.__version__),
    )
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"{p}: refusing to write a checkpoint without {missing}")
    for key in ("task_params", "train_config", "data", "history", "model_config"):
        if key in payload:
            _check_json(key, payload[key], p)
    p.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(p, "wb") as fh:
        torch.save(payload, fh)
    return p


def load_checkpoint(path: str | os.PathLike[str], map_location: Any = "cpu") -> dict[str, Any]:
    """Read and validate a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the ``.pt`` file.
        map_location: passed to ``torch.load`` (``"cpu"``, a device, or a mapping).

    Returns:
        The checkpoint dict (keys :data:`REQUIRED_KEYS`, plus ``scaler`` when AMP was used).

    Raises:
        CheckpointError: naming the file: missing, unreadable/truncated/not a torch file, not
            a checkpoint of this suite, an unsupported format version, missing keys, or model
            weights holding NaN or inf.
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: checkpoint file not found")
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, EOFError, UnpicklingError, ...
        raise CheckpointError(
            f"{p}: cannot be read as a checkpoint ({type(exc).__name__}: {exc}); the file is "
            "truncated, corrupt or not a torch.save file"
        ) from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        got = type(ckpt).__name__ if not isinstance(ckpt, dict) else f"format={ckpt.get('format')!r}"
        raise CheckpointError(f"{p}: not an epidiff training checkpoint (expected format={FORMAT!r}, got {got})")
    if ckpt.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{p}: format_version {ckpt.get('format_version')!r} is not supported "
            f"(this epidiff reads version {FORMAT_VERSION})"
        )
    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{p}: checkpoint lacks the key(s) {missing}")
    if not isinstance(ckpt["model"], Mapping) or not all(isinstance(v, torch.Tensor) for v in ckpt["model"].values()):
        raise CheckpointError(f"{p}: 'model' is not a state_dict of tensors")
    check_finite_weights(ckpt["model"], p)
    return ckpt


def load_model_from_checkpoint(
    path: str | os.PathLike[str],
    task_factory: Callable[[dict[str, Any]], Any] | str | None = None,
    map_location: Any = "cpu",
) -> torch.nn.Module:
    """Rebuild a trained model from its checkpoint through its training task.

    The task is re-created from the stored task parameters, its ``build_model()`` gives the
    architecture, and the weights are loaded strictly. The stored task name is only looked up
    among the registered tasks (``make_task``), never imported. Inference code loads networks
    with :func:`epidiff.models.load_model` instead, which needs no task.

    Args:
        path: checkpoint file (best or last).
        task_factory: ``factory(params) -> Task``, or a registered task name; default: the
            task name stored in the checkpoint (looked up with ``make_task``).
        map_location: where the weights go (the model is moved there when it is a device).

    Returns:
        The model in ``eval()`` mode.

    Raises:
        CheckpointError: the file is invalid, names no registered task (the message lists the
            known ones), or its weights do not fit the model (the message lists missing /
            unexpected keys or the shape mismatch).
    """
    ckpt = load_checkpoint(path, map_location=map_location)
    params = dict(ckpt["task_params"])
    if task_factory is None or isinstance(task_factory, str):
        try:
            task = make_task(task_factory or ckpt["task"], params)
        except ConfigError as exc:
            raise CheckpointError(f"{path}: {exc}") from exc
    else:
        task = task_factory(params)
    model = task.build_model()
    try:
        model.load_state_dict(ckpt["model"], strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not fit the model of task {ckpt['task']!r}: {exc}") from exc
    if isinstance(map_location, (str, torch.device)):
        model.to(map_location)
    return model.eval()
