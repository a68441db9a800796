"""Run the numbered notebooks in order with one parameter profile (``make reproduce``).

Each notebook runs through papermill with what the profile sets for it: ``params/<profile>/NN.yaml``
merged over the files of the profiles it extends (:mod:`epidiff.params`; the notebook merges that
into its parameters cell); the executed copy is saved under ``outputs/<profile>/executed/``. Before
anything runs, every file of the profile chain is read (a YAML error names the file and line) and
checked against its notebook's parameters cell: a name the notebook does not declare stops the run
naming it and the file.

A step is skipped when what determines it is unchanged since its last successful run; its stamp
(``<notebook>.done``, JSON) holds the hash of each of these parts:

- the notebook file and its parameters;
- the installed ``epidiff`` package (every file under it but ``__pycache__``);
- every existing file or folder a parameter names (the profile's value, else the parameters
  cell's), at any depth of nested mappings and lists, relative to the repository root or absolute: a file by the hash of its bytes, a folder by the
  name, size and mtime of every file below it. Parameters whose name contains ``cache`` are
  left out (content-keyed caches that several steps write), and so are paths that are the
  repository root or one of its parents.

The hashes of the named paths are taken again after the step has run, so what a step writes
into a folder it names (its ``out_dir``, the rendered data of notebook 01) does not rerun it.
A step's stamp, and those of every later step, are removed before it runs, so a step that was
killed or failed reruns next time, and so does every step after it (they consume its outputs).
A failing notebook stops the run with the notebook and the cell named.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import papermill as pm

import epidiff
from epidiff.cli import ArgumentParser, reports_errors
from epidiff.config import check_parameters, declared_parameters
from epidiff.errors import ConfigError
from epidiff.io import atomic_write
from epidiff.params import chain, load_file, merge, profiles
from epidiff.params import profile_dir as _profile_dir

PROG = "scripts/reproduce.py"
ROOT = Path(__file__).resolve().parents[1]
#: The installed library whose source is part of every stamp.
PACKAGE_DIR = Path(epidiff.__file__).resolve().parent
_CHUNK = 1 << 20


# ----------------------------------------------------------------------------- profiles
def known_profiles(root: Path) -> list[str]:
    """The profile names: the folders directly under ``root/params``."""
    return profiles(root)


def profile_dir(name: str, root: Path) -> Path:
    """``root/params/<name>`` (:func:`epidiff.params.profile_dir`), every profile it extends checked."""
    pdir = _profile_dir(name, root)
    chain(name, root)
    return pdir


def load_params(path: Path, root: Path) -> dict[str, Any]:
    """The mapping of one profile file (:func:`epidiff.params.load_file`)."""
    return load_file(path, root)


# ----------------------------------------------------------------------------- stamps
def _sha_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def source_digest(package_dir: Path) -> str:
    """Hash of the names and bytes of every file under ``package_dir`` (``__pycache__`` left out)."""
    h = hashlib.sha256()
    for p in sorted(package_dir.rglob("*")):
        if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc":
            h.update(p.relative_to(package_dir).as_posix().encode() + b"\0")
            h.update(_sha_file(p).encode())
    return h.hexdigest()


def folder_digest(folder: Path, exclude: tuple[Path, ...] = ()) -> str:
    """Hash of the relative name, size and mtime (ns) of every file below ``folder``.

    Symbolic links to folders are recorded by their target and not followed; folders under
    ``exclude`` are left out.
    """
    h = hashlib.sha256()
    skip = {os.path.realpath(e) for e in exclude}
    for top, dirs, files in os.walk(folder):
        dirs.sort()
        for d in list(dirs):
            full = os.path.join(top, d)
            if os.path.realpath(full) in skip or d == "__pycache__":
                dirs.remove(d)
            elif os.path.islink(full):
                h.update(f"{os.path.relpath(full, folder)}\0link\0{os.readlink(full)}\n".encode())
        for f in sorted(files):
            full = os.path.join(top, f)
            try:
                st = os.stat(full)
                rec = f"{st.st_size}\0{st.st_mtime_ns}"
            except OSError:
                rec = "unreadable"
            h.update(f"{os.path.relpath(full, folder)}\0{rec}\n".encode())
    return h.hexdigest()


def path_parameters(params: Any, prefix: str = "") -> Iterator[tuple[str, str]]:
    """``(dotted parameter name, text)`` of every text value in ``params``, nested mappings and lists included.

    Values under a key whose name contains ``cache`` are left out.
    """
    if isinstance(params, dict):
        for k, v in params.items():
            if "cache" not in str(k).lower():
                yield from path_parameters(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(params, (list, tuple)):
        for i, v in enumerate(params):
            yield from path_parameters(v, f"{prefix}[{i}]")
    elif isinstance(params, str) and params.strip():
        yield prefix, params


def _named_path(text: str, root: Path) -> Path | None:
    """The existing file or folder ``text`` names (relative to ``root``), or None.

    None too for ``root`` itself, one of its parents and a filesystem root: a folder that holds
    the repository is never a step's input.
    """
    try:
        p = Path(text).expanduser()
        p = p if p.is_absolute() else root / p
        if not p.exists():
            return None
        real, real_root = p.resolve(), root.resolve()
    except (OSError, ValueError, RuntimeError):
        return None
    if real == real_root or real in real_root.parents or real.parent == real:
        return None
    return p


def path_digests(params: dict, root: Path, exclude: tuple[Path, ...] = ()) -> dict[str, str]:
    """``{"file <name>" | "folder <name>": hash}`` of every existing path a parameter names (see the module docstring)."""
    out = {}
    for name, text in path_parameters(params):
        p = _named_path(text, root)
        if p is None:
            continue
        if p.is_dir():
            out[f"folder {name}"] = folder_digest(p, exclude)
        else:
            try:
                out[f"file {name}"] = _sha_file(p)
            except OSError as exc:
                out[f"file {name}"] = f"unreadable ({exc.strerror})"
    return out


# files a notebook reads that no parameter names (the report quotes the departures table)
NOTEBOOK_INPUTS = {"07_figures": ("docs/DEVIATIONS.md",)}


def step_parts(
    nb: Path, params: dict, root: Path, package_dir: Path, exclude: tuple[Path, ...] = (), defaults: dict | None = None
) -> dict[str, str]:
    """The hash of each part that determines a step (see the module docstring), by part name.

    Args:
        nb: the notebook; params: the profile's parameters; root: the repository root;
        package_dir: the installed epidiff package; exclude: folders left out of every listing.
        defaults: the notebook's parameter cell (:func:`epidiff.config.declared_parameters`):
            the paths it names where the profile gives no value are inputs too.
    """
    return {
        "notebook": _sha_file(nb),
        "parameters": hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest(),
        "epidiff source": source_digest(package_dir),
        **path_digests({**(defaults or {}), **params}, root, exclude),
        **{f"file {rel}": _sha_file(root / rel) for rel in NOTEBOOK_INPUTS.get(nb.stem, ())},
    }


def notebook_defaults(nb: Path) -> dict[str, Any]:
    """The notebook's declared parameters, ``{}`` when it has no readable parameters cell."""
    try:
        return declared_parameters(nb)
    except ConfigError:
        return {}


