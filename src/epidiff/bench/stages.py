"""Where the time of a pair goes: milliseconds per pair of every stage of four rows, beside SIFT + MAGSAC++.

``python -m epidiff.bench [--outputs outputs/default] [--kitti-root ROOT --seq 06] [--out DIR]``

Each row (:data:`ROWS`) runs alone through :func:`epidiff.eval.pipeline.evaluate_sequence`,
exactly as notebook 05 runs it (stereo scale, every frame's features computed once and reused by
its two pairs), under :func:`epidiff.timing.recording`; the library's named sections
(:data:`epidiff.timing.SECTIONS`) give the per-stage split, "other" is what no section covers
(image reading, tensor conversions, metrics). Every row of a data set runs in the same process
on the same pairs, after one untimed warm-up pair, so the ratios to SIFT + MAGSAC++ hold on a
loaded machine too. The data: a KITTI-layout rendering at the KITTI size 376x1241 (written once
into ``DIR/_data``, like notebook 01's evaluation sequence: noise, blur, exposure jitter, exact
depth) and, with ``--kitti-root``, real KITTI frames (SGBM depth, as notebook 05). Learned parts
use the checkpoints of a profile's outputs; a missing one stops the run naming the notebook
that writes it. The slowest stage of the full pipeline is profiled (cProfile, its top functions).

Writes ``DIR/bench.json``, ``DIR/BENCH.md`` and ``DIR/bench.png``; it asserts nothing.
"""

from __future__ import annotations

import cProfile
import io
import platform
import pstats
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..cli import ArgumentParser, reports_errors
from ..eval.results import RRE
from ..timing import SECTIONS, recording, stage_table

__all__ = ["BASELINE", "FULL", "ROWS", "bench_rows", "markdown", "run", "stage_table"]

BASELINE = "SIFT + MAGSAC++"
FULL = "Sparse Epi Matcher + DDPM + GraphDiffSVD"
#: The rows timed, the baseline first.
ROWS = (BASELINE, "Sparse Epi Matcher + MAGSAC++", "Sparse Epi Matcher + DDPM + MAGSAC++", FULL)
#: Sections that run inside another (inner -> outer): the outer one is reported without them.
NESTED = {"fine stage": "matching"}
_CHECKPOINTS = (
    ("matcher_ckpt", "02_train_matcher/matcher.pt"),
    ("ddpm_ckpt", "03_train_ddpm/ddpm.pt"),
    ("graph_ckpt", "04_train_graph_svd/graph.pt"),
    ("dsac_ckpt", "04_train_graph_svd/dsac.pt"),
    ("dfm_ckpt", "04_train_graph_svd/dfm.pt"),
)


def _stage_ms(times: dict, pairs: int, total_s: float) -> dict[str, float]:
    """Exclusive milliseconds per pair of every section (nested ones taken out of their outer
    section), plus ``other``: the rest of the row's wall-clock time."""
    sec = {name: times[name].seconds if name in times else 0.0 for name in SECTIONS}
    for inner, outer in NESTED.items():
        sec[outer] -= sec[inner]
    out = {name: 1e3 * s / pairs for name, s in sec.items()}
    out["other"] = 1e3 * max(total_s - sum(sec.values()), 0.0) / pairs
    return out


class _BuiltOnce:
    """The factories of a :class:`~epidiff.eval.parts.Parts`, each part built on its first use
    and reused (loading a checkpoint is not a pair's time)."""

    def __init__(self, parts) -> None:
        self._parts, self._built = parts, {}

    def _get(self, kind: str, name: str):
        if (kind, name) not in self._built:
            self._built[kind, name] = getattr(self._parts, kind)(name)
        return self._built[kind, name]

    def matcher(self, name: str):
        return self._get("matcher", name)

    def refiner(self, name: str):
        return self._get("refiner", name)

    def estimator(self, name: str):
        return self._get("estimator", name)


