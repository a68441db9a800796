"""The check's REPORT.md, and its results with repository-relative paths."""

from __future__ import annotations

import math
from typing import Any

from ...eval.results import RRE, RTE
from .settings import EVAL_SEQ, WARMUP_STEPS

__all__ = ["fmt", "portable", "report_markdown"]


def fmt(v: Any, spec: str = ".3g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return format(v, spec)


def portable(obj: Any) -> Any:
    """``obj`` with every path under the repository written relative to it (results travel)."""
    from ...paths import repo_root

    prefix = str(repo_root()) + "/"
    if isinstance(obj, str):
        return obj[len(prefix) :] if obj.startswith(prefix) else obj
    if isinstance(obj, dict):
        return {k: portable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [portable(v) for v in obj]
    return obj


def report_markdown(res: dict) -> str:
    """REPORT.md: machine, command, per-stage and per-row tables."""
    m, a = res["machine"], res["settings"]
    mem = "peak GPU memory (MiB)" if m["device"].startswith("cuda") else "peak GPU memory"
    lines = [
        "# GPU check of the paper path",
        "",
        f"- command: `{res['command']}`",
        f"- device: {m['device']} ({m['device_name']}); torch {m['torch']}, CUDA {m['cuda'] or 'none'}; "
        f"CPU {m['cpu']}, {m['cpu_threads']} torch threads",
        f"- wall time: {res['wall_s']:.1f} s (render {res['data']['render_s']:.1f} s, "
        f"train {sum(s['data_s'] + s['train_wall_s'] for s in res['stages'].values()):.1f} s, "
        f"eval {res['eval']['wall_s']:.1f} s)",
        f"- data: rendered KITTI layout at {a['image_hw'][0]}x{a['image_hw'][1]}, training sequences "
        f"{', '.join(res['data']['train_seqs'])} of {res['data']['train_frames']} frames, evaluation "
        f"sequence {EVAL_SEQ} of {res['data']['eval_frames']} frames; {a['steps']} steps per stage",
        "",
        "## Training (measured)",
        "",
        f"| stage | batch | steps (epochs x steps) | pairs/s (trainer) | steady pairs/s | s/step | steady s/step "
        f"| {mem} | peak RSS (MiB) | first / last loss |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in res["stages"].items():
        ls = s["loss_per_step"]
        lines.append(
            f"| {name} | {s['batch_size']} | {s['steps']} ({s['epochs']} x {s['steps_per_epoch']}) | "
            f"{fmt(s['pairs_per_s'])} | {fmt(s['steady_pairs_per_s'])} | {fmt(s['s_per_step'])} | "
            f"{fmt(s['steady_s_per_step'])} | {fmt(s['peak_gpu_mem_mb'], '.0f')} | "
            f"{fmt(s['peak_rss_mb'], '.0f')} | {fmt(ls[0] if ls else None, '.4g')} / "
            f"{fmt(ls[-1] if ls else None, '.4g')} |"
        )
    lines += [
        "",
        "## One paper epoch (projected from the steady rate)",
        "",
        "| stage | paper train pairs | val pairs | steps/epoch | train s/epoch | val s/epoch | s/epoch "
        "| paper epochs | hours | data build, once (h) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, p in res["projection"].items():
        bound = "" if p["exact"] else " (at most)"
        lines.append(
            f"| {name} | {p['train_pairs']}{bound} | {p['val_pairs']} | {p['steps_per_epoch']} | "
            f"{fmt(p['train_s_per_epoch'], '.0f')} | {fmt(p['val_s_per_epoch'], '.0f')} | "
            f"{fmt(p['s_per_epoch'], '.0f')} | {p['paper_epochs']} | {fmt(p['hours_paper_epochs'], '.2f')} | "
            f"{fmt(None if p['data_build_s'] is None else p['data_build_s'] / 3600, '.2f')} |"
        )
    total = sum(p["hours_paper_epochs"] for p in res["projection"].values())
    lines += [
        "",
        f"All stages, the paper's epochs: {fmt(total, '.1f')} h on this device.",
        "",
        "## Evaluation (Table I rows and reference rows, sequence "
        f"{EVAL_SEQ}, {res['eval']['pairs']} pairs, scale {res['eval']['scale']})",
        "",
        f"| row | s/pair | failures | {RRE.header} | {RTE.header} | error |",
        "|---|---|---|---|---|---|",
    ]
    for row, r in res["eval"]["rows"].items():
        lines.append(
            f"| {row} | {fmt(r['seconds_per_pair'], '.4f')} | {r['failures']}/{r['pairs']} | "
            f"{fmt(r.get(RRE.key), '.3f')} | {fmt(r.get(RTE.key), '.4f')} | {r['error'] or ''} |"
        )
    lines += [
        "",
        "## Notes",
        "",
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
        "- changes to the paper settings, per stage: `overrides` in results.json.",
        "",
    ]
    return "\n".join(lines)
