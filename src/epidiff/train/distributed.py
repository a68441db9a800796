"""Process-group plumbing for ``torchrun`` launches (single node or several nodes).

The trainer runs unchanged as one process or under ``torchrun``::

    torchrun --nproc_per_node=4 -m epidiff.train matcher --params p.yaml            # one node
    torchrun --nnodes=2 --nproc_per_node=8 --rdzv_backend=c10d \\
             --rdzv_endpoint=HOST:29500 --rdzv_id=run1 -m epidiff.train matcher --params p.yaml

``torchrun`` exports ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK`` (and ``LOCAL_WORLD_SIZE``,
``MASTER_ADDR``, ``MASTER_PORT``); :func:`dist_info_from_env` reads them and
:func:`init_distributed` opens the default process group with ``gloo`` for CPU devices and
``nccl`` for CUDA devices. Without those variables (or with ``WORLD_SIZE=1``) everything here
is a no-op, so the single-process path needs no process group at all.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from epidiff.errors import ConfigError

__all__ = [
    "DistInfo",
    "dist_info_from_env",
    "resolve_device",
    "init_distributed",
    "cleanup_distributed",
    "is_distributed",
    "barrier",
    "all_gather_objects",
    "broadcast_object",
    "reduce_sums",
]

_DEVICE_RE = re.compile(r"^(cpu|cuda)(?::(\d+))?$")


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in the launch.

    Attributes:
        world_size: number of processes over all nodes (1 when not launched by torchrun).
        rank: global rank in ``[0, world_size)``.
        local_rank: rank on this node (selects ``cuda:local_rank``).
        local_world_size: number of processes on this node.
    """

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    local_world_size: int = 1

    @property
    def is_main(self) -> bool:
        """True on global rank 0, the only rank that prints and writes files."""
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        """True when more than one process takes part."""
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        value = int(raw)
    except ValueError:
        raise ConfigError(f"environment variable {name}: expected an integer, got {raw!r}") from None
    if value < 0:
        raise ConfigError(f"environment variable {name}: expected >= 0, got {value}")
    return value


def dist_info_from_env() -> DistInfo:
    """Read ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK`` and ``LOCAL_WORLD_SIZE`` (torchrun's).

    Raises:
        ConfigError: a variable is not a non-negative integer or the ranks are out of range.
    """
    world = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    local_world = _env_int("LOCAL_WORLD_SIZE", world)
    if world < 1:
        raise ConfigError(f"environment variable WORLD_SIZE: expected >= 1, got {world}")
    if rank >= world:
        raise ConfigError(f"environment variable RANK={rank}: expected < WORLD_SIZE={world}")
    if local_rank >= max(local_world, 1):
        raise ConfigError(f"environment variable LOCAL_RANK={local_rank}: expected < LOCAL_WORLD_SIZE={local_world}")
    return DistInfo(world_size=world, rank=rank, local_rank=local_rank, local_world_size=local_world)


def resolve_device(name: str, info: DistInfo | None = None) -> torch.device:
    """Turn the ``device`` parameter into a :class:`torch.device`, never falling back silently.

    Args:
        name: ``"cpu"``, ``"cuda"`` or ``"cuda:N"``. Under a multi-process launch ``"cuda"``
            means ``cuda:LOCAL_RANK`` (one GPU per process).
        info: the launch (default: read from the environment).

    Returns:
        The device this process computes on.

    Raises:
        ConfigError: naming ``device``: an unknown name, CUDA requested but not available,
            an index beyond the visible GPUs, or ``cuda:N`` with several processes per node
            (they would all share one GPU).
    """
    if not isinstance(name, str) or _DEVICE_RE.match(name.strip()) is None:
        raise ConfigError(f"device: expected 'cpu', 'cuda' or 'cuda:N', got {name!r}")
    kind, index = _DEVICE_RE.match(name.strip()).groups()  # type: ignore[union-attr]
    if kind == "cpu":
        if index is not None:
            raise ConfigError(f"device: 'cpu' takes no index, got {name!r}")
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError(
            f"device: {name!r} requested but CUDA is not available in this process "
            f"(torch {torch.__version__}, CUDA build {torch.version.cuda}); use device='cpu'"
        )
    info = info or dist_info_from_env()
    count = torch.cuda.device_count()
    if index is None:
        idx = info.local_rank if info.enabled else 0
    else:
        if info.enabled and info.local_world_size > 1:
            raise ConfigError(
                f"device: {name!r} pins every one of the {info.local_world_size} processes on this "
                "node to one GPU; use device='cuda' (each process takes cuda:LOCAL_RANK)"
            )
        idx = int(index)
    if idx >= count:
        raise ConfigError(f"device: cuda:{idx} requested but only {count} CUDA device(s) are visible")
    return torch.device("cuda", idx)


