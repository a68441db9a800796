"""What each departure from the paper does: one variant per departure, retrained and evaluated (``make ablation``).

Starts from a profile whose run ``make reproduce PROFILE=<profile>`` has finished (``default``)
and reads the departures table of ``docs/DEVIATIONS.md`` (:mod:`epidiff.ablation`). For each
departure (and for ``all of them`` at once) the stage that reads the switch and every later
stage run again into ``outputs/ablation/<variant>/`` with the switch at the paper's value, the
earlier stages' outputs reused from the profile's run; notebook 05 then evaluates the rows the
departure affects on the profile's rendered sequence and, with ``--real-root``, on real KITTI
frames (a sequence no stage of the profile trained on). Writes ``<out>.md``, ``<out>.csv`` and
``<out>.png`` (default ``figures/ablation``).

Each step is skipped when nothing that determines it changed (the stamps of
``scripts/reproduce.py``), so an interrupted ablation continues where it stopped.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from epidiff.ablation import (
    ALL_OF_THEM,
    affected_rows,
    ablation_table,
    read_ablation,
    read_departures,
    slug,
    variant_parameters,
    variants as ablation_variants,
    with_measured_effects,
    write_ablation,
)
from epidiff.cli import ArgumentParser, reports_errors
from epidiff.errors import ConfigError
from epidiff.eval.methods import TABLE_I_ROWS
from epidiff.eval.results import RRE, ResultRow, read_metrics_json
from epidiff.io.atomic_files import atomic_write
from epidiff.params import resolve

sys.path.insert(0, str(Path(__file__).resolve().parent))
import reproduce  # noqa: E402  (the step runner and its stamps)

PROG = "scripts/ablation.py"
ROOT = reproduce.ROOT
DEVIATIONS = ROOT / "docs" / "DEVIATIONS.md"
EVAL_NB = "05"


def notebook(nb: str) -> Path:
    """The notebook ``NN_*.ipynb`` of ``nb``."""
    (path,) = (ROOT / "notebooks").glob(f"{nb}_*.ipynb")
    return path


def base_parameters(profile: str) -> dict[str, dict[str, Any]]:
    """``{NN: parameters}`` of stages 02-05 as a run of ``profile`` uses them (the profile chain
    merged into the parameters cell, :func:`epidiff.params.resolve`)."""
    reproduce.profile_dir(profile, reproduce.ROOT)
    return {nb: resolve(profile, nb, reproduce.ROOT, defaults=True) for nb in ("02", "03", "04", EVAL_NB)}


def real_evaluation(params: dict[str, Any], root: str, seq: str, n_frames: int, suffix: str = "_real") -> dict:
    """Notebook 05's parameters moved to real KITTI frames (stereo scale, SGBM depth), its outputs beside."""
    out = dict(params)
    out.update(kitti_root=root, seq=seq, n_frames=int(n_frames), first_frame=0, scale="stereo")
    out["out_dir"] = str(params["out_dir"]) + suffix
    out["table_out"] = str(Path(out["out_dir"]) / Path(str(params["table_out"])).name)
    return out


def table_rows(metrics_json: Path) -> dict[str, ResultRow]:
    """The table rows of a notebook-05 / 06 ``metrics.json`` by method (a missing file: ConfigError)."""
    if not metrics_json.is_file():
        raise ConfigError(f"{metrics_json}: not found (the evaluation of this variant has not run)")
    return {r.method: r for r in read_metrics_json(metrics_json)[0]}


def run_notebook(nb: str, params: dict, executed: Path, label: str) -> None:
    """Run notebook ``nb`` with ``params`` (stamped: skipped when unchanged); a failure: ConfigError."""
    path = notebook(nb)
    if reproduce.run_steps([path], {path: params}, executed, label=label) != 0:
        raise ConfigError(f"{label}: notebook {path.name} failed (its executed copy is in {executed})")


def _run_variant(stages: list[str], params: dict[str, dict], executed: Path, label: str) -> None:
    paths = [notebook(nb) for nb in stages if nb != EVAL_NB]
    if paths and reproduce.run_steps(paths, dict(zip(paths, (params[nb] for nb in stages))), executed, label=label):
        raise ConfigError(f"{label}: a training notebook failed (executed copies in {executed})")


def plot(records: list[dict], path: Path) -> Path:
    """Bars of the mean RRE of each variant's affected rows, base and variant, per evaluation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from epidiff.plotting import save_figure

    evals = sorted({r["evaluation"] for r in records})
    variants = list(dict.fromkeys(r["variant"] for r in records))
    fig, axes = plt.subplots(1, len(evals), figsize=(6 * len(evals), 0.35 * len(variants) + 1.5), squeeze=False)
    for ax, ev in zip(axes[0], evals):
        y = np.arange(len(variants))
        for k, (key, label) in enumerate(((f"{RRE.key}_base", "the suite"), (RRE.key, "switched to the paper"))):
            vals = [
                np.nanmean([r[key] for r in records if r["variant"] == v and r["evaluation"] == ev] or [np.nan])
                for v in variants
            ]
            ax.barh(y + 0.4 * k, vals, height=0.4, label=label)
        ax.set_yticks(y + 0.2, variants, fontsize=7)
        ax.set_xlabel("mean RRE of the affected rows (deg)")
        ax.set_title(ev)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)[0]


def write_effects(records: list[dict]) -> None:
    """The departures table's "measured effect" column of docs/DEVIATIONS.md from ``records``."""
    text = with_measured_effects(DEVIATIONS.read_text(), records)
    with atomic_write(DEVIATIONS) as fh:
        fh.write(text)
    print("wrote the measured effects of", len({r["variant"] for r in records}), "variants into", DEVIATIONS)