def step_digest(parts: dict[str, str]) -> str:
    """One hash of :func:`step_parts`' result."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def read_stamp(stamp: Path) -> dict[str, Any]:
    """A stamp's ``{"digest": ..., "parts": {...}}``; ``{}`` when absent or not a stamp of this format."""
    try:
        data = json.loads(stamp.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) and isinstance(data.get("parts"), dict) else {}


def changed(old: dict[str, Any], parts: dict[str, str]) -> list[str]:
    """The part names whose hash differs from the stamp ``old`` (all of them when there is none)."""
    before = old.get("parts", {})
    return sorted(k for k in set(before) | set(parts) if before.get(k) != parts.get(k))


# ----------------------------------------------------------------------------- main
@reports_errors(PROG)
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="default", help=f"a folder under params/: {', '.join(known_profiles(ROOT))}")
    ap.add_argument("--only", nargs="*", help="notebook numbers to run, e.g. 01 05")
    ap.add_argument("--force", action="store_true", help="rerun steps even if unchanged")
    args = ap.parse_args(argv)

    extended = chain(args.profile, ROOT)  # a bad name or parent stops here, before any step
    all_notebooks = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
    notebooks = all_notebooks
    if args.only:
        notebooks = [nb for nb in notebooks if nb.name[:2] in set(args.only)]
    profile = {}
    for nb in notebooks:  # every file of the profile and of those it extends checked before any step runs
        # what the profile chain sets, as epidiff.params.resolve merges it (the notebook merges
        # that into its parameters cell): each file over its parent's
        profile[nb] = {}
        for prof in reversed(extended):
            pfile = ROOT / "params" / prof / f"{nb.name[:2]}.yaml"
            own = load_params(pfile, ROOT)
            if own:
                check_parameters(own, nb, str(pfile.relative_to(ROOT)))
            profile[nb] = merge(profile[nb], own)
    out = ROOT / "outputs" / args.profile / "executed"
    return run_steps(notebooks, profile, out, args.force, f"params/{args.profile}", all_notebooks)


