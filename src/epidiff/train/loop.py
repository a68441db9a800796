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
import logging
import math
import os
import time
from itertools import islice
from typing import Any

import torch
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler, Subset
from tqdm import tqdm

from epidiff.config import to_dict
from epidiff.errors import CheckpointError, ConfigError, DatasetError, EpidiffError
from epidiff.models.registry import describe_model
from epidiff.paths import resolve

from ..seeding import preserved_rng, seed_everything
from . import checkpoint as ck
from .batches import accumulate, check_per_sample, global_means, to_device
from .config import TrainConfig, TrainResult, check_resume, epoch_lr
from .determinism import determinism, epoch_seed, seed_worker
from .distributed import (
    DistInfo,
    all_gather_objects,
    barrier,
    broadcast_object,
    cleanup_distributed,
    dist_info_from_env,
    init_distributed,
    resolve_device,
)
from .task_registry import Task, check_task

__all__ = ["train"]

log = logging.getLogger("epidiff.train")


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
    check_task(task)
    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"cfg: expected TrainConfig, got {type(cfg).__name__}")
    if cfg.ckpt_out is None:
        raise ConfigError("TrainConfig.ckpt_out: required (path of the best checkpoint)")
    if cfg.deterministic and cfg.device.startswith("cuda"):
        # deterministic cuBLAS needs this before the first CUDA call of the process
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    info = dist_info_from_env()
    if cfg.batch_size % info.world_size:
        raise ConfigError(
            f"TrainConfig.batch_size={cfg.batch_size} is the global batch and must be divisible "
            f"by WORLD_SIZE={info.world_size}"
        )
    device = resolve_device(cfg.device, info)
    if cfg.amp and device.type != "cuda":
        raise ConfigError(f"TrainConfig.amp=True needs a CUDA device, got device={cfg.device!r}")
    if params is None:
        params = dict(getattr(task, "params", None) or {})
    owned = init_distributed(info, device)
    try:
        with determinism(cfg.deterministic):
            return _Loop(task, cfg, dict(params), progress, info, device).run()
    finally:
        cleanup_distributed(owned)


