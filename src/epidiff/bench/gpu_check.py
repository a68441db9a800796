"""GPU check: the paper path end to end on one device, with the time of one paper epoch per stage.

``python -m epidiff.bench.gpu_check --device cuda [--out DIR] [--steps 300] [--frames 100]``

1. Renders, with the suite's renderer, a small KITTI-layout dataset into ``OUT/data/kitti``:
   ``--train-seqs`` training sequences (00, 01, ...) of ``--train-frames`` frames and the
   evaluation sequence 09 of ``--frames`` frames, all at ``--image-hw`` with exact depth.
   Finished sequences with the same configuration are reused.
2. Trains the five stages for ``--steps`` optimisation steps each: Stage 1 ``"matcher"`` with
   the settings of notebook 02 under the paper profile (``params/paper/02.yaml``), Stage 2
   ``"ddpm"`` (03), Stage 3 ``"graph"``, ``"dsac"``, ``"dfm"`` (04). Every setting is read from
   the paper profile, and what it does not set from the notebook's parameters cell; the check
   changes only what the rendered data and the step budget need (roots, the number of matched
   pairs, validation caps, epochs, checkpoint paths, the device; AMP on CUDA). Those changes are
   listed per stage in ``results.json`` (``overrides``). Steps: ``E`` epochs of ``S`` steps with
   ``E * S = --steps`` and ``S`` at most the steps of a full pass over the check's data.
   Recorded per stage: training pairs/s (the trainer's ``samples_per_s``, whole epochs), the
   steady pairs/s and seconds per step (wall clock between consecutive steps, first
   ``WARMUP_STEPS`` steps left out; on CUDA the device is synchronised at each step so that the
   clock sees finished work), peak GPU memory (``torch.cuda.max_memory_allocated``, reset per
   stage; ``null`` on CPU) and the process peak RSS, and the total loss of every step
   (``OUT/plots/loss_<stage>.png`` and ``results.json``).
3. Evaluates every Table I row and the reference rows (notebook 05's ``methods="all"``) on the
   rendered sequence 09 with the fresh checkpoints, on the same device: seconds per pair (the
   row's matching, refinement and estimation time as if it ran alone) and failures.
4. Projects one paper epoch per stage: training pairs of KITTI 00-08 (the public sequence
   lengths, :data:`KITTI_TRAIN_FRAMES`, through the same pair index, split and caps as the
   tasks) divided by the steady pairs/s; plus validation: the paper's validation pairs times the
   measured seconds per validation pair (second batch of each validation on), and the measured
   rest of an epoch's end (precise BatchNorm, checkpoints; independent of the validation size);
   and the hours of the paper's epochs (the profile's ``epochs``).

Writes ``OUT/results.json`` and ``OUT/REPORT.md``. Nothing is hard-coded about timings: every
number is measured in the run. ``--quick`` shrinks sizes for a CPU wiring run.
"""

from __future__ import annotations

import argparse
import ast
import json
import math
import os
import platform
import resource
import shlex
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["KITTI_TRAIN_FRAMES", "STAGES", "main", "notebook_parameters", "paper_epoch_pairs", "run_check",
           "stage_settings"]

#: Frames of the KITTI odometry training sequences 00-08 (public, fixed).
KITTI_TRAIN_FRAMES: dict[str, int] = {"00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271,
                                      "05": 2761, "06": 1101, "07": 1101, "08": 4071}
#: stage -> (notebook / profile number, paper-epochs parameter of that profile file).
STAGES: dict[str, tuple[str, str]] = {"matcher": ("02", "epochs"), "ddpm": ("03", "epochs"),
                                      "graph": ("04", "epochs"), "dsac": ("04", "epochs_baselines"),
                                      "dfm": ("04", "epochs_baselines")}
EVAL_SEQ = "09"
#: Training steps of each stage's first epoch left out of the steady rate.
WARMUP_STEPS = 5
#: Sizes of ``--quick`` (a CPU wiring run); explicit arguments win.
QUICK = {"steps": 2, "frames": 4, "image_hw": [96, 128], "train_seqs": 2, "train_frames": 6, "pairs": 16,
         "val_pairs": 4, "min_corr": 8}
DEFAULTS = {"steps": 300, "frames": 100, "train_seqs": 3, "train_frames": 200, "pairs": 200, "val_pairs": 32,
            "min_corr": None}


class UsageError(Exception):
    """A bad command-line argument (one line, exit status 2)."""


# ------------------------------------------------------------------------------------ settings
def notebook_parameters(number: str) -> dict[str, Any]:
    """The ``name = value`` lines of the parameters cell of ``notebooks/<number>_*.ipynb``."""
    from ..paths import repo_root

    found = sorted((repo_root() / "notebooks").glob(f"{number}_*.ipynb"))
    if len(found) != 1:
        raise FileNotFoundError(f"notebooks/{number}_*.ipynb: expected one notebook, found {len(found)}")
    nb = json.loads(found[0].read_text())
    cells = [c for c in nb["cells"] if "parameters" in c.get("metadata", {}).get("tags", [])]
    if len(cells) != 1:
        raise ValueError(f"{found[0]}: expected one cell tagged 'parameters', found {len(cells)}")
    src = cells[0]["source"]
    out: dict[str, Any] = {}
    for node in ast.parse(src if isinstance(src, str) else "".join(src)).body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            out[node.targets[0].id] = ast.literal_eval(node.value)
    return out


