"""Evaluate several KITTI sequences in parallel processes (notebook 05 once per sequence).

    .venv/bin/python scripts/eval_kitti_sequences.py --seqs 00 05 09 --workers 2 \\
        --profile default -p kitti_root /data/kitti -p n_frames -1

Each sequence runs `notebooks/05_eval_kitti.ipynb` through papermill in its own process with
`params/<profile>/05.yaml` plus the `-p` overrides, writing to `OUT/<seq>/` (executed notebook,
metrics.json, trajectories, table files). At the end `OUT/summary.json` and `OUT/summary.md`
hold every row of every sequence (with the KITTI devkit t_rel / r_rel on long sequences). A
failing sequence is reported with its notebook and cell; the others still finish.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import papermill as pm
import yaml

ROOT = Path(__file__).resolve().parents[1]
NB = ROOT / "notebooks" / "05_eval_kitti.ipynb"


def _run_one(seq: str, params: dict, out: Path) -> tuple[str, str | None]:
    d = out / seq
    d.mkdir(parents=True, exist_ok=True)
    p = dict(params, seq=seq, out_dir=str(d), table_out=str(d / f"table1_kitti_{seq}"))
    try:
        pm.execute_notebook(str(NB), str(d / "05_eval_kitti.ipynb"), parameters=p, cwd=str(ROOT), progress_bar=False)
    except pm.PapermillExecutionError as exc:
        return seq, f"cell {exc.exec_count}: {exc.ename}: {exc.evalue}"
    return seq, None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seqs", nargs="+", required=True, help="sequence ids, e.g. 00 05 09")
    ap.add_argument("--workers", type=int, default=2, help="parallel processes")
    ap.add_argument("--profile", default="default", help="params/<profile>/05.yaml as the base")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "kitti_sequences")
    ap.add_argument("-p", nargs=2, action="append", default=[], metavar=("NAME", "VALUE"),
                    help="parameter override (value parsed as YAML), like papermill's -p")
    args = ap.parse_args(argv)
    base = yaml.safe_load((ROOT / "params" / args.profile / "05.yaml").read_text()) or {}
    params = dict(base, **{k: yaml.safe_load(v) for k, v in args.p})
    seqs = [f"{int(s):02d}" for s in args.seqs]
    out = args.out if args.out.is_absolute() else ROOT / args.out
    failures = {}
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futs = [pool.submit(_run_one, s, params, out) for s in seqs]
        for f in as_completed(futs):
            seq, err = f.result()
            print(f"[{'FAIL' if err else 'done'}] seq {seq}" + (f": {err}" if err else ""), flush=True)
            if err:
                failures[seq] = err
    summary = {s: json.loads((out / s / "metrics.json").read_text())["table"] for s in seqs if s not in failures}
    (out / "summary.json").write_text(json.dumps({"tables": summary, "failures": failures}, indent=1))
    keys = ("RRE_deg", "RTE_m", "ATE_m", "APE_m", "APE_R_deg", "t_rel_pct", "r_rel_deg_per_100m", "failures")
    lines = ["| seq | method | " + " | ".join(keys) + " |", "|---|---|" + "---|" * len(keys)]
    for s, rows in summary.items():
        for r in rows:
            lines.append(f"| {s} | {r['method']} | " + " | ".join(
                "-" if r[k] is None else (f"{r[k]:.4f}" if isinstance(r[k], float) else str(r[k])) for k in keys) + " |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'summary.md'}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