def bench_rows(seq, parts, depth_factory, rows=ROWS) -> dict[str, Any]:
    """Time each row of ``rows`` alone on every consecutive pair of ``seq``.

    ``depth_factory()`` gives a fresh depth provider per row (no row reuses another's depth).
    Returns ``{row: {"ms_per_pair", "pairs_per_s", "stages_ms", "failures", "pairs",
    "ratio_to_baseline"}}``.
    """
    from ..eval.pipeline import EvalConfig, evaluate_sequence

    cfg = EvalConfig(scale="stereo", progress=False)
    pairs = len(seq) - 1
    out: dict[str, Any] = {}
    for row in rows:
        # untimed warm-up pair: lazy imports, first-call allocations, OpenCV / torch kernels
        evaluate_sequence(seq.subset(0, 2), [row], parts.matcher, parts.refiner, parts.estimator, depth_factory(), cfg)
        depth = depth_factory()
        with recording() as times:
            t0 = time.perf_counter()
            (res,) = evaluate_sequence(seq, [row], parts.matcher, parts.refiner, parts.estimator, depth, cfg)
            total = time.perf_counter() - t0
        out[row] = {
            "ms_per_pair": 1e3 * total / pairs,
            "pairs_per_s": pairs / total,
            "stages_ms": _stage_ms(times, pairs, total),
            "failures": res.row.failures,
            "pairs": pairs,
            RRE.key: res.row[RRE.key],
        }
    base = out.get(BASELINE)
    for r in out.values():
        r["ratio_to_baseline"] = r["pairs_per_s"] / base["pairs_per_s"] if base else None
    return out


def _profile_full(seq, parts, depth_factory, top: int = 15) -> dict[str, Any]:
    """cProfile of the full pipeline on ``seq``: its slowest stage and the top functions by
    internal time."""
    from ..eval.pipeline import EvalConfig, evaluate_sequence

    prof = cProfile.Profile()
    depth = depth_factory()
    with recording() as times:
        prof.enable()
        evaluate_sequence(
            seq,
            [FULL],
            parts.matcher,
            parts.refiner,
            parts.estimator,
            depth,
            EvalConfig(scale="stereo", progress=False),
        )
        prof.disable()
    stages = _stage_ms(times, len(seq) - 1, 0.0)
    stages.pop("other")
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).strip_dirs().sort_stats("tottime").print_stats(top)
    lines = [ln for ln in buf.getvalue().splitlines() if ln.strip()]
    start = next((k for k, ln in enumerate(lines) if ln.lstrip().startswith("ncalls")), 0)
    return {"slowest_stage": max(stages, key=stages.get), "top_functions": lines[start : start + top + 1]}


def _datasets(out: Path, pairs: int, kitti_root: Path | None, seq_id: str, first: int):
    """``[(label, sequence, depth_factory)]``: the rendering and, when given, real KITTI."""
    from ..config import from_dict
    from ..data.depth import DepthProvider
    from ..data.kitti import load_kitti_sequence
    from ..data.render import RenderConfig, render_kitti_layout

    cfg = from_dict(
        RenderConfig, height=376, width=1241, n_frames=pairs + 1, noise_sigma=2.0, blur_px=1.0, exposure_jitter=0.03
    )
    render_kitti_layout(out / "_data", ["09"], cfg, progress=False)
    rendered = load_kitti_sequence(out / "_data", "09", depth="auto")
    sets = [("rendered KITTI layout, 376x1241", rendered, lambda: DepthProvider(rendered, "auto"))]
    if kitti_root is not None:
        real = load_kitti_sequence(kitti_root, seq_id).subset(first, pairs + 1)
        h, w = real.image_size
        sets.append(
            (f"real KITTI {seq_id} frames {first}-{first + pairs}, {h}x{w}", real, lambda: DepthProvider(real, "sgbm"))
        )
    return sets