def stage_settings(number: str, profile: str = "paper") -> dict[str, Any]:
    """Notebook ``number``'s parameters under ``params/<profile>/<number>.yaml`` (profile wins)."""
    import yaml

    from ..paths import repo_root

    prof = yaml.safe_load((repo_root() / "params" / profile / f"{number}.yaml").read_text()) or {}
    return {**notebook_parameters(number), **prof}


def _steps_plan(steps: int, full_pass: int) -> tuple[int, int]:
    """``(epochs, steps_per_epoch)``: the fewest epochs E with E * S = steps and S <= full_pass."""
    for e in range(max(1, math.ceil(steps / max(full_pass, 1))), steps + 1):
        if steps % e == 0 and steps // e <= full_pass:
            return e, steps // e
    return steps, 1


# ---------------------------------------------------------------------------------- machine
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine_info(device: str) -> dict[str, Any]:
    """Device name, torch / CUDA versions, CPU model and thread count."""
    import torch

    info = {"device": device, "torch": torch.__version__, "cuda": torch.version.cuda, "cpu": _cpu_model(),
            "cpu_threads": torch.get_num_threads(), "python": platform.python_version()}
    if device.startswith("cuda"):
        info["device_name"] = torch.cuda.get_device_name(torch.device(device))
        info["cudnn"] = torch.backends.cudnn.version()
    else:
        info["device_name"] = info["cpu"]
    return info


# ------------------------------------------------------------------------------------- data
def _render_one(root: str, sid: str, cfg_dict: dict) -> str:
    from ..config import from_dict
    from ..data.render import RenderConfig, render_kitti_layout

    render_kitti_layout(root, [sid], from_dict(RenderConfig, cfg_dict), progress=False)
    return sid


def render_data(out: Path, image_hw: Sequence[int], train_seqs: Sequence[str], train_frames: int,
                eval_frames: int, workers: int) -> dict[str, Any]:
    """Render (or reuse) the KITTI-layout training sequences and sequence 09 under ``out/data/kitti``.

    Training sequences of 00-08 not asked for are removed, so that the tasks that take "the
    sequences of 00-08 present" train on exactly ``train_seqs``.
    """
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing as mp

    from tqdm import tqdm

    from ..data.prep import KITTI_TRAIN_SEQS

    root = out / "data" / "kitti"
    for sid in KITTI_TRAIN_SEQS:
        if sid not in train_seqs:
            shutil.rmtree(root / "sequences" / sid, ignore_errors=True)
            (root / "poses" / f"{sid}.txt").unlink(missing_ok=True)
    H, W = (int(v) for v in image_hw)
    jobs = [(sid, {"height": H, "width": W, "n_frames": int(train_frames), "write_depth": True}) for sid in train_seqs]
    jobs.append((EVAL_SEQ, {"height": H, "width": W, "n_frames": int(eval_frames), "write_depth": True}))
    t0 = time.perf_counter()
    n = max(1, min(workers, len(jobs)))
    if n == 1:
        for sid, cfg in tqdm(jobs, desc="render", dynamic_ncols=True):
            _render_one(str(root), sid, cfg)
    else:
        with ProcessPoolExecutor(n, mp_context=mp.get_context("spawn")) as ex:
            futs = [ex.submit(_render_one, str(root), sid, cfg) for sid, cfg in jobs]
            for f in tqdm(futs, desc=f"render ({n} processes)", dynamic_ncols=True):
                f.result()
    return {"root": str(root), "train_seqs": list(train_seqs), "train_frames": int(train_frames),
            "eval_seq": EVAL_SEQ, "eval_frames": int(eval_frames), "image_hw": [H, W],
            "render_s": time.perf_counter() - t0, "render_processes": n}


# ---------------------------------------------------------------------------------- stages
class _StepLog:
    """A :class:`~epidiff.train.trainer.Task` wrapper that records every training step (the mean
    total loss of its batch, its batch size, the wall clock when its forward pass is done) and
    every validation batch (batch size and clock); CUDA is synchronised before each clock.
    Everything else is the wrapped task's."""

    def __init__(self, task: Any, sync_cuda: bool) -> None:
        self._task, self._sync = task, sync_cuda
        self.segments: list[list[float]] = []  # per training epoch: step clocks
        self.losses: list[Any] = []
        self.batches: list[int] = []
        self.val_segments: list[list[tuple[float, int]]] = []  # per validation: (clock, batch size)
        self._training: bool | None = None

    def __getattr__(self, name: str) -> Any:
        if name == "_task":
            raise AttributeError(name)
        return getattr(self._task, name)

    def loss(self, model: Any, batch: Any) -> dict:
        import torch

        out = self._task.loss(model, batch)
        if self._sync:
            torch.cuda.synchronize()
        now, n = time.perf_counter(), int(out["total"].shape[0])
        if model.training:
            if self._training is not True:
                self.segments.append([])
            self.segments[-1].append(now)
            self.losses.append(out["total"].detach().float().mean())
            self.batches.append(n)
        else:
            if self._training is not False:
                self.val_segments.append([])
            self.val_segments[-1].append((now, n))
        self._training = bool(model.training)
        return out

    def step_seconds(self) -> list[float]:
        """Wall seconds of the steps after :data:`WARMUP_STEPS` of the first epoch (all steps
        when that leaves none); a step is the time between two consecutive step clocks."""
        diffs = [list(np.diff(s)) for s in self.segments]
        steady = [d for k, seg in enumerate(diffs) for d in (seg[WARMUP_STEPS:] if k == 0 else seg)]
        return steady or [d for seg in diffs for d in seg]

    def val_seconds_per_pair(self) -> float:
        """Validation seconds per pair from the second batch of each validation on (the first
        carries the end-of-training work of the task, e.g. precise BatchNorm); NaN without one."""
        t = sum(seg[k][0] - seg[k - 1][0] for seg in self.val_segments for k in range(1, len(seg)))
        n = sum(seg[k][1] for seg in self.val_segments for k in range(1, len(seg)))
        return t / n if n else float("nan")

    def loss_values(self) -> list[float]:
        import torch

        return torch.stack(self.losses).cpu().tolist() if self.losses else []


