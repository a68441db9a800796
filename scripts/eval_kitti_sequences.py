"""Evaluate several KITTI sequences in parallel processes (notebook 05 once per sequence).

    .venv/bin/python scripts/eval_kitti_sequences.py --seqs 00 05 09 --workers 2 \\
        --profile default -p kitti_root /data/kitti -p n_frames -1

Each sequence runs `notebooks/05_eval_kitti.ipynb` through papermill in its own process with
`params/<profile>/05.yaml` plus the `-p` overrides, writing to `OUT/<seq>/` (the notebook's run
folder: metrics.json, trajectories, table files) and `OUT/executed/05_eval_kitti_<seq>.ipynb`. At the end `OUT/summary.json` and `OUT/summary.md`
hold every row of every sequence (with the KITTI devkit t_rel / r_rel on long sequences). A
failing sequence is reported with its notebook and cell; the others still finish.

The parameters are checked before any sequence starts (names against the notebook's
parameters, values with :func:`epidiff.eval.params.check_eval_params`); a bad one ends the
command with one line ``error: ...`` and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import papermill as pm
import yaml

from epidiff.cli import ArgumentParser, reports_errors
from epidiff.errors import ConfigError
from epidiff.eval.params import check_eval_params
from epidiff.eval.results import APE, APE_R, ATE, R_REL, RRE, RTE, T_REL, fmt_value, read_metrics_json
from epidiff.params import resolve

ROOT = Path(__file__).resolve().parents[1]
NB = ROOT / "notebooks" / "05_eval_kitti.ipynb"


def _run_one(seq: str, params: dict, out: Path) -> tuple[str, str | None]:
    d = out / seq  # the notebook's run folder: it may hold only what the notebook writes there
    executed = out / "executed" / f"05_eval_kitti_{seq}.ipynb"
    executed.parent.mkdir(parents=True, exist_ok=True)
    p = dict(params, seq=seq, out_dir=str(d), table_out=str(d / f"table1_kitti_{seq}"))
    try:
        pm.execute_notebook(str(NB), str(executed), parameters=p, cwd=str(ROOT), progress_bar=False)
    except pm.PapermillExecutionError as exc:
        return seq, f"cell {exc.exec_count}: {exc.ename}: {exc.evalue}"
    return seq, None


PROG = "scripts/eval_kitti_sequences.py"


def _yaml(text: str, what: str):
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        reason = getattr(exc, "problem", None) or " ".join(str(exc).split())
        raise ConfigError(f"{what}: not valid YAML ({reason})") from None


def load_params(profile: str, overrides: list[list[str]]) -> dict:
    """What profile ``profile`` sets for notebook 05 (:func:`epidiff.params.resolve`) with the
    ``-p NAME VALUE`` overrides, checked.

    Raises:
        ConfigError: an unknown or malformed profile, a value that is not YAML, a name that
            is not a parameter of notebook 05, or a bad value (named).
    """
    base = resolve(profile, "05", ROOT)
    params = dict(base, **{k: _yaml(v, f"-p {k} {v}") for k, v in overrides})
    known = list(pm.inspect_notebook(str(NB)))
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise ConfigError(f"-p {unknown[0]}: not a parameter of {NB.relative_to(ROOT)}; known: {known}")
    check_eval_params(table="I", **{k: v for k, v in params.items() if k != "seq"})
    return params


def _seq_ids(seqs: list[str]) -> list[str]:
    out = []
    for s in seqs:
        if not s.isdigit():
            raise ConfigError(f"--seqs: expected sequence numbers like 00 05 09, got {s!r}")
        out.append(f"{int(s):02d}")
    return out


@reports_errors(PROG)
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seqs", nargs="+", required=True, help="sequence ids, e.g. 00 05 09")
    ap.add_argument("--workers", type=int, default=2, help="parallel processes")
    ap.add_argument("--profile", default="default", help="the profile whose notebook-05 parameters are the base")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "kitti_sequences")
    ap.add_argument(
        "-p",
        nargs=2,
        action="append",
        default=[],
        metavar=("NAME", "VALUE"),
        help="parameter override (value parsed as YAML), like papermill's -p",
    )
    args = ap.parse_args(argv)
    if args.workers < 1:
        raise ConfigError(f"--workers: expected an integer >= 1, got {args.workers}")
    params = load_params(args.profile, args.p)
    seqs = _seq_ids(args.seqs)
    out = args.out if args.out.is_absolute() else ROOT / args.out
    failures = {}
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futs = [pool.submit(_run_one, s, params, out) for s in seqs]
        for f in as_completed(futs):
            seq, err = f.result()
            print(f"[{'FAIL' if err else 'done'}] seq {seq}" + (f": {err}" if err else ""), flush=True)
            if err:
                failures[seq] = err
    summary = {s: read_metrics_json(out / s / "metrics.json")[0] for s in seqs if s not in failures}
    tables = {s: [r.to_json() for r in rows] for s, rows in summary.items()}
    (out / "summary.json").write_text(json.dumps({"tables": tables, "failures": failures}, indent=1))
    keys = (*(m.key for m in (RRE, RTE, ATE, APE, APE_R, T_REL, R_REL)), "failures")
    lines = ["| seq | method | " + " | ".join(keys) + " |", "|---|---|" + "---|" * len(keys)]
    for s, rows in summary.items():
        for r in rows:
            lines.append(f"| {s} | {r.method} | " + " | ".join(fmt_value(r[k]) for k in keys) + " |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'summary.md'}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