def run(out: Path, outputs: Path, pairs: int, threads: int, kitti_root: Path | None, seq_id: str, first: int) -> dict:
    """The benchmark (module docstring); returns what ``bench.json`` holds but the command and
    the checkpoints' folder as given, which :func:`main` adds."""
    import cv2
    import torch

    from ..devices import cpu_description
    from ..eval.parts import Parts, PartsConfig

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    parts = _BuiltOnce(Parts(PartsConfig(device="cpu", checkpoints={k: str(outputs / sub) for k, sub in _CHECKPOINTS})))
    res: dict[str, Any] = {
        "machine": {
            "cpu": cpu_description(),
            "threads": threads,
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
        "pairs": pairs,
        "datasets": {},
    }
    sets = _datasets(out, pairs, kitti_root, seq_id, first)
    for label, seq, depth_factory in sets:
        res["datasets"][label] = {"image_hw": list(seq.image_size), "rows": bench_rows(seq, parts, depth_factory)}
    label, seq, depth_factory = sets[-1]  # the real frames when given
    res["profile"] = {"data": label, **_profile_full(seq, parts, depth_factory)}
    return res


def markdown(res: dict[str, Any], command: str) -> str:
    """``BENCH.md``: per data set the per-stage table, then the profile of the full pipeline."""
    m = res["machine"]
    lines = [
        "# Where the time of a pair goes",
        "",
        f"`{command}` on {m['cpu']['model']} ({', '.join(m['cpu']['flags'])}), {m['threads']} threads, "
        f"torch {m['torch']}; checkpoints of "
        f"`{res['checkpoints']}`; {res['pairs']} consecutive pairs per row, each row alone.",
    ]
    for label, d in res["datasets"].items():
        lines += ["", *stage_table(label, d["rows"])]
    p = res["profile"]
    lines += [
        "",
        f"## Profile of {FULL} ({p['data']}): slowest stage `{p['slowest_stage']}`",
        "",
        "```",
        *p["top_functions"],
        "```",
    ]
    return "\n".join(lines) + "\n"


def plot(res: dict[str, Any], path: Path) -> None:
    """Stacked bars: milliseconds per pair of each stage, per row, per data set."""
    import matplotlib.pyplot as plt

    from ..plotting import save_figure

    sets = res["datasets"]
    fig, axes = plt.subplots(1, len(sets), figsize=(7 * len(sets), 4.5), squeeze=False)
    stages = [*SECTIONS, "other"]
    colours = plt.get_cmap("tab10")
    for ax, (label, d) in zip(axes[0], sets.items()):
        names = list(d["rows"])
        left = np.zeros(len(names))
        for k, s in enumerate(stages):
            v = np.array([d["rows"][n]["stages_ms"].get(s, 0.0) for n in names])
            ax.barh(names, v, left=left, color=colours(k), label=s)
            left += v
        ax.set_xlabel("ms per pair")
        ax.set_title(label)
        ax.invert_yaxis()
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(stages), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))  # the legend below the bars
    save_figure(fig, path)


@reports_errors("python -m epidiff.bench")
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m epidiff.bench", description=__doc__.splitlines()[0])
    ap.add_argument(
        "--out", type=Path, default=Path("outputs/bench/stages"), help="folder for bench.json, BENCH.md, bench.png"
    )
    ap.add_argument(
        "--outputs", type=Path, default=Path("outputs/default"), help="profile outputs holding the checkpoints"
    )
    ap.add_argument("--pairs", type=int, default=20, help="consecutive pairs per row and data set")
    ap.add_argument("--threads", type=int, default=2, help="torch / OpenCV threads")
    ap.add_argument("--kitti-root", type=Path, default=None, help="real KITTI odometry root (sequences/, poses/)")
    ap.add_argument("--seq", default="06", help="sequence of --kitti-root")
    ap.add_argument("--first-frame", type=int, default=0, help="first frame of --kitti-root's sequence")
    args = ap.parse_args(argv)
    from ..io.atomic_files import atomic_save_json, atomic_write
    from ..paths import resolve

    if args.pairs < 2:
        ap.error(f"--pairs: expected >= 2, got {args.pairs}")
    out = resolve(args.out)
    out.mkdir(parents=True, exist_ok=True)
    words = list(argv if argv is not None else sys.argv[1:])
    for k, w in enumerate(words[:-1]):  # the command as run, the dataset's place on this machine left out
        if w == "--kitti-root":
            words[k + 1] = "KITTI_ROOT"
    kitti = resolve(args.kitti_root) if args.kitti_root else None
    res = run(out, resolve(args.outputs), args.pairs, args.threads, kitti, args.seq, args.first_frame)
    res["checkpoints"] = str(args.outputs)
    res["command"] = " ".join(["python -m epidiff.bench", *words])
    atomic_save_json(out / "bench.json", res)
    with atomic_write(out / "BENCH.md") as fh:
        fh.write(markdown(res, res["command"]))
    plot(res, out / "bench")
    print((out / "BENCH.md").read_text())
    return 0