def _matcher_task(s: dict, data: dict, image_hw: Sequence[int], val_pairs: int, work: Path) -> tuple[Any, dict]:
    """Stage 1 task params as notebook 02 builds them, and the check's overrides."""
    from ..train.pair_data import root_spec
    from ..train.tasks import MatcherTask

    over = {"train_root": data["root"], "train_seqs": ";".join(data["train_seqs"]), "max_pairs": 0,
            "max_val_pairs": int(val_pairs), "image_height": int(image_hw[0]), "image_width": int(image_hw[1])}
    s = {**s, **over}
    roots = [root_spec(s["train_layout"], s["train_root"], s["train_seqs"], s["train_depth"],
                       str(work / "sgbm"), frames=s["train_frames"])]
    params = dict(
        roots=roots, image_hw=[int(s["image_height"]), int(s["image_width"])], max_baseline=int(s["max_baseline"]),
        val_fraction=float(s["val_fraction"]), split_seed=int(s["seed"]), max_pairs=int(s["max_pairs"]) or None,
        max_val_pairs=int(s["max_val_pairs"]) or None, resnet_weights=s["resnet_weights"] or None,
        precise_bn_pairs=int(s["precise_bn_pairs"]),
        model=dict(tau=float(s["tau"]), top_k=int(s["top_k"]), sinkhorn_iters=int(s["sinkhorn_iters"]),
                   dustbin=bool(s["dustbin"])),
        loss=dict(mask_mode=s["mask_mode"], supervised_weight=float(s["supervised_weight"]),
                  max_depth_m=float(s["max_depth_m"]) or float("inf")))
    return MatcherTask(params), over


def _matched_data(s: dict, data_root: str, matcher_ckpt: str, device: str, pairs: int, min_corr: int | None,
                  work: Path) -> tuple[dict, dict]:
    """Data fields of the matched-pair tasks as notebooks 03 / 04 build them, and the overrides.

    The matching (and the DDPM refinement of Stage 3's data) runs on ``device``: through the
    tasks' ``device`` field where :class:`MatchedPairsConfig` has one, else through the
    matcher's ``matcher_params``.
    """
    import dataclasses

    from ..train.tasks.matched_pairs import MatchedPairsConfig

    over: dict[str, Any] = {"train_layout": "render", "train_root": data_root, "matcher_ckpt": matcher_ckpt,
                            "max_pairs": int(pairs), "match_cache": str(work / "matches")}
    s = {**s, **over}
    learned = s["matcher"] == "Sparse Epi Matcher"
    data = dict(data=s["train_layout"], root=s["train_root"], matcher=s["matcher"],
                matcher_ckpt=s["matcher_ckpt"] if learned else None, frames=s["train_frames"] or None,
                max_baseline=int(s["max_baseline"]), max_pairs=int(s["max_pairs"]), max_corr=int(s["max_corr"]),
                match_cache=s["match_cache"], sigma_px=float(s["sigma_px"]), data_seed=int(s["seed"]))
    extra: dict[str, Any] = {}
    if "device" in {f.name for f in dataclasses.fields(MatchedPairsConfig)}:
        extra["device"] = device
    elif learned:
        extra["matcher_params"] = {"device": device}
    if min_corr is not None:
        extra["min_corr"] = int(min_corr)
    data.update(extra)
    return data, {**over, **extra}


def _ddpm_task(s: dict, data: dict) -> Any:
    from ..train import make_task

    return make_task("ddpm", dict(
        data, pos_shift=float(s["pos_shift"]),
        model=dict(num_steps=int(s["num_steps"]), ddim_steps=int(s["ddim_steps"]), d_model=int(s["d_model"]),
                   n_layers=int(s["n_layers"]), w1=float(s["w_samp"]), w2=float(s["w_ddpm"]), w3=float(s["w_rec"]),
                   target=s["target"], prior=s["prior"], consensus_model=s["consensus_model"])))