class _Loop:
    """State of one training run (internal; :func:`train` is the entry point)."""

    def __init__(
        self, task: Task, cfg: TrainConfig, params: dict, progress: bool, info: DistInfo, device: torch.device
    ) -> None:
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
        self.scaler = torch.amp.GradScaler("cuda") if self.amp_dtype == torch.float16 else None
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
            self.sampler: Any = DistributedSampler(
                train_ds, num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=cfg.seed
            )
            val_ds = Subset(val_ds, range(info.rank, len(val_ds), info.world_size))  # type: ignore[arg-type]
        else:
            self.sampler = RandomSampler(train_ds, generator=self.gen)
        common = dict(
            collate_fn=self.task.collate,
            num_workers=cfg.num_workers,
            pin_memory=self.device.type == "cuda",
            worker_init_fn=seed_worker,
        )
        self.train_loader = DataLoader(
            train_ds, batch_size=per_proc, sampler=self.sampler, generator=self.gen, **common
        )
        self.val_loader = DataLoader(val_ds, batch_size=per_proc, shuffle=False, **common)

    def _init_weights(self) -> None:
        path = resolve(self.cfg.init_from)  # type: ignore[arg-type]
        ckpt = ck.load_checkpoint(path, map_location="cpu")
        if ckpt.get("task") != self.task.name:
            raise CheckpointError(
                f"{path}: init_from holds a {ckpt.get('task')!r} checkpoint, expected one of task {self.task.name!r}"
            )
        try:
            self.model.load_state_dict(ckpt["model"], strict=True)
        except (RuntimeError, KeyError) as exc:
            raise CheckpointError(f"{path}: init_from weights do not fit task {self.task.name!r}: {exc}") from exc
        self._say(f"{self.task.name}: weights initialised from {path}")

    def _resume(self) -> None:
        ckpt = None
        if self.info.is_main and self.last_path.is_file():
            ckpt = ck.load_checkpoint(self.last_path, map_location="cpu")
            check_resume(ckpt, self.task.name, self.cfg, self.params, self.last_path)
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
            self._say(
                f"resume: checkpoint from {len(rng)} process(es), now {self.info.world_size}: "
                "RNG states re-seeded (training continues, not bit-identical)"
            )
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
                self.model,
                device_ids=ids,
                find_unused_parameters=bool(getattr(self.task, "ddp_find_unused_parameters", False)),
            )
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
            row.update(
                lr=float(self.opt.param_groups[0]["lr"]),
                seconds=time.perf_counter() - t0,
                samples_per_s=n_train / max(t_train, 1e-9),
            )
            self.history.append(row)
            self.epoch = epoch
            improved = val_means["total"] < self.best_val
            if improved:
                self.best_val, self.best_epoch = val_means["total"], epoch
            self._save(improved)
            self._say(
                f"{self.task.name} epoch {epoch}/{self.cfg.epochs}: train_total {row['train_total']:.6g} "
                f"val_total {row['val_total']:.6g}{' (best)' if improved else ''} "
                f"{row['samples_per_s']:.1f} samples/s"
            )
            if hook is not None:
                hook(epoch, self.last_path)
        return TrainResult(
            history=list(self.history),
            best_path=self.best_path,
            last_path=self.last_path,
            best_val=self.best_val,
            best_epoch=self.best_epoch,
        )

    def _train_epoch(self, model: torch.nn.Module, epoch: int) -> tuple[dict[str, float], int, float]:
        cfg = self.cfg
        self.gen.manual_seed(epoch_seed(cfg.seed, epoch, self.info.rank))
        if isinstance(self.sampler, DistributedSampler):
            self.sampler.set_epoch(epoch)
        model.train()
        n_steps = len(self.train_loader)
        if cfg.max_steps_per_epoch is not None:
            n_steps = min(n_steps, cfg.max_steps_per_epoch)
        sums: dict[str, torch.Tensor] = {}
        counts: dict[str, int] = {}
        t0 = time.perf_counter()
        bar = tqdm(
            islice(self.train_loader, n_steps),
            total=n_steps,
            disable=not self.show,
            leave=False,
            desc=f"{self.task.name} {epoch}/{cfg.epochs} train",
            dynamic_ncols=True,
        )
        for i, batch in enumerate(bar):
            batch = to_device(batch, self.device)
            with self._autocast():
                losses = self.task.loss(model, batch)
            check_per_sample(losses, self.task.name)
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
            accumulate(sums, counts, losses)
            if (i + 1) % cfg.log_every == 0 or i + 1 == n_steps:
                running = float(sums["total"]) / counts["total"]
                if not math.isfinite(running):
                    raise EpidiffError(
                        f"task {self.task.name!r}: non-finite training loss at epoch {epoch}, "
                        f"step {i + 1} (global step {self.step})"
                    )
                bar.set_postfix(total=f"{running:.4g}")
        if not counts:
            raise DatasetError(f"task {self.task.name!r}: epoch {epoch} had no training batch")
        t_train = time.perf_counter() - t0
        means, n = global_means(sums, counts, self.device)
        return means, n, t_train

    @torch.no_grad()
    def _validate(self, epoch: int) -> dict[str, float]:
        self.model.eval()
        sums: dict[str, torch.Tensor] = {}
        counts: dict[str, int] = {}
        for batch in tqdm(
            self.val_loader,
            disable=not self.show,
            leave=False,
            dynamic_ncols=True,
            desc=f"{self.task.name} {epoch}/{self.cfg.epochs} val",
        ):
            batch = to_device(batch, self.device)
            with self._autocast():
                losses = self.task.loss(self.model, batch)
            check_per_sample(losses, self.task.name)
            accumulate(sums, counts, losses)
        means, n = global_means(sums, counts, self.device)
        if n == 0:
            raise DatasetError(f"task {self.task.name!r}: validation at epoch {epoch} saw no sample")
        return means

    def _save(self, improved: bool) -> None:
        rng = all_gather_objects(ck.capture_rng_state(self.device))  # collective: every rank
        if self.info.is_main:
            state = {
                "task": self.task.name,
                "task_params": self.params,
                "train_config": to_dict(self.cfg),
                "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
                "optimizer": self.opt.state_dict(),
                "scaler": self.scaler.state_dict() if self.scaler is not None else None,
                "epoch": self.epoch,
                "global_step": self.step,
                "rng": rng,
                "history": self.history,
                "best_val": self.best_val,
                "best_epoch": self.best_epoch,
                "git_commit": self.git,
                "data": self.task.describe_data(),
                "world_size": self.info.world_size,
            }
            described = describe_model(self.model)
            if described is not None:  # lets epidiff.models.load_model rebuild it without the task
                state["model_name"], state["model_config"] = described
            if improved:
                ck.save_checkpoint(self.best_path, state)
            ck.save_checkpoint(self.last_path, state)
        barrier()
