"""Dataset preparation of notebook 01: render the embedded default, open and index roots.

``dataset`` is one of ``"render"`` (the embedded default: ``root/kitti`` in KITTI layout with
sequences 00-10 and ``root/tartanair`` in TartanAir layout), ``"kitti"`` or ``"tartanair"`` (a real
root in the original layout).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError, DatasetError
from ..io.atomic import atomic_save_json
from .kitti import load_kitti_sequence, normalize_seq_id
from .pairs import build_pair_index
from .tartanair import load_tartanair_trajectory
from .types import StereoSequence

DATASETS = ("render", "kitti", "tartanair")
KITTI_SEQS = tuple(f"{i:02d}" for i in range(11))
#: KITTI sequences used for training (the paper: 00-08; 09 is the test sequence).
KITTI_TRAIN_SEQS = tuple(f"{i:02d}" for i in range(9))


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


def open_sequence(
    dataset: str,
    root: str | Path,
    seq: str | int = "09",
    env: str = "neighborhood",
    difficulty: str = "Easy",
    traj: str | int = "P000",
    n_frames: int | None = None,
) -> StereoSequence:
    """The sequence notebook 01 checks: KITTI ``seq`` for "render" and "kitti", else the trajectory."""
    _check_dataset(dataset)
    root = Path(root)
    if dataset == "tartanair":
        return load_tartanair_trajectory(root, env, difficulty, traj, n_frames=n_frames)
    return load_kitti_sequence(root / "kitti" if dataset == "render" else root, seq, n_frames=n_frames)


def kitti_training_sequences(root: str | Path, seqs=KITTI_TRAIN_SEQS) -> list[StereoSequence]:
    """The KITTI-layout training sequences present under ``root`` (with poses)."""
    root = Path(root)
    out = []
    for s in seqs:
        if (root / "sequences" / s).is_dir() and (root / "poses" / f"{s}.txt").is_file():
            out.append(load_kitti_sequence(root, s))
    if not out:
        raise DatasetError(
            f"{root}: no KITTI-layout training sequence among {list(seqs)} (sequences/SS with poses/SS.txt)"
        )
    return out


def training_sequences(
    dataset: str, root: str | Path, env: str = "neighborhood", difficulty: str = "Easy", traj: str | int = "P000"
) -> list[StereoSequence]:
    """Training sequences: KITTI layouts 00-08 (those present), or the one TartanAir trajectory."""
    _check_dataset(dataset)
    root = Path(root)
    if dataset == "tartanair":
        return [load_tartanair_trajectory(root, env, difficulty, traj)]
    return kitti_training_sequences(root / "kitti" if dataset == "render" else root)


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