def _stage3_task(name: str, s: dict, data: dict, refiner_ckpt: str, work: Path) -> tuple[Any, dict]:
    from ..train import make_task

    if name == "graph":
        over = {"refiner_ckpt": refiner_ckpt, "depth_cache": str(work / "sgbm")}
        s = {**s, **over}
        return make_task("graph", dict(
            data, refiner_ckpt=s["refiner_ckpt"] or None, depth_cache=s["depth_cache"],
            outlier_ratio=float(s["outlier_ratio"]),
            model=dict(n_hyp=int(s["n_hyp"]), k_knn=int(s["k_knn"]), d_model=int(s["d_model"]),
                       n_layers=int(s["n_layers"]), w_align=float(s["w_align"]), w_epi=float(s["w_epi"]),
                       w_svd=float(s["w_svd"])))), over
    return make_task(name, dict(data, outlier_fraction=float(s["outlier_ratio"]))), {}


def _train_cfg(stage: str, s: dict, device: str, ckpt: Path, epochs: int, per_epoch: int, num_workers: int | None):
    from ..config import from_dict
    from ..train import TrainConfig

    d: dict[str, Any] = dict(epochs=int(epochs), batch_size=int(s["batch_size"]), lr=float(s["lr"]), seed=int(s["seed"]),
                             device=device, ckpt_out=str(ckpt), resume=False, max_steps_per_epoch=int(per_epoch),
                             amp=device.startswith("cuda"))
    if stage == "matcher":
        d.update(weight_decay=float(s["weight_decay"]), grad_clip=float(s["grad_clip"]) or None, log_every=1,
                 num_workers=int(s["num_workers"]))
    elif stage == "ddpm":
        d.update(lr_schedule=s["lr_schedule"])
    if num_workers is not None:
        d["num_workers"] = int(num_workers)
    return from_dict(TrainConfig, d)


def _train_stage(stage: str, task: Any, s: dict, device: str, ckpt: Path, steps: int, num_workers: int | None,
                 plots: Path) -> dict[str, Any]:
    """Build the stage's data, train it for ``steps`` steps, measure it, plot its loss."""
    import torch

    from ..train import train

    t0 = time.perf_counter()
    n_train, n_val = len(task.train_dataset()), len(task.val_dataset())  # datasets built (and matched) once, here
    data_s = time.perf_counter() - t0
    batch = int(s["batch_size"])
    epochs, per_epoch = _steps_plan(steps, math.ceil(n_train / batch))
    cfg = _train_cfg(stage, s, device, ckpt, epochs, per_epoch, num_workers)
    cuda = device.startswith("cuda")
    dev = torch.device(device)
    if cuda:
        torch.cuda.synchronize(dev)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(dev)
    log = _StepLog(task, cuda)
    t1 = time.perf_counter()
    res = train(log, cfg, params=task.params, progress=True)
    if cuda:
        torch.cuda.synchronize(dev)
    wall = time.perf_counter() - t1
    hist = res.history
    batches = np.array(log.batches, float)
    per_ep_n = [sum(log.batches[sum(len(x) for x in log.segments[:k]):][:len(seg)]) for k, seg in enumerate(log.segments)]
    t_train = [n / h["samples_per_s"] for n, h in zip(per_ep_n, hist)]
    over_s = [h["seconds"] - t for h, t in zip(hist, t_train)]  # validation + end-of-epoch work
    val_pair_s = log.val_seconds_per_pair()
    if not math.isfinite(val_pair_s):  # one batch per validation: all of it counted per pair (an upper bound)
        val_pair_s, fixed_s = float(np.mean(over_s)) / n_val, 0.0
    else:
        fixed_s = max(float(np.mean(over_s)) - n_val * val_pair_s, 0.0)
    steady = log.step_seconds()
    steady_s = float(np.mean(steady)) if steady else float("nan")
    losses = log.loss_values()
    plot = _plot_loss(stage, losses, hist, per_epoch, plots / f"loss_{stage}")
    return {
        "task": stage, "profile": f"params/paper/{STAGES[stage][0]}.yaml", "batch_size": batch,
        "image_hw": list(getattr(getattr(task, "cfg", None), "image_hw", ())) or None,
        "steps": len(log.batches), "epochs": epochs, "steps_per_epoch": per_epoch, "train_pairs": n_train,
        "val_pairs": n_val, "amp": cfg.amp, "num_workers": cfg.num_workers,
        "pairs_per_s": float(batches.sum() / sum(t_train)),
        "s_per_step": float(sum(t_train) / len(log.batches)),
        "steady_s_per_step": steady_s, "steady_pairs_per_s": float(batch / steady_s),
        "val_s_per_pair": val_pair_s, "epoch_fixed_s": fixed_s, "val_s_per_epoch": float(np.mean(over_s)),
        "peak_gpu_mem_mb": torch.cuda.max_memory_allocated(dev) / 2**20 if cuda else None,
        "peak_gpu_reserved_mb": torch.cuda.max_memory_reserved(dev) / 2**20 if cuda else None,
        "peak_rss_mb": _peak_rss_mb(), "data_s": data_s, "data_s_per_pair": data_s / (n_train + n_val),
        "train_wall_s": wall,
        "loss_per_step": losses, "history": hist, "checkpoint": str(res.best_path), "plot": str(plot),
    }


def _plot_loss(stage: str, losses: list[float], hist: list[dict], per_epoch: int, path: Path) -> Path:
    from ..plotting import save_figure
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    ax.plot(np.arange(1, len(losses) + 1), losses, lw=1, label="train total, per step")
    ends = [per_epoch * h["epoch"] for h in hist]
    ax.plot(ends, [h["train_total"] for h in hist], "o", label="train total, epoch mean")
    ax.plot(ends, [h["val_total"] for h in hist], "s", label="val total")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(f"{stage}: {len(losses)} steps")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, formats=("png",))[0]


