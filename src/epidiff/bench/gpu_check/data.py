"""The check's data: the rendered KITTI-layout sequences, and each stage's task built from them as its notebook builds it."""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .settings import EVAL_SEQ

__all__ = ["render_data", "matcher_task", "matched_data", "ddpm_task", "stage3_task"]


def _render_one(root: str, sid: str, cfg_dict: dict) -> str:
    from ...config import from_dict
    from ...data.render import RenderConfig, render_kitti_layout

    render_kitti_layout(root, [sid], from_dict(RenderConfig, cfg_dict), progress=False)
    return sid


def render_data(
    out: Path, image_hw: Sequence[int], train_seqs: Sequence[str], train_frames: int, eval_frames: int, workers: int
) -> dict[str, Any]:
    """Render (or reuse) the KITTI-layout training sequences and sequence 09 under ``out/data/kitti``.

    Training sequences of 00-08 not asked for are removed, so that the tasks that take "the
    sequences of 00-08 present" train on exactly ``train_seqs``.
    """
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing as mp

    from tqdm import tqdm

    from ...data.prep import KITTI_TRAIN_SEQS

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
    return {
        "root": str(root),
        "train_seqs": list(train_seqs),
        "train_frames": int(train_frames),
        "eval_seq": EVAL_SEQ,
        "eval_frames": int(eval_frames),
        "image_hw": [H, W],
        "render_s": time.perf_counter() - t0,
        "render_processes": n,
    }


def matcher_task(s: dict, data: dict, image_hw: Sequence[int], val_pairs: int, work: Path) -> tuple[Any, dict]:
    """Stage 1 task as notebook 02 builds it from the profile's ``task``, and the check's overrides.

    The rendered root replaces the profile's roots, with the settings of its first root (layout,
    depth, frames); all training pairs (``max_pairs`` None), ``val_pairs`` validation pairs.
    """
    from ...train.tasks import MatcherTask

    task = s["task"]
    root = {**task["roots"][0], "root": data["root"], "seqs": list(data["train_seqs"])}
    if root.get("depth") == "sgbm" or "depth_cache" in root:
        root["depth_cache"] = str(work / "sgbm")
    over = {"roots": [root], "image_hw": [int(v) for v in image_hw], "max_pairs": None, "max_val_pairs": int(val_pairs)}
    return MatcherTask({**task, **over, "split_seed": int(s["seed"])}), over


def matched_data(
    s: dict, data_root: str, matcher_ckpt: str, device: str, pairs: int, min_corr: int | None, work: Path
) -> tuple[dict, dict]:
    """Parameters of the matched-pair tasks as notebooks 03 / 04 build them from the profile's
    ``task`` (``device`` and ``data_seed`` filled in), and the check's overrides of that mapping.

    The matching (and the DDPM refinement of Stage 3's data) runs on ``device``.
    """
    task = s["task"]
    over: dict[str, Any] = {
        "data": "render",
        "root": data_root,
        "matcher_ckpt": matcher_ckpt if task["matcher"] == "Sparse Epi Matcher" else None,
        "max_pairs": int(pairs),
        "match_cache": str(work / "matches"),
    }
    if min_corr is not None:
        over["min_corr"] = int(min_corr)
    return {**task, **over, "device": device, "data_seed": int(s["seed"])}, over


def ddpm_task(params: dict) -> Any:
    """Stage 2 task from the parameters of :func:`matched_data` (notebook 03)."""
    from ...train import make_task

    return make_task("ddpm", params)


def stage3_task(name: str, params: dict, refiner_ckpt: str, work: Path) -> tuple[Any, dict]:
    """Stage 3 task ``name`` (graph, dsac, dfm) from the parameters of :func:`matched_data` as
    notebook 04 builds it, and the check's further overrides of ``task``."""
    from ...train import make_task
    from ...train.tasks.baselines_task import baseline_params

    if name == "graph":
        over = {"refiner_ckpt": refiner_ckpt, "depth_cache": str(work / "sgbm")}
        return make_task("graph", {**params, **over}), over
    return make_task(name, baseline_params(params)), {}