def is_distributed() -> bool:
    """True when the default process group is initialised with more than one process."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def init_distributed(info: DistInfo, device: torch.device) -> bool:
    """Open the default process group for a multi-process launch.

    Uses ``init_method="env://"`` (torchrun's ``MASTER_ADDR``/``MASTER_PORT`` or rendezvous),
    backend ``nccl`` when ``device`` is CUDA (after ``torch.cuda.set_device``) and ``gloo``
    otherwise.

    Args:
        info: the launch, from :func:`dist_info_from_env`.
        device: this process's device.

    Returns:
        True when this call created the group (the caller then owns its destruction); False
        for a single process or when a group already exists (its backend must match).

    Raises:
        ConfigError: torch was built without distributed support, or an existing group's size
            does not match ``WORLD_SIZE``.
    """
    if not info.enabled:
        return False
    if not dist.is_available():
        raise ConfigError("WORLD_SIZE > 1 but this torch build has no torch.distributed support")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if dist.is_initialized():
        if dist.get_world_size() != info.world_size:
            raise ConfigError(
                f"WORLD_SIZE={info.world_size} but the existing process group has {dist.get_world_size()} processes"
            )
        return False
    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend, init_method="env://", world_size=info.world_size, rank=info.rank)
    return True


def cleanup_distributed(owned: bool) -> None:
    """Destroy the default process group if :func:`init_distributed` created it."""
    if owned and dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    """Wait for every process (no-op in a single process)."""
    if is_distributed():
        dist.barrier()


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj`` (picklable), in rank order; ``[obj]`` in a single process."""
    if not is_distributed():
        return [obj]
    out: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` on every rank (picklable); ``obj`` itself in a single process."""
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def reduce_sums(
    sums: dict[str, float], counts: dict[str, int], device: torch.device
) -> tuple[dict[str, float], dict[str, int]]:
    """Sum per-key loss sums and sample counts over every rank.

    Each rank passes the float64 sums of its per-sample values and how many samples went into
    each; the global mean of key ``k`` is then ``sums[k] / counts[k]`` over every sample seen
    by any rank. The key set is the union over ranks (ranks without samples contribute zeros),
    so a rank with an empty validation shard is fine. Identity in a single process.

    Args:
        sums: key -> sum of that loss over this rank's samples.
        counts: key -> number of samples behind ``sums[key]``.
        device: where the reduction tensor lives (must be CUDA for ``nccl``).

    Returns:
        ``(global_sums, global_counts)`` over the union of keys.
    """
    keys = sorted(set(sums) | set(counts))
    if not is_distributed():
        return {k: float(sums.get(k, 0.0)) for k in keys}, {k: int(counts.get(k, 0)) for k in keys}
    keys = sorted(set().union(*all_gather_objects(keys)))
    buf = torch.zeros(2, max(len(keys), 1), dtype=torch.float64, device=device)
    for i, k in enumerate(keys):
        buf[0, i] = float(sums.get(k, 0.0))
        buf[1, i] = float(counts.get(k, 0))
    dist.all_reduce(buf, op=dist.ReduceOp.SUM)
    buf = buf.cpu()
    return (
        {k: float(buf[0, i]) for i, k in enumerate(keys)},
        {k: int(round(float(buf[1, i]))) for i, k in enumerate(keys)},
    )