# -------------------------------------------------------------------------------- projection
def paper_epoch_pairs(stage: str, s: dict, task_cfg: Any = None) -> dict[str, Any]:
    """Training and validation pairs of one paper epoch of ``stage`` on KITTI 00-08.

    Stage 1: :func:`~epidiff.data.pairs.build_pair_index` of the profile's ``train_seqs``, split by
    :func:`~epidiff.train.pair_data.split_pairs` and capped as the task does. Stages 2 and 3: the
    same index capped at ``max_pairs`` and split as :func:`~epidiff.train.tasks.matched_pairs.split_records`
    (``val_fraction`` of ``task_cfg``); pairs the tasks drop (fewer than ``min_corr`` matches, no
    motion) are not known beforehand, so those counts are upper bounds.
    """
    from ..data.pairs import build_pair_index
    from ..train.pair_data import split_pairs, subsample_pairs

    B = int(s["max_baseline"])
    if stage == "matcher":
        seqs = [q.strip() for q in str(s["train_seqs"]).split(";") if q.strip()] or list(KITTI_TRAIN_FRAMES)
        seqs = [f"{int(q):02d}" for q in seqs]
        index = build_pair_index([KITTI_TRAIN_FRAMES[q] for q in seqs], B)
        tr, va = split_pairs(index, float(s["val_fraction"]), int(s["seed"]))
        tr = subsample_pairs(tr, int(s["max_pairs"]) or None, int(s["seed"]))
        va = subsample_pairs(va, int(s["max_val_pairs"]) or None, int(s["seed"]) + 1)
        held = sorted({seqs[k] for k in np.unique(va[:, 0])})
        return {"sequences": seqs, "pairs": int(len(index)), "train_pairs": int(len(tr)), "val_pairs": int(len(va)),
                "val_sequences": held, "exact": True}
    seqs = list(KITTI_TRAIN_FRAMES)
    n = len(build_pair_index([KITTI_TRAIN_FRAMES[q] for q in seqs], B))
    n = min(n, int(s["max_pairs"])) if int(s["max_pairs"]) else n
    n_val = max(1, int(round(float(task_cfg.val_fraction) * n)))
    return {"sequences": seqs, "pairs": n, "train_pairs": n - n_val, "val_pairs": n_val, "exact": False}


def project(stage: str, rec: dict, s: dict, task_cfg: Any) -> dict[str, Any]:
    """Seconds of one paper epoch from the measured rates, and hours of the paper's epochs."""
    p = paper_epoch_pairs(stage, s, task_cfg)
    epochs = int(s[STAGES[stage][1]])
    train_s = p["train_pairs"] / rec["steady_pairs_per_s"]
    train_s_whole = p["train_pairs"] / rec["pairs_per_s"]
    val_s = rec["epoch_fixed_s"] + p["val_pairs"] * rec["val_s_per_pair"]
    epoch_s = train_s + val_s
    # building the data of a matched-pair task (matching, refinement, descriptors / lifting) runs once per training
    data_s = p["pairs"] * rec["data_s_per_pair"] if stage != "matcher" else None
    return {**p, "batch_size": rec["batch_size"], "steps_per_epoch": math.ceil(p["train_pairs"] / rec["batch_size"]),
            "data_build_s": data_s,
            "train_s_per_epoch": train_s, "train_s_per_epoch_whole_epoch_rate": train_s_whole,
            "val_s_per_epoch": val_s, "s_per_epoch": epoch_s, "paper_epochs": epochs,
            "hours_paper_epochs": epochs * epoch_s / 3600.0}


# -------------------------------------------------------------------------------------- eval
def evaluate_rows(data: dict, ckpts: dict[str, str], device: str, s05: dict) -> dict[str, Any]:
    """Every Table I row and reference row on the rendered sequence 09 (exact depth)."""
    from ..config import from_dict
    from ..data.depth import DepthProvider
    from ..data.kitti import load_kitti_sequence
    from ..eval.parts import Parts, PartsConfig
    from ..eval.pipeline import EvalConfig, evaluate_sequence
    from ..eval.report import resolve_methods

    rows, missing = resolve_methods("all", "I")
    seq = load_kitti_sequence(data["root"], EVAL_SEQ, depth=True)
    depth = DepthProvider(seq, "dataset")
    parts = Parts(PartsConfig(device=device, **ckpts))
    cfg = from_dict(EvalConfig, {"scale": s05["scale"], "stride": int(s05["stride"]), "repeats": 1, "progress": True})
    n_pairs = len(range(0, len(seq) - cfg.stride, cfg.stride))
    out: dict[str, Any] = {}
    t0 = time.perf_counter()
    try:
        results = {r.spec.name: r for r in evaluate_sequence(seq, rows, parts.matcher, parts.refiner, parts.estimator,
                                                             depth, cfg)}
        errors: dict[str, str] = {}
    except Exception as exc:  # noqa: BLE001 - find the failing rows: each row alone
        results, errors = {}, {}
        for row in rows:
            try:
                results[row] = evaluate_sequence(seq, [row], parts.matcher, parts.refiner, parts.estimator, depth, cfg)[0]
            except Exception as e:  # noqa: BLE001 - recorded per row
                errors[row] = f"{type(e).__name__}: {e}"
        if not errors:
            errors = {"(all rows together)": f"{type(exc).__name__}: {exc}"}
    wall = time.perf_counter() - t0
    for row in rows:
        r = results.get(row)
        if r is None:
            out[row] = {"seconds_per_pair": None, "pairs": n_pairs, "failures": n_pairs, "error": errors.get(row)}
            continue
        m = r.row
        out[row] = {"seconds_per_pair": r.seconds / max(len(r.pairs), 1), "pairs": len(r.pairs),
                    "failures": int(m["failures"]), "error": None,
                    **{k: m[k] for k in ("RRE_deg", "RTE_m", "ATE_m")}}
    return {"sequence": EVAL_SEQ, "frames": len(seq), "pairs": n_pairs, "scale": cfg.scale, "stride": cfg.stride,
            "wall_s": wall, "rows": out, "not_implemented": missing, "errors": errors}


