"""Per-batch plumbing of the training loop: a batch moved to the device, its per-sample losses
checked and summed, and their means over all ranks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import torch

from epidiff.errors import EpidiffError

from .distributed import reduce_sums

__all__ = ["to_device", "check_per_sample", "accumulate", "global_means"]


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
        return dataclasses.replace(
            batch, **{f.name: to_device(getattr(batch, f.name), device) for f in dataclasses.fields(batch) if f.init}
        )
    return batch


def check_per_sample(losses: Any, task_name: str) -> None:
    """Check ``losses`` is ``{key: (B,) tensor}`` with ``"total"`` and one B for all keys."""
    if not isinstance(losses, Mapping) or "total" not in losses:
        raise EpidiffError(
            f"task {task_name!r}: loss() must return a dict of per-sample tensors with "
            f"key 'total', got {type(losses).__name__} {list(losses) if isinstance(losses, Mapping) else ''}"
        )
    n = None
    for k, v in losses.items():
        if not isinstance(v, torch.Tensor) or v.ndim != 1 or (n is not None and v.shape[0] != n):
            shape = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise EpidiffError(
                f"task {task_name!r}: loss()[{k!r}] must be a (B,) tensor of per-sample "
                f"losses with one B for every key, got {shape}"
            )
        n = v.shape[0]


def accumulate(sums: dict[str, torch.Tensor], counts: dict[str, int], losses: Mapping[str, torch.Tensor]) -> None:
    """Add each key's per-sample losses to ``sums`` (float64) and their number to ``counts``."""
    for k, v in losses.items():
        s = v.detach().double().sum()
        sums[k] = sums[k] + s if k in sums else s
        counts[k] = counts.get(k, 0) + int(v.shape[0])


def global_means(
    sums: dict[str, torch.Tensor], counts: dict[str, int], device: torch.device
) -> tuple[dict[str, float], int]:
    """Global mean per key over all ranks, and the global number of samples of ``total``."""
    g_sums, g_counts = reduce_sums({k: float(v) for k, v in sums.items()}, counts, device)
    means = {k: (g_sums[k] / g_counts[k] if g_counts[k] else float("nan")) for k in g_sums}
    return means, g_counts.get("total", 0)
