"""``python -m epidiff.bench.gpu_check``: the check's command line (arguments, sizes, exit status)."""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path
from typing import Any

from .run import run_check
from .settings import stage_settings

__all__ = ["QUICK", "DEFAULTS", "UsageError", "main"]


#: First line of ``--help``.
DESCRIPTION = "GPU check: the paper path end to end on one device, with the time of one paper epoch per stage."
#: Sizes of ``--quick`` (a CPU wiring run); explicit arguments win.
QUICK = {
    "steps": 2,
    "frames": 4,
    "image_hw": [96, 128],
    "train_seqs": 2,
    "train_frames": 6,
    "pairs": 16,
    "val_pairs": 4,
    "min_corr": 8,
}
DEFAULTS = {
    "steps": 300,
    "frames": 100,
    "train_seqs": 3,
    "train_frames": 200,
    "pairs": 200,
    "val_pairs": 32,
    "min_corr": None,
}


class UsageError(Exception):
    """A bad command-line argument (one line, exit status 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage block
        raise UsageError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m epidiff.bench.gpu_check", description=DESCRIPTION)
    p.add_argument("--device", default="cuda", help="cpu or cuda (cuda:N)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("outputs/bench/gpu_check"),
        help="folder for the data, checkpoints, plots, results.json and REPORT.md",
    )
    p.add_argument(
        "--steps", type=int, default=None, help=f"optimisation steps per stage (default {DEFAULTS['steps']})"
    )
    p.add_argument(
        "--frames", type=int, default=None, help=f"frames of the evaluation sequence (default {DEFAULTS['frames']})"
    )
    p.add_argument(
        "--image-hw",
        type=int,
        nargs=2,
        default=None,
        metavar=("H", "W"),
        help="image and network size (default: the paper profile's task image_hw, 480 640)",
    )
    p.add_argument(
        "--train-seqs",
        type=int,
        default=None,
        help=f"rendered training sequences, 00 on (default {DEFAULTS['train_seqs']}; Stage 1 holds out whole sequences)",
    )
    p.add_argument(
        "--train-frames",
        type=int,
        default=None,
        help=f"frames per training sequence (default {DEFAULTS['train_frames']})",
    )
    p.add_argument(
        "--pairs", type=int, default=None, help=f"matched training pairs of stages 2-3 (default {DEFAULTS['pairs']})"
    )
    p.add_argument(
        "--val-pairs",
        type=int,
        default=None,
        help=f"Stage 1 validation pairs per epoch (default {DEFAULTS['val_pairs']})",
    )
    p.add_argument(
        "--num-workers",
        type=int,
        default=None,
        help="DataLoader workers of every stage (default: the notebooks' setting)",
    )
    p.add_argument("--render-workers", type=int, default=None, help="rendering processes (default: CPUs available)")
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"tiny sizes for a CPU wiring run ({', '.join(f'{k}={v}' for k, v in QUICK.items())})",
    )
    return p


def _resolve_args(a: argparse.Namespace) -> dict[str, Any]:
    from ...devices import check_device
    from ...errors import ConfigError

    try:
        device = check_device(a.device, "--device")
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    base = {**DEFAULTS, **(QUICK if a.quick else {})}
    v = {
        k: getattr(a, k) if getattr(a, k) is not None else base.get(k)
        for k in ("steps", "frames", "train_seqs", "train_frames", "pairs", "val_pairs")
    }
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
        hw = [int(v) for v in stage_settings("02")["task"]["image_hw"]]
    from ...config import from_dict
    from ...models.matcher import SparseEpiMatcherConfig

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
    from ...errors import EpidiffError
    from ...paths import resolve

    command = " ".join([prog] + [shlex.quote(x) for x in argv])
    try:
        res = run_check(
            resolve(a.out),
            v["device"],
            v["steps"],
            v["frames"],
            v["image_hw"],
            v["train_seqs"],
            v["train_frames"],
            v["pairs"],
            v["val_pairs"],
            v["num_workers"],
            v["render_workers"],
            v["min_corr"],
            command,
        )
    except EpidiffError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    print((resolve(a.out) / "REPORT.md").read_text())
    print(f"wrote {resolve(a.out) / 'results.json'} and REPORT.md in {res['wall_s']:.1f} s")
    return 0
