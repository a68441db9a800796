"""One paper epoch per stage, projected: the paper's pairs on KITTI 00-08 over the measured rates."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .settings import STAGES, setting

__all__ = ["KITTI_TRAIN_FRAMES", "paper_epoch_pairs", "project"]


#: Frames of the KITTI odometry training sequences 00-08 (public, fixed).
KITTI_TRAIN_FRAMES: dict[str, int] = {
    "00": 4541,
    "01": 1101,
    "02": 4661,
    "03": 801,
    "04": 271,
    "05": 2761,
    "06": 1101,
    "07": 1101,
    "08": 4071,
}


def paper_epoch_pairs(stage: str, s: dict, task_cfg: Any = None) -> dict[str, Any]:
    """Training and validation pairs of one paper epoch of ``stage`` on KITTI 00-08.

    Stage 1: :func:`~epidiff.data.pairs.build_pair_index` of the sequences of the first of the
    profile's ``task.roots`` (all of 00-08 when it names none), split by
    :func:`~epidiff.train.pair_data.split_pairs` and capped as the task does, with the
    :class:`~epidiff.train.tasks.MatcherTaskConfig` the notebook builds from ``task``. Stages 2
    and 3: the same index over ``task.max_baseline`` capped at ``task.max_pairs`` and split as
    :func:`~epidiff.train.tasks.matched_pairs.split_records` (``val_fraction`` of ``task_cfg``);
    pairs the tasks drop (fewer than ``min_corr`` matches, no motion) are not known beforehand, so
    those counts are upper bounds.
    """
    from ...config import from_dict
    from ...data.pairs import build_pair_index
    from ...train.pair_data import RootSpec, split_pairs, subsample_pairs
    from ...train.tasks import MatcherTaskConfig

    task = s["task"]
    if stage == "matcher":
        cfg = from_dict(MatcherTaskConfig, {**task, "split_seed": int(s["seed"])})
        seqs = list(from_dict(RootSpec, cfg.roots[0]).seqs or KITTI_TRAIN_FRAMES)
        index = build_pair_index([KITTI_TRAIN_FRAMES[q] for q in seqs], cfg.max_baseline, cfg.stride)
        tr, va = split_pairs(index, cfg.val_fraction, cfg.split_seed)
        tr = subsample_pairs(tr, cfg.max_pairs, cfg.split_seed)
        va = subsample_pairs(va, cfg.max_val_pairs, cfg.split_seed + 1)
        held = sorted({seqs[k] for k in np.unique(va[:, 0])})
        return {
            "sequences": seqs,
            "pairs": int(len(index)),
            "train_pairs": int(len(tr)),
            "val_pairs": int(len(va)),
            "val_sequences": held,
            "exact": True,
        }
    seqs = list(KITTI_TRAIN_FRAMES)
    n = len(build_pair_index([KITTI_TRAIN_FRAMES[q] for q in seqs], int(task["max_baseline"])))
    n = min(n, int(task["max_pairs"])) if task["max_pairs"] else n
    n_val = max(1, int(round(float(task_cfg.val_fraction) * n)))
    return {"sequences": seqs, "pairs": n, "train_pairs": n - n_val, "val_pairs": n_val, "exact": False}


def project(stage: str, rec: dict, s: dict, task_cfg: Any) -> dict[str, Any]:
    """Seconds of one paper epoch from the measured rates, and hours of the paper's epochs."""
    p = paper_epoch_pairs(stage, s, task_cfg)
    epochs = int(setting(s, STAGES[stage][1]))
    train_s = p["train_pairs"] / rec["steady_pairs_per_s"]
    train_s_whole = p["train_pairs"] / rec["pairs_per_s"]
    val_s = rec["epoch_fixed_s"] + p["val_pairs"] * rec["val_s_per_pair"]
    epoch_s = train_s + val_s
    # building the data of a matched-pair task (matching, refinement, descriptors / lifting) runs once per training
    data_s = p["pairs"] * rec["data_s_per_pair"] if stage != "matcher" else None
    return {
        **p,
        "batch_size": rec["batch_size"],
        "steps_per_epoch": math.ceil(p["train_pairs"] / rec["batch_size"]),
        "data_build_s": data_s,
        "train_s_per_epoch": train_s,
        "train_s_per_epoch_whole_epoch_rate": train_s_whole,
        "val_s_per_epoch": val_s,
        "s_per_epoch": epoch_s,
        "paper_epochs": epochs,
        "hours_paper_epochs": epochs * epoch_s / 3600.0,
    }
