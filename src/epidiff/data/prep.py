"""Dataset preparation of notebook 01: render the embedded default, describe its roots as
:class:`epidiff.data.roots.RootSpec` (opened by :func:`epidiff.data.roots.open_root`) and index them.

``dataset`` is one of ``"render"`` (the embedded default: ``root/kitti`` in KITTI layout with
sequences 00-10 and ``root/tartanair`` in TartanAir layout), ``"kitti"`` or ``"tartanair"`` (a real
root in the original layout).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..config import from_dict
from ..errors import ConfigError
from ..geometry.stereo import SGBMConfig
from ..io.atomic_files import atomic_save_json
from .kitti import KITTI_TRAIN_SEQS, normalize_seq_id
from .pairs import build_pair_index
from .roots import RootSpec, open_root
from .types import StereoSequence

DATASETS = ("render", "kitti", "tartanair")
KITTI_SEQS = tuple(f"{i:02d}" for i in range(11))
__all__ = [
    "DATASETS",
    "KITTI_SEQS",
    "KITTI_TRAIN_SEQS",
    "render_default_dataset",
    "check_spec",
    "training_spec",
    "training_sequences",
    "save_pair_index",
]


def _check_dataset(dataset: str) -> None:
    if dataset not in DATASETS:
        raise ConfigError(f"dataset: expected one of {DATASETS}, got {dataset!r}")


def _one_thread() -> None:
    """Initializer of a render worker process: OpenCV on one thread (the workers fill the cores)."""
    import cv2

    cv2.setNumThreads(1)


def _render_job(job: tuple) -> str:
    """One sequence of :func:`render_default_dataset` (in a worker process, or in this one)."""
    from .render import render_kitti_layout, render_tartanair_layout

    kind, root, cfg, args = job
    if kind == "kitti":
        render_kitti_layout(root, seqs=args, cfg=cfg, progress=False)
        return f"kitti {args[0]}"
    render_tartanair_layout(root, cfg=cfg, progress=False, **args)
    return f"tartanair {args['traj']}"


def render_default_dataset(
    root: str | Path,
    eval_seq: str,
    kitti_eval,
    kitti_train,
    tartanair,
    env: str = "neighborhood",
    difficulty: str = "Easy",
    traj: str = "P000",
    workers: int | None = None,
) -> dict:
    """Render KITTI-layout sequences 00-10 (``eval_seq`` with ``kitti_eval``'s length, the others
    with ``kitti_train``'s) and one TartanAir-layout trajectory. Finished sequences with the same
    configuration are skipped by the renderer.

    Each sequence is its own job, rendered in ``workers`` processes (None: one per CPU core, at
    most one per job; 1: in this process). A sequence's frames depend only on its configuration
    and id (its own seed), so the files are the same whatever the number of workers.

    Returns:
        ``{"kitti": Path, "tartanair": Path}`` roots.
    """
    import os
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from tqdm.auto import tqdm

    root = Path(root)
    eval_seq = normalize_seq_id(eval_seq)
    ta_args = dict(env=env, difficulty=difficulty, traj=traj)
    jobs = [("kitti", root / "kitti", kitti_eval, (eval_seq,))]  # the longest jobs first
    jobs.append(("tartanair", root / "tartanair", tartanair, ta_args))
    jobs += [("kitti", root / "kitti", kitti_train, (s,)) for s in KITTI_SEQS if s != eval_seq]
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"render workers: expected None or an integer >= 1, got {workers!r}")
    n = min(len(jobs), workers or os.cpu_count() or 1)
    bar = tqdm(total=len(jobs), desc="render sequences")
    if n == 1:
        for job in jobs:
            bar.set_postfix_str(_render_job(job))
            bar.update()
    else:  # spawned, not forked: the parent may hold torch / OpenMP threads
        with ProcessPoolExecutor(n, mp_context=get_context("spawn"), initializer=_one_thread) as pool:
            for done in pool.map(_render_job, jobs):
                bar.set_postfix_str(done)
                bar.update()
    bar.close()
    return {"kitti": root / "kitti", "tartanair": root / "tartanair" / env / difficulty / traj}


def _layout_root(dataset: str, root: str | Path) -> tuple[str, Path]:
    """``(layout, root)`` of ``dataset``'s KITTI-layout or TartanAir-layout data."""
    _check_dataset(dataset)
    root = Path(root)
    if dataset == "tartanair":
        return "tartanair", root
    return "kitti", root / "kitti" if dataset == "render" else root


def check_spec(
    dataset: str,
    root: str | Path,
    seq: str | int = "09",
    env: str = "neighborhood",
    difficulty: str = "Easy",
    traj: str | int = "P000",
    depth_cache: str | Path | None = None,
    sgbm: SGBMConfig | dict | None = None,
) -> RootSpec:
    """The :class:`RootSpec` of the sequence notebook 01 checks: KITTI ``seq`` for "render" (under
    ``root/kitti``) and "kitti", else the trajectory; its depth StereoSGBM for the KITTI layout
    (the rendered ``depth_0/`` is not used), the dataset's depth else SGBM for TartanAir, cached
    under ``depth_cache`` with the ``sgbm`` settings (an :class:`epidiff.geometry.stereo.SGBMConfig`
    or its fields)."""
    layout, root = _layout_root(dataset, root)
    sgbm_fields = dataclasses.asdict(sgbm) if isinstance(sgbm, SGBMConfig) else dict(sgbm or {})
    fields: dict = {"layout": layout, "root": str(root), "sgbm": sgbm_fields}
    if depth_cache is not None:
        fields["depth_cache"] = str(depth_cache)
    if layout == "tartanair":
        fields.update(env=env, difficulty=difficulty, traj=traj, depth="dataset_or_sgbm")
    else:
        fields.update(seqs=[normalize_seq_id(seq)], depth="sgbm")
    return from_dict(RootSpec, fields)


def training_spec(
    dataset: str, root: str | Path, env: str = "neighborhood", difficulty: str = "Easy", traj: str | int = "P000"
) -> RootSpec:
    """The :class:`RootSpec` of the training sequences (no depth): KITTI layouts 00-08 (those
    present; under ``root/kitti`` for "render"), or the one TartanAir trajectory."""
    layout, root = _layout_root(dataset, root)
    fields: dict = {"layout": layout, "root": str(root), "depth": "none"}
    if layout == "tartanair":
        fields.update(env=env, difficulty=difficulty, traj=traj)
    return from_dict(RootSpec, fields)


def training_sequences(
    dataset: str, root: str | Path, env: str = "neighborhood", difficulty: str = "Easy", traj: str | int = "P000"
) -> list[StereoSequence]:
    """The sequences of :func:`training_spec` (:func:`epidiff.data.roots.open_root`)."""
    return open_root(training_spec(dataset, root, env, difficulty, traj)).sequences


def save_pair_index(seqs: list[StereoSequence], max_baseline: int, out_path: str | Path) -> dict:
    """Build and save the training pair index (rows ``seq_idx, i, j`` with ``1 <= j - i <= B``).

    Saved as JSON: ``{"sequences": [{"name", "root", "frames"}], "max_baseline", "n_pairs",
    "pairs": [[seq_idx, i, j], ...]}``; the same dict is returned.
    """
    index = build_pair_index([len(s) for s in seqs], max_baseline)
    rec = {
        "sequences": [{"name": s.name, "root": str(s.root), "frames": len(s)} for s in seqs],
        "max_baseline": int(max_baseline),
        "n_pairs": int(len(index)),
        "pairs": index.tolist(),
    }
    atomic_save_json(out_path, rec)
    return rec
