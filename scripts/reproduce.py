"""Run the numbered notebooks in order with one parameter profile (``make reproduce``).

Each notebook runs through papermill with ``params/<profile>/NN.yaml``; the executed copy is saved
under ``outputs/<profile>/executed/``. A step whose notebook and parameters are unchanged since
its last successful run is skipped (a stamp file holds their hash). A step's stamp, and those of
every later step, are removed before it runs, so a step that was killed or failed reruns next time,
and so does every step after it (they consume its outputs). A failing notebook stops the run with
the notebook and the cell named.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import papermill as pm
import yaml

from epidiff.io.atomic import atomic_write

ROOT = Path(__file__).resolve().parents[1]


def _step_hash(nb: Path, params: dict) -> str:
    h = hashlib.sha256(nb.read_bytes())
    h.update(json.dumps(params, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _load_params(path: Path) -> dict:
    if not path.is_file():
        return {}
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise SystemExit(f"error: {path}: expected a mapping of parameter names to values")
    return data


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--profile", default="default", help="ci | default | paper")
    ap.add_argument("--only", nargs="*", help="notebook numbers to run, e.g. 01 05")
    ap.add_argument("--force", action="store_true", help="rerun steps even if unchanged")
    args = ap.parse_args(argv)

    pdir = ROOT / "params" / args.profile
    if not pdir.is_dir():
        raise SystemExit(f"error: profile folder {pdir} does not exist (ci, default, paper)")
    all_notebooks = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
    notebooks = all_notebooks
    if args.only:
        notebooks = [nb for nb in notebooks if nb.name[:2] in set(args.only)]
    out = ROOT / "outputs" / args.profile / "executed"
    out.mkdir(parents=True, exist_ok=True)
    upstream_changed = False
    total = time.perf_counter()
    for nb in notebooks:
        params = _load_params(pdir / f"{nb.name[:2]}.yaml")
        stamp = out / f"{nb.stem}.done"
        digest = _step_hash(nb, params)
        if not args.force and not upstream_changed and stamp.is_file() and stamp.read_text() == digest:
            print(f"[skip] {nb.name}: unchanged since its last run ({stamp})")
            continue
        upstream_changed = True  # later steps consume this one's outputs
        for later in all_notebooks[all_notebooks.index(nb) :]:  # a killed run must not leave stamps behind
            (out / f"{later.stem}.done").unlink(missing_ok=True)
        t0 = time.perf_counter()
        print(f"[run ] {nb.name} with params/{args.profile}/{nb.name[:2]}.yaml", flush=True)
        try:
            pm.execute_notebook(
                str(nb), str(out / nb.name), parameters=params, cwd=str(ROOT), progress_bar=False, log_output=False
            )
        except pm.PapermillExecutionError as exc:
            print(
                f"[FAIL] {nb.name}, cell {exc.exec_count} (executed copy: {out / nb.name}):\n"
                f"       {exc.ename}: {exc.evalue}",
                file=sys.stderr,
            )
            return 1
        with atomic_write(stamp) as fh:
            fh.write(digest)
        print(f"[done] {nb.name} in {time.perf_counter() - t0:.1f} s", flush=True)
    print(f"all steps finished in {time.perf_counter() - total:.1f} s; executed notebooks in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