# ------------------------------------------------------------------------------------ report
def _fmt(v: Any, spec: str = ".3g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return format(v, spec)


def _portable(obj: Any) -> Any:
    """``obj`` with every path under the repository written relative to it (results travel)."""
    from ..paths import repo_root

    prefix = str(repo_root()) + "/"
    if isinstance(obj, str):
        return obj[len(prefix):] if obj.startswith(prefix) else obj
    if isinstance(obj, dict):
        return {k: _portable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_portable(v) for v in obj]
    return obj


def report_markdown(res: dict) -> str:
    """REPORT.md: machine, command, per-stage and per-row tables."""
    m, a = res["machine"], res["settings"]
    mem = "peak GPU memory (MiB)" if m["device"].startswith("cuda") else "peak GPU memory"
    lines = [
        "# GPU check of the paper path", "",
        f"- command: `{res['command']}`",
        f"- device: {m['device']} ({m['device_name']}); torch {m['torch']}, CUDA {m['cuda'] or 'none'}; "
        f"CPU {m['cpu']}, {m['cpu_threads']} torch threads",
        f"- wall time: {res['wall_s']:.1f} s (render {res['data']['render_s']:.1f} s, "
        f"train {sum(s['data_s'] + s['train_wall_s'] for s in res['stages'].values()):.1f} s, "
        f"eval {res['eval']['wall_s']:.1f} s)",
        f"- data: rendered KITTI layout at {a['image_hw'][0]}x{a['image_hw'][1]}, training sequences "
        f"{', '.join(res['data']['train_seqs'])} of {res['data']['train_frames']} frames, evaluation "
        f"sequence {EVAL_SEQ} of {res['data']['eval_frames']} frames; {a['steps']} steps per stage", "",
        "## Training (measured)", "",
        f"| stage | batch | steps (epochs x steps) | pairs/s (trainer) | steady pairs/s | s/step | steady s/step "
        f"| {mem} | peak RSS (MiB) | first / last loss |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in res["stages"].items():
        ls = s["loss_per_step"]
        lines.append(f"| {name} | {s['batch_size']} | {s['steps']} ({s['epochs']} x {s['steps_per_epoch']}) | "
                     f"{_fmt(s['pairs_per_s'])} | {_fmt(s['steady_pairs_per_s'])} | {_fmt(s['s_per_step'])} | "
                     f"{_fmt(s['steady_s_per_step'])} | {_fmt(s['peak_gpu_mem_mb'], '.0f')} | "
                     f"{_fmt(s['peak_rss_mb'], '.0f')} | {_fmt(ls[0] if ls else None, '.4g')} / "
                     f"{_fmt(ls[-1] if ls else None, '.4g')} |")
    lines += ["", "## One paper epoch (projected from the steady rate)", "",
              "| stage | paper train pairs | val pairs | steps/epoch | train s/epoch | val s/epoch | s/epoch "
              "| paper epochs | hours | data build, once (h) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, p in res["projection"].items():
        bound = "" if p["exact"] else " (at most)"
        lines.append(f"| {name} | {p['train_pairs']}{bound} | {p['val_pairs']} | {p['steps_per_epoch']} | "
                     f"{_fmt(p['train_s_per_epoch'], '.0f')} | {_fmt(p['val_s_per_epoch'], '.0f')} | "
                     f"{_fmt(p['s_per_epoch'], '.0f')} | {p['paper_epochs']} | {_fmt(p['hours_paper_epochs'], '.2f')} | "
                     f"{_fmt(None if p['data_build_s'] is None else p['data_build_s'] / 3600, '.2f')} |")
    total = sum(p["hours_paper_epochs"] for p in res["projection"].values())
    lines += ["", f"All stages, the paper's epochs: {_fmt(total, '.1f')} h on this device.", "",
              "## Evaluation (Table I rows and reference rows, sequence "
              f"{EVAL_SEQ}, {res['eval']['pairs']} pairs, scale {res['eval']['scale']})", "",
              "| row | s/pair | failures | RRE (deg) | RTE (m) | error |", "|---|---|---|---|---|---|"]
    for row, r in res["eval"]["rows"].items():
        lines.append(f"| {row} | {_fmt(r['seconds_per_pair'], '.4f')} | {r['failures']}/{r['pairs']} | "
                     f"{_fmt(r.get('RRE_deg'), '.3f')} | {_fmt(r.get('RTE_m'), '.4f')} | {r['error'] or ''} |")
    lines += ["", "## Notes", "",
              "- pairs/s (trainer): the trainer's `samples_per_s`, whole epochs (warm-up included); steady: wall "
              f"clock between consecutive steps, the first {WARMUP_STEPS} steps left out (none in a run of so few "
              "steps that nothing would be left)"
              + (", CUDA synchronised at every step." if m["device"].startswith("cuda") else "."),
              "- paper epoch: KITTI 00-08 frame counts through the tasks' pair index, split and caps; validation "
              "= paper validation pairs x measured s per validation pair + the measured rest of the epoch's end "
              "(precise BatchNorm, checkpoints); stages 2-3 counts are upper bounds (pairs with too few matches "
              "are dropped).",
              "- data build, once: the paper's pairs x the check's seconds per pair of building a matched-pair "
              "task's data (matching for ddpm, DDPM refinement and lifting for graph; the others read the match "
              "cache), on the device the overrides name.",
              "- peak RSS is the process peak so far (monotonic over the stages).",
              "- changes to the paper settings, per stage: `overrides` in results.json.", ""]
    return "\n".join(lines)


# -------------------------------------------------------------------------------------- run
def run_check(out: Path, device: str, steps: int, frames: int, image_hw: Sequence[int], train_seqs: int,
              train_frames: int, pairs: int, val_pairs: int, num_workers: int | None = None,
              render_workers: int = 1, min_corr: int | None = None, command: str = "") -> dict[str, Any]:
    """Render, train the five stages, evaluate, project (module docstring); returns results.json.

    ``min_corr`` (None: the tasks' own) replaces the matched-pair tasks' ``min_corr`` (``--quick``:
    the few tokens of a tiny image).
    """
    import torch

    from ..io.atomic import atomic_save_json
    from ..seeding import seed_everything

    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    work, ckdir, plots = out / "work", out / "checkpoints", out / "plots"
    shutil.rmtree(work, ignore_errors=True)  # match caches of earlier checkpoints
    for d in (work, ckdir, plots):
        d.mkdir(parents=True, exist_ok=True)
    settings = {n: stage_settings(n) for n in ("02", "03", "04", "05")}
    seed_everything(int(settings["02"]["seed"]))
    res: dict[str, Any] = {
        "command": command, "machine": machine_info(device),
        "settings": {"steps": steps, "frames": frames, "image_hw": list(image_hw), "train_seqs": train_seqs,
                     "train_frames": train_frames, "pairs": pairs, "val_pairs": val_pairs, "num_workers": num_workers,
                     "min_corr": min_corr, "warmup_steps": WARMUP_STEPS, "profile": "paper"},
        "stages": {}, "projection": {}, "overrides": {},
    }
    data = render_data(out, image_hw, [f"{k:02d}" for k in range(train_seqs)], train_frames, frames, render_workers)
    res["data"] = data
    ck = {n: ckdir / f"{n}.pt" for n in STAGES}

    s02 = settings["02"]
    task, over = _matcher_task(s02, data, image_hw, val_pairs, work)
    res["overrides"]["matcher"] = over
    res["stages"]["matcher"] = _train_stage("matcher", task, s02, device, ck["matcher"], steps, num_workers, plots)
    res["projection"]["matcher"] = project("matcher", res["stages"]["matcher"], s02, task.cfg)
    del task

    data_root = str(Path(data["root"]).parent)
    s03 = settings["03"]
    md, over = _matched_data(s03, data_root, res["stages"]["matcher"]["checkpoint"], device, pairs, min_corr, work)
    task = _ddpm_task(s03, md)
    res["overrides"]["ddpm"] = over
    res["stages"]["ddpm"] = _train_stage("ddpm", task, s03, device, ck["ddpm"], steps, num_workers, plots)
    res["projection"]["ddpm"] = project("ddpm", res["stages"]["ddpm"], s03, task.cfg)
    del task

    s04 = settings["04"]
    md, over = _matched_data(s04, data_root, res["stages"]["matcher"]["checkpoint"], device, pairs, min_corr, work)
    for name in ("graph", "dsac", "dfm"):
        task, extra = _stage3_task(name, s04, md, res["stages"]["ddpm"]["checkpoint"], work)
        res["overrides"][name] = {**over, **extra}
        res["stages"][name] = _train_stage(name, task, s04, device, ck[name], steps, num_workers, plots)
        res["projection"][name] = project(name, res["stages"][name], s04, task.cfg)
        del task
    for name in STAGES:
        res["overrides"][name].update(epochs=res["stages"][name]["epochs"],
                                      max_steps_per_epoch=res["stages"][name]["steps_per_epoch"],
                                      device=device, amp=res["stages"][name]["amp"])
        if num_workers is not None:
            res["overrides"][name]["num_workers"] = num_workers
    if device.startswith("cuda"):
        torch.cuda.empty_cache()

    ckpts = {"matcher_ckpt": res["stages"]["matcher"]["checkpoint"], "ddpm_ckpt": res["stages"]["ddpm"]["checkpoint"],
             "graph_ckpt": res["stages"]["graph"]["checkpoint"], "dsac_ckpt": res["stages"]["dsac"]["checkpoint"],
             "dfm_ckpt": res["stages"]["dfm"]["checkpoint"]}
    res["eval"] = evaluate_rows(data, ckpts, device, settings["05"])
    res["overrides"]["eval"] = {"kitti_root": data["root"], "repeats": 1, "n_frames": frames, "depth": "dataset",
                                "device": device}
    res["wall_s"] = time.perf_counter() - t_start
    atomic_save_json(out / "results.json", _portable(res))  # repository-relative paths
    (out / "REPORT.md").write_text(report_markdown(res))
    return res


# -------------------------------------------------------------------------------------- CLI
class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage block
        raise UsageError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m epidiff.bench.gpu_check", description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", help="cpu or cuda (cuda:N)")
    p.add_argument("--out", type=Path, default=Path("outputs/bench/gpu_check"),
                   help="folder for the data, checkpoints, plots, results.json and REPORT.md")
    p.add_argument("--steps", type=int, default=None, help=f"optimisation steps per stage (default {DEFAULTS['steps']})")
    p.add_argument("--frames", type=int, default=None, help=f"frames of the evaluation sequence (default {DEFAULTS['frames']})")
    p.add_argument("--image-hw", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="image and network size (default: the paper profile's image_height image_width, 480 640)")
    p.add_argument("--train-seqs", type=int, default=None,
                   help=f"rendered training sequences, 00 on (default {DEFAULTS['train_seqs']}; Stage 1 holds out whole sequences)")
    p.add_argument("--train-frames", type=int, default=None,
                   help=f"frames per training sequence (default {DEFAULTS['train_frames']})")
    p.add_argument("--pairs", type=int, default=None,
                   help=f"matched training pairs of stages 2-3 (default {DEFAULTS['pairs']})")
    p.add_argument("--val-pairs", type=int, default=None,
                   help=f"Stage 1 validation pairs per epoch (default {DEFAULTS['val_pairs']})")
    p.add_argument("--num-workers", type=int, default=None,
                   help="DataLoader workers of every stage (default: the notebooks' setting)")
    p.add_argument("--render-workers", type=int, default=None, help="rendering processes (default: CPUs available)")
    p.add_argument("--quick", action="store_true",
                   help=f"tiny sizes for a CPU wiring run ({', '.join(f'{k}={v}' for k, v in QUICK.items())})")
    return p


def _resolve_args(a: argparse.Namespace) -> dict[str, Any]:
    from ..devices import check_device
    from ..errors import ConfigError

    try:
        device = check_device(a.device, "--device")
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    base = {**DEFAULTS, **(QUICK if a.quick else {})}
    v = {k: getattr(a, k) if getattr(a, k) is not None else base.get(k)
         for k in ("steps", "frames", "train_seqs", "train_frames", "pairs", "val_pairs")}
    v["min_corr"] = base["min_corr"]
    for k, lo in (("steps", 1), ("frames", 3), ("train_seqs", 2), ("train_frames", 4), ("pairs", 2), ("val_pairs", 1)):
        if v[k] < lo:
            raise UsageError(f"--{k.replace('_', '-')}: expected an integer >= {lo}, got {v[k]}")
    if v["train_seqs"] > 9:
        raise UsageError(f"--train-seqs: expected at most 9 (KITTI 00-08), got {v['train_seqs']}")
    if a.num_workers is not None and a.num_workers < 0:
        raise UsageError(f"--num-workers: expected an integer >= 0, got {a.num_workers}")
    if a.image_hw is not None:
        hw = list(a.image_hw)
    elif a.quick:
        hw = list(QUICK["image_hw"])
    else:
        s02 = stage_settings("02")
        hw = [int(s02["image_height"]), int(s02["image_width"])]
    from ..config import from_dict
    from ..models.matcher import SparseEpiMatcherConfig

    try:
        from_dict(SparseEpiMatcherConfig, {"image_hw": hw})
    except ConfigError as exc:
        raise UsageError(f"--image-hw: {hw[0]} {hw[1]} does not fit the matcher ({exc})") from None
    try:
        ncpu = len(os.sched_getaffinity(0))
    except AttributeError:
        ncpu = os.cpu_count() or 1
    rw = a.render_workers if a.render_workers is not None else ncpu
    if rw < 1:
        raise UsageError(f"--render-workers: expected an integer >= 1, got {rw}")
    return {**v, "device": device, "image_hw": hw, "num_workers": a.num_workers, "render_workers": rw}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    prog = "python -m epidiff.bench.gpu_check"
    try:
        a = _parser().parse_args(argv)
        v = _resolve_args(a)
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    from ..errors import EpidiffError
    from ..paths import resolve

    command = " ".join([prog] + [shlex.quote(x) for x in argv])
    try:
        res = run_check(resolve(a.out), v["device"], v["steps"], v["frames"], v["image_hw"], v["train_seqs"],
                        v["train_frames"], v["pairs"], v["val_pairs"], v["num_workers"], v["render_workers"],
                        v["min_corr"], command)
    except EpidiffError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    print((resolve(a.out) / "REPORT.md").read_text())
    print(f"wrote {resolve(a.out) / 'results.json'} and REPORT.md in {res['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