def run_steps(
    notebooks: list[Path],
    profile: dict[Path, dict],
    out: Path,
    force: bool = False,
    label: str = "params",
    all_notebooks: list[Path] | None = None,
) -> int:
    """Run ``notebooks`` in order with ``profile[nb]`` as parameters, each skipped when its stamp
    in ``out`` says nothing that determines it changed (the module docstring); 0 when all ran or
    were skipped, 1 at the first failing notebook (named with its cell).

    Args:
        notebooks: the steps to run; profile: each step's parameters; out: where the executed
            notebooks and the stamps go; force: run every step; label: how the parameters are
            named in the log (``params/<profile>``); all_notebooks: every step of the pipeline
            (the stamps of the steps after a rerun step are removed), default ``notebooks``.
    """
    all_notebooks = list(all_notebooks or notebooks)
    out.mkdir(parents=True, exist_ok=True)
    upstream_changed = False
    total = time.perf_counter()
    for nb in notebooks:
        params = profile[nb]
        stamp = out / f"{nb.stem}.done"
        defaults = notebook_defaults(nb)
        parts = step_parts(nb, params, ROOT, PACKAGE_DIR, exclude=(out,), defaults=defaults)
        old = read_stamp(stamp)
        if not force and not upstream_changed and old.get("digest") == step_digest(parts):
            print(f"[skip] {nb.name}: unchanged since its last run ({stamp})")
            continue
        if force:
            why = "--force"
        elif upstream_changed:
            why = "an earlier step ran"
        else:
            why = ("changed: " + ", ".join(changed(old, parts))) if old else "no stamp of a finished run"
        upstream_changed = True  # later steps consume this one's outputs
        for later in all_notebooks[all_notebooks.index(nb) :]:  # a killed run must not leave stamps behind
            (out / f"{later.stem}.done").unlink(missing_ok=True)
        t0 = time.perf_counter()
        if not label.startswith("params/"):  # parameters made by a script (the ablation's, a seed's)
            given = f"the parameters of {label}"
        elif params:
            given = f"{label}/{nb.name[:2]}.yaml"
        else:
            given = f"its own defaults ({label} sets nothing for it)"
        print(f"[run ] {nb.name} with {given} ({why})", flush=True)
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
        # what the step wrote into the paths it names is what the next run compares with
        parts = step_parts(nb, params, ROOT, PACKAGE_DIR, exclude=(out,), defaults=defaults)
        with atomic_write(stamp) as fh:
            fh.write(json.dumps({"digest": step_digest(parts), "parts": parts}, indent=1, sort_keys=True))
        print(f"[done] {nb.name} in {time.perf_counter() - t0:.1f} s", flush=True)
    print(f"all steps finished in {time.perf_counter() - total:.1f} s; executed notebooks in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
