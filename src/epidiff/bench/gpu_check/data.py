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


def render_data(out: Path, image_hw: Sequence[int], train_seqs: Sequence[str], train_frames: int,
                eval_frames: int, workers: int) -> dict[str, Any]:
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
    return {"root": str(root), "train_seqs": list(train_seqs), "train_frames": int(train_frames),
            "eval_seq": EVAL_SEQ, "eval_frames": int(eval_frames), "image_hw": [H, W],
            "render_s": time.perf_counter() - t0, "render_processes": n}


def matcher_task(s: dict, data: dict, image_hw: Sequence[int], val_pairs: int, work: Path) -> tuple[Any, dict]:
    """Stage 1 task params as notebook 02 builds them, and the check's overrides."""
    from ...train.pair_data import root_spec
    from ...train.tasks import MatcherTask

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


def matched_data(s: dict, data_root: str, matcher_ckpt: str, device: str, pairs: int, min_corr: int | None,
                  work: Path) -> tuple[dict, dict]:
    """Data fields of the matched-pair tasks as notebooks 03 / 04 build them, and the overrides.

    The matching (and the DDPM refinement of Stage 3's data) runs on ``device``: through the
    tasks' ``device`` field where :class:`MatchedPairsConfig` has one, else through the
    matcher's ``matcher_params``.
    """
    import dataclasses

    from ...train.tasks.matched_pairs import MatchedPairsConfig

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


def ddpm_task(s: dict, data: dict) -> Any:
    from ...train import make_task

    return make_task("ddpm", dict(
        data, pos_shift=float(s["pos_shift"]),
        model=dict(num_steps=int(s["num_steps"]), ddim_steps=int(s["ddim_steps"]), d_model=int(s["d_model"]),
                   n_layers=int(s["n_layers"]), w1=float(s["w_samp"]), w2=float(s["w_ddpm"]), w3=float(s["w_rec"]),
                   target=s["target"], prior=s["prior"], consensus_model=s["consensus_model"])))


def stage3_task(name: str, s: dict, data: dict, refiner_ckpt: str, work: Path) -> tuple[Any, dict]:
    from ...train import make_task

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