def add_base_arguments(ap: ArgumentParser, real_root_help: str) -> None:
    """The options this script and scripts/seeds.py share: the base profile and the real evaluation."""
    ap.add_argument("--profile", default="default", help="the base profile (its make reproduce run must have finished)")
    ap.add_argument("--real-root", help=real_root_help)
    ap.add_argument("--real-seq", default="06", help="its sequence (no stage of the profile may train on it)")
    ap.add_argument("--real-frames", type=int, default=51, help="frames of it from frame 0")


@reports_errors(PROG)
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    add_base_arguments(ap, "a KITTI odometry root for the real evaluation (none: rendered only)")
    ap.add_argument("--only", help="departures to run, separated by semicolons (default: every one and all of them)")
    ap.add_argument("--out", default="figures/ablation", help="stem of the .md, .csv and .png written")
    ap.add_argument("--dry-run", action="store_true", help="print each variant's stages and switches, run nothing")
    ap.add_argument(
        "--write-effects",
        action="store_true",
        help="write the measured effects into the departures table of docs/DEVIATIONS.md (make ablation does)",
    )
    ap.add_argument(
        "--effects-only",
        action="store_true",
        help="only write docs/DEVIATIONS.md's measured effects from an existing <out>.csv, run nothing",
    )
    args = ap.parse_args(argv)
    if args.effects_only:
        write_effects(read_ablation((ROOT / args.out).with_suffix(".csv")))
        return 0

    departures = read_departures(DEVIATIONS)
    variants = ablation_variants(departures)
    if args.only:
        wanted = [w.strip() for w in args.only.split(";") if w.strip()]
        known = {name for name, _ in variants}
        unknown = [w for w in wanted if w not in known]
        if unknown:
            raise ConfigError(f"--only: unknown departure(s) {unknown}; known: {sorted(known)}")
        variants = [v for v in variants if v[0] in wanted]
    base = base_parameters(args.profile)
    base_prefix = f"outputs/{args.profile}"
    evals = {"rendered": lambda p: p}
    if args.real_root:
        evals["real KITTI"] = lambda p: real_evaluation(p, args.real_root, args.real_seq, args.real_frames)
    if args.dry_run:
        for name, ds in variants:
            stages, _ = variant_parameters(base, ds, base_prefix, f"outputs/ablation/{slug(name)}")
            switches = ", ".join(f"{d.parameter}={d.paper_value!r}" for d in ds)
            print(f"{name}: retrain {stages[:-1]}, evaluate {list(evals)}; {switches}")
        return 0

    base_metrics = ROOT / str(base[EVAL_NB]["out_dir"]) / "metrics.json"
    if not base_metrics.is_file():
        raise ConfigError(f"{base_metrics}: not found; run `make reproduce PROFILE={args.profile}` first")
    base_results = {"rendered": table_rows(base_metrics)}
    if args.real_root:
        real = real_evaluation(base[EVAL_NB], args.real_root, args.real_seq, args.real_frames)
        run_notebook(EVAL_NB, real, ROOT / "outputs" / "ablation" / "base" / "executed", f"{args.profile} (real)")
        base_results["real KITTI"] = table_rows(ROOT / real["out_dir"] / "metrics.json")

    results = []
    for name, ds in variants:
        prefix = f"outputs/ablation/{slug(name)}"
        stages, params = variant_parameters(base, ds, base_prefix, prefix)
        rows = TABLE_I_ROWS if name == ALL_OF_THEM else affected_rows(ds)
        print(f"[variant] {name}: stages {stages}, rows {len(rows)}", flush=True)
        _run_variant(stages, params, ROOT / prefix / "executed", f"{prefix} ({name})")
        got = {}
        for ev, make in evals.items():
            p = {**make(params[EVAL_NB]), "methods": ";".join(rows) if rows else base[EVAL_NB]["methods"]}
            if rows:
                run_notebook(EVAL_NB, p, ROOT / prefix / f"executed_{slug(ev)}", f"{prefix} ({name}, {ev})")
                got[ev] = table_rows(ROOT / p["out_dir"] / "metrics.json")
        parameter = "" if name == ALL_OF_THEM else ds[0].parameter
        results.append((name, parameter, rows, got))
    records = ablation_table(base_results, results)
    cmd = f"make ablation PROFILE={args.profile}" + (
        f" (real KITTI: sequence {args.real_seq})" if args.real_root else ""
    )
    if args.only:
        cmd += f" ABLATION_ARGS=\"--only '{args.only}'\""
        n_all = len(departures) + 1
        which = f"{len(variants)} of the {n_all} variants of docs/DEVIATIONS.md (those `--only` names), each"
    else:
        which = "Each departure of docs/DEVIATIONS.md"
    caption = (
        f"{which} switched back to the paper's value alone (and all of them at once where listed), from "
        f"the `{args.profile}` profile, the affected rows only: the suite -> switched. Generated by `{cmd}` "
        "(scripts/ablation.py)."
    )
    paths = write_ablation(records, ROOT / args.out, caption)
    paths[".png"] = plot(records, ROOT / args.out)
    print("wrote", ", ".join(str(p) for p in paths.values()))
    if args.write_effects:
        write_effects(records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
