"""One whole check: render, train the five stages, evaluate the rows, project; writes results.json and REPORT.md."""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .data import ddpm_task, matched_data, matcher_task, render_data, stage3_task
from .machine import machine_info
from .projection import project
from .report import portable, report_markdown
from .rows import evaluate_rows
from .settings import STAGES, WARMUP_STEPS, stage_settings
from .stages import train_stage

__all__ = ["run_check"]


def run_check(
    out: Path,
    device: str,
    steps: int,
    frames: int,
    image_hw: Sequence[int],
    train_seqs: int,
    train_frames: int,
    pairs: int,
    val_pairs: int,
    num_workers: int | None = None,
    render_workers: int = 1,
    min_corr: int | None = None,
    command: str = "",
) -> dict[str, Any]:
    """Render, train the five stages, evaluate, project (package docstring); returns results.json.

    ``min_corr`` (None: the tasks' own) replaces the matched-pair tasks' ``min_corr`` (``--quick``:
    the few tokens of a tiny image).
    """
    import torch

    from ...io.atomic_files import atomic_save_json
    from ...seeding import seed_everything

    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    work, ckdir, plots = out / "work", out / "checkpoints", out / "plots"
    shutil.rmtree(work, ignore_errors=True)  # match caches of earlier checkpoints
    for d in (work, ckdir, plots):
        d.mkdir(parents=True, exist_ok=True)
    settings = {n: stage_settings(n) for n in ("02", "03", "04", "05")}
    seed_everything(int(settings["02"]["seed"]))
    res: dict[str, Any] = {
        "command": command,
        "machine": machine_info(device),
        "settings": {
            "steps": steps,
            "frames": frames,
            "image_hw": list(image_hw),
            "train_seqs": train_seqs,
            "train_frames": train_frames,
            "pairs": pairs,
            "val_pairs": val_pairs,
            "num_workers": num_workers,
            "min_corr": min_corr,
            "warmup_steps": WARMUP_STEPS,
            "profile": "paper",
        },
        "stages": {},
        "projection": {},
        "overrides": {},
    }
    data = render_data(out, image_hw, [f"{k:02d}" for k in range(train_seqs)], train_frames, frames, render_workers)
    res["data"] = data
    ck = {n: ckdir / f"{n}.pt" for n in STAGES}

    def stage(name: str, task: Any, s: dict, task_over: dict) -> None:
        rec, train_over = train_stage(name, task, s, device, ck[name], steps, num_workers, plots)
        res["stages"][name] = rec
        res["overrides"][name] = {"device": device, "train": train_over, "task": task_over}
        res["projection"][name] = project(name, rec, s, task.cfg)

    s02 = settings["02"]
    task, over = matcher_task(s02, data, image_hw, val_pairs, work)
    stage("matcher", task, s02, over)
    del task

    data_root, matcher_ckpt = str(Path(data["root"]).parent), res["stages"]["matcher"]["checkpoint"]
    s03 = settings["03"]
    params, over = matched_data(s03, data_root, matcher_ckpt, device, pairs, min_corr, work)
    task = ddpm_task(params)
    stage("ddpm", task, s03, over)
    del task

    s04 = settings["04"]
    params, over = matched_data(s04, data_root, matcher_ckpt, device, pairs, min_corr, work)
    for name in ("graph", "dsac", "dfm"):
        task, extra = stage3_task(name, params, res["stages"]["ddpm"]["checkpoint"], work)
        stage(name, task, s04, {**over, **extra})
        del task
    if device.startswith("cuda"):
        torch.cuda.empty_cache()

    ckpts = {
        "matcher_ckpt": res["stages"]["matcher"]["checkpoint"],
        "ddpm_ckpt": res["stages"]["ddpm"]["checkpoint"],
        "graph_ckpt": res["stages"]["graph"]["checkpoint"],
        "dsac_ckpt": res["stages"]["dsac"]["checkpoint"],
        "dfm_ckpt": res["stages"]["dfm"]["checkpoint"],
    }
    res["eval"] = evaluate_rows(data, ckpts, device, settings["05"])
    res["overrides"]["eval"] = {
        "kitti_root": data["root"],
        "repeats": 1,
        "n_frames": frames,
        "depth": "dataset",
        "device": device,
    }
    res["wall_s"] = time.perf_counter() - t_start
    atomic_save_json(out / "results.json", portable(res))  # repository-relative paths
    (out / "REPORT.md").write_text(report_markdown(res))
    return res
