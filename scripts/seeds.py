"""The table rows over training seeds: stages 02-04 retrained with other seeds, Tables I and II again (``make seeds``).

Starts from a profile whose run ``make reproduce PROFILE=<profile>`` has finished (its seed, the
``seed`` of notebook 02, is the first of the spread). For every other seed of ``--seeds``,
notebooks 02-06 run into ``outputs/seeds/<profile>/seed<N>/`` with the training stages' ``seed``
set to it and every other parameter the profile's (data and caches shared); with
``--real-root`` notebook 05 also evaluates every seed's checkpoints on real KITTI frames no stage
trained on. Writes ``<out>.json``, ``<out>.csv``, ``<out>.md`` and ``<out>.png`` (default: where
notebook 07 of the profile reads them, its ``seeds_json``, ``figures/seeds`` for ``default``):
per row and metric the mean, standard deviation and range over the seeds
(:mod:`epidiff.eval.seeds`); ``make seeds`` then runs notebook 07 again, whose report shows them. Each step is skipped when nothing that determines it changed (the
stamps of ``scripts/reproduce.py``), so an interrupted run continues where it stopped.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from epidiff.cli import ArgumentParser, reports_errors
from epidiff.errors import ConfigError
from epidiff.eval.results import RRE
from epidiff.eval.seeds import seed_parameters, spread, write_spread
from epidiff.params import resolve

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ablation  # noqa: E402  (real_evaluation, run_notebook, table_rows)
import reproduce  # noqa: E402  (the step runner and its stamps)

PROG = "scripts/seeds.py"
ROOT = reproduce.ROOT
NOTEBOOKS = ("02", "03", "04", "05", "06")
#: The evaluations: the notebook whose metrics.json holds them.
EVALUATIONS = {"Table I (rendered KITTI)": "05", "Table II (rendered TartanAir)": "06"}
REAL = "real KITTI"


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.replace(",", " ").split()]
    except ValueError:
        raise ConfigError(f"--seeds: expected integers separated by spaces, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds: expected distinct integers, got {text!r}")
    return seeds


def plot(tables: dict[str, list[dict[str, Any]]], path: Path) -> Path:
    """Each row's RRE per seed (dots) and its mean (bar), one panel per evaluation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    from epidiff.plotting import save_figure

    fig, axes = plt.subplots(1, len(tables), figsize=(6 * len(tables), 4.5), squeeze=False)
    for ax, (ev, recs) in zip(axes[0], tables.items()):
        rre = [r for r in recs if r["metric"] == RRE.key]
        y = np.arange(len(rre))
        ax.barh(y, [r["mean"] for r in rre], color="0.85", label="mean")
        for k, r in enumerate(rre):
            ax.plot(r["values"], [k] * len(r["values"]), "o", ms=4, color="C0", label="a seed" if k == 0 else None)
        ax.set_yticks(y, [r["row"] for r in rre], fontsize=7)
        ax.invert_yaxis()
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())  # decade labels only: minor ones overlap
        ax.set_xlabel(RRE.header)
        ax.set_title(ev, fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)[0]


@reports_errors(PROG)
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    ablation.add_base_arguments(ap, "a KITTI odometry root for a real evaluation of every seed (none: rendered only)")
    ap.add_argument("--seeds", default="0 1 2", help="the training seeds, the profile's first (default: '0 1 2')")
    ap.add_argument(
        "--out", help="stem of the .json, .csv, .md and .png written (default: the profile's seeds_json of notebook 07)"
    )
    ap.add_argument("--dry-run", action="store_true", help="print each seed's runs, run nothing")
    args = ap.parse_args(argv)

    reproduce.profile_dir(args.profile, ROOT)
    base = {nb: resolve(args.profile, nb, ROOT, defaults=True) for nb in NOTEBOOKS}
    seeds = _seeds(args.seeds)
    base_seed = int(base["02"]["seed"])
    if seeds[0] != base_seed or any(int(base[nb]["seed"]) != base_seed for nb in ("03", "04")):
        raise ConfigError(
            f"--seeds: the first seed must be the profile's training seed {base_seed} (notebooks 02-04 of "
            f"params/{args.profile}), got {seeds[0]}"
        )
    base_prefix = f"outputs/{args.profile}"
    runs = {base_seed: base}
    for s in seeds[1:]:
        runs[s] = seed_parameters(base, s, base_prefix, f"outputs/seeds/{args.profile}/seed{s}")
    if args.dry_run:
        for s, params in runs.items():
            where = (
                "the profile's run" if s == base_seed else f"notebooks {list(NOTEBOOKS)} into {params['05']['out_dir']}"
            )
            print(f"seed {s}: {where}" + (f", and 05 on {args.real_root} {args.real_seq}" if args.real_root else ""))
        return 0
    for nb in ("05", "06"):
        metrics = ROOT / str(base[nb]["out_dir"]) / "metrics.json"
        if not metrics.is_file():
            raise ConfigError(f"{metrics}: not found; run `make reproduce PROFILE={args.profile}` first")

    rows: dict[str, dict[int, dict]] = {ev: {} for ev in EVALUATIONS}
    if args.real_root:
        rows[REAL] = {}
    for s, params in runs.items():
        prefix = Path(str(params["05"]["out_dir"])).parent
        if s != base_seed:
            paths = [ablation.notebook(nb) for nb in NOTEBOOKS]
            label = f"{prefix} (seed {s})"
            if reproduce.run_steps(
                paths, dict(zip(paths, (params[nb] for nb in NOTEBOOKS))), ROOT / prefix / "executed", label=label
            ):
                raise ConfigError(f"{label}: a notebook failed (executed copies in {ROOT / prefix / 'executed'})")
        for ev, nb in EVALUATIONS.items():
            rows[ev][s] = ablation.table_rows(ROOT / str(params[nb]["out_dir"]) / "metrics.json")
        if args.real_root:
            real = ablation.real_evaluation(params["05"], args.real_root, args.real_seq, args.real_frames)
            ablation.run_notebook("05", real, ROOT / prefix / "executed_real", f"{prefix} (seed {s}, real)")
            rows[REAL][s] = ablation.table_rows(ROOT / real["out_dir"] / "metrics.json")
    tables = {ev: spread(by_seed) for ev, by_seed in rows.items()}
    cmd = f"make seeds PROFILE={args.profile} SEEDS_ARGS=\"--seeds '{args.seeds}'"
    cmd += (
        f' --real-root <KITTI> --real-seq {args.real_seq} --real-frames {args.real_frames}"' if args.real_root else '"'
    )
    caption = (
        f"The rows of the `{args.profile}` profile over training seeds {', '.join(map(str, seeds))}: stages 02-04 "
        f"retrained from each seed, everything else as the profile's run. Generated by `{cmd}` (scripts/seeds.py)."
    )
    stem = ROOT / (
        args.out or str(Path(str(resolve(args.profile, "07", ROOT, defaults=True)["seeds_json"])).with_suffix(""))
    )
    paths = write_spread(tables, stem, caption)
    paths[".png"] = plot(tables, stem)
    print("wrote", ", ".join(str(p) for p in paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
