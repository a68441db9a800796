"""Strict configuration: frozen dataclasses built from mappings, and the notebooks' declared parameters.

:func:`from_dict` builds a configuration dataclass and refuses an unknown key. A notebook's
parameters are the names its one cell tagged ``parameters`` assigns: :func:`check_parameters`
refuses any other name (papermill only warns), in a profile file (``scripts/reproduce.py``) or,
through :func:`check_notebook_parameters`, in a running notebook, which also merges a partial
mapping of :data:`WHOLE_MAPPINGS` (``train`` / ``task``, ``part_options``), or one key of them
given by name, into the cell's (:func:`merge_parameters`).
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import difflib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from .errors import ConfigError

C = TypeVar("C")


def from_dict(cls: type[C], values: Mapping[str, Any] | None = None, **overrides: Any) -> C:
    """Build the frozen dataclass ``cls`` from ``values``, rejecting unknown keys.

    Args:
        cls: a dataclass type.
        values: mapping of field name to value (``None`` means all defaults).
        **overrides: further field values, applied after ``values``.

    Raises:
        ConfigError: a key is not a field of ``cls``; the message lists the allowed keys.
    """
    merged = dict(values or {})
    merged.update(overrides)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(merged) - names)
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown parameter(s) {unknown}; expected a subset of {sorted(names)}")
    return cls(**merged)


def to_dict(cfg: Any) -> dict[str, Any]:
    """The fields of a configuration dataclass as a plain dict (for checkpoints and JSON)."""
    return dataclasses.asdict(cfg)


def config_or_default(cfg: Any, cls: type[C], owner: str) -> C:
    """``cfg`` if it is a ``cls`` instance, ``cls()`` if it is None, else ConfigError naming ``owner``.

    The one constructor check of every configurable part (matchers, estimators, models).
    """
    if cfg is None:
        return cls()
    if not isinstance(cfg, cls):
        raise ConfigError(f"{owner}: expected a {cls.__name__}, got {type(cfg).__name__}")
    return cfg


# ----------------------------------------------------------------------------- notebook parameters
#: Parameters that are mappings (``train`` / ``task`` of notebooks 02-04, ``part_options`` of 05 /
#: 06): papermill assigns them whole, the notebook merges what it was given into the parameter
#: cell's mapping key by key (:func:`merge_parameters`).
WHOLE_MAPPINGS = ("train", "task", "part_options")

#: Names IPython puts in a kernel's namespace that hold plain data.
_KERNEL_NAMES = frozenset({"In", "Out", "exit", "quit", "get_ipython", "open", "display"})
#: Values papermill can inject: what its Python translator writes.
_PLAIN = (str, int, float, bool, type(None), list, dict)
_NOT_LITERAL = object()


def notebook_file(notebook: str | os.PathLike[str]) -> Path:
    """The ``.ipynb`` of ``notebook``: an existing file path, or a name under the repository's ``notebooks/``.

    Args:
        notebook: ``"05_eval_kitti"``, ``"05_eval_kitti.ipynb"`` or a path to a notebook file.

    Raises:
        ConfigError: no such notebook (the message lists the repository's notebooks).
    """
    from .paths import repo_root

    p = Path(notebook)
    if p.suffix == ".ipynb" and p.is_file():
        return p
    folder = repo_root() / "notebooks"
    cand = folder / (p.name if p.suffix == ".ipynb" else f"{p.name}.ipynb")
    if cand.is_file():
        return cand
    known = sorted(q.stem for q in folder.glob("*.ipynb"))
    raise ConfigError(f"notebook {str(notebook)!r}: not found in {folder}; known: {known}")


def _parameters_source(path: Path) -> tuple[str, list[str]]:
    """``(source of the cell tagged parameters, sources of every code cell)`` of the notebook at ``path``."""
    try:
        nb = json.loads(path.read_text(encoding="utf-8"))
        cells = [c for c in nb["cells"] if c.get("cell_type") == "code"]
        sources = ["".join(c.get("source", "")) for c in cells]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ConfigError(f"{path}: cannot be read as a notebook ({type(exc).__name__}: {exc})") from None
    tagged = [s for c, s in zip(cells, sources) if "parameters" in (c.get("metadata", {}).get("tags") or [])]
    if len(tagged) != 1:
        raise ConfigError(f"{path}: expected one code cell tagged 'parameters', found {len(tagged)}")
    return tagged[0], sources


def _assigned_names(source: str) -> list[str]:
    """Names bound by the top-level assignments of ``source`` (empty when it does not parse)."""
    try:
        tree = ast.parse(source)
    except SyntaxError:
        return []
    names = []
    for node in tree.body:
        targets = (
            node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        )
        names += [t.id for t in targets if isinstance(t, ast.Name)]
    return names


def _bound_names(source: str) -> set[str]:
    """Every name ``source`` binds anywhere (assignments, imports, loops, ``with``, functions)."""
    try:
        tree = ast.parse(source)
    except SyntaxError:
        return set()
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            out.add(node.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            out.update((a.asname or a.name).split(".")[0] for a in node.names)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(node.name)
    return out


def declared_parameters(notebook: str | os.PathLike[str]) -> dict[str, Any]:
    """The parameters a notebook declares: name -> value of its cell tagged ``parameters``.

    Args:
        notebook: as :func:`notebook_file`.

    Returns:
        Every name the cell assigns, in order, with its literal value (``ast.literal_eval``;
        a value that is not a literal is kept as an opaque marker).

    Raises:
        ConfigError: naming the file: no such notebook, not a notebook, or not exactly one
            cell tagged ``parameters``.
    """
    path = notebook_file(notebook)
    source, _ = _parameters_source(path)
    try:
        tree = ast.parse(source)
    except SyntaxError as exc:
        raise ConfigError(f"{path}: the parameters cell does not parse (line {exc.lineno}: {exc.msg})") from None
    out: dict[str, Any] = {}
    for node in tree.body:
        if isinstance(node, (ast.Assign, ast.AnnAssign)) and node.value is not None:
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            try:
                value = ast.literal_eval(node.value)
            except ValueError:
                value = _NOT_LITERAL
            out.update({t.id: value for t in targets if isinstance(t, ast.Name)})
    return out


def _nested_paths(declared: Mapping[str, Any]) -> dict[str, list[str]]:
    """Every key inside the mappings of :data:`WHOLE_MAPPINGS` (at any depth): name -> its dotted paths."""
    out: dict[str, list[str]] = {}

    def walk(node: Mapping[str, Any], prefix: str) -> None:
        for k, v in node.items():
            out.setdefault(str(k), []).append(f"{prefix}.{k}")
            if isinstance(v, Mapping):
                walk(v, f"{prefix}.{k}")

    for key in WHOLE_MAPPINGS:
        if isinstance(declared.get(key), Mapping):
            walk(declared[key], key)
    return out


def merge_mappings(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` merged in: mappings key by key at any depth, other values (a list
    too) replaced whole; neither argument is changed."""
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        both = isinstance(v, Mapping) and isinstance(out.get(k), Mapping)
        out[k] = merge_mappings(out[k], v) if both else copy.deepcopy(v)
    return out


def check_parameters(given: Mapping[str, Any], notebook: str | os.PathLike[str], source: str) -> None:
    """Refuse a parameter ``notebook`` does not declare.

    A name that is not a parameter but a key inside the ``train`` / ``task`` mapping of the
    parameters cell (``-p ddim_steps 5``, ``task.model.ddim_steps`` of notebook 03) is accepted
    when it is there once; :func:`merge_parameters` puts it in place.

    Args:
        given: the parameters passed (a profile file's mapping, or what papermill injected).
        notebook: as :func:`notebook_file`.
        source: where ``given`` came from, first words of the message (``"params/ci/05.yaml"``).

    Raises:
        ConfigError: ``"<source>: unknown parameter 'strid' (did you mean 'stride'?); the
            parameters of 05_eval_kitti: [...]"``, or ``"<source>: 'lr' is a key of several
            mappings (...): pass the mapping"``.
    """
    declared = declared_parameters(notebook)
    name = notebook_file(notebook).stem
    nested = _nested_paths(declared)
    unknown = [k for k in given if k not in declared and k not in nested]
    if unknown:
        hints = []
        for k in unknown:
            close = difflib.get_close_matches(str(k), list(declared), n=1)
            hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        raise ConfigError(
            f"{source}: unknown parameter{'s' if len(unknown) > 1 else ''} {', '.join(hints)}; "
            f"the parameters of {name}: {list(declared)}"
        )
    for k in given:
        if k not in declared and len(nested[k]) > 1:
            raise ConfigError(
                f"{source}: {k!r} is a key of several mappings of {name} ({', '.join(nested[k])}): pass the "
                f"mapping, e.g. -y '{nested[k][0].split('.')[0]}: {{...}}'"
            )


def merge_parameters(given: Mapping[str, Any], notebook: str | os.PathLike[str]) -> dict[str, Any]:
    """The parameters a run gets: the parameters cell with ``given`` merged in.

    A ``train`` / ``task`` mapping is merged key by key (at any depth) into the cell's, so a
    partial mapping (``-f partial.yaml``, a profile that extends another) keeps every other key's
    value; a key of those mappings given by its own name (``ddim_steps``) is put at its place;
    anything else replaces the cell's value. Call :func:`check_parameters` first.
    """
    declared = declared_parameters(notebook)
    nested = _nested_paths(declared)
    out = dict(declared)
    for k, v in given.items():
        if k in declared:
            whole = k in WHOLE_MAPPINGS and isinstance(v, Mapping) and isinstance(declared[k], Mapping)
            out[k] = merge_mappings(out[k], v) if whole else v
    for k, v in given.items():  # then a key by name, over its mapping's value
        if k not in declared and k in nested:
            head, *path = nested[k][0].split(".")
            update: Any = v
            for part in reversed(path):
                update = {part: update}
            out[head] = merge_mappings(out[head], update)
    return out


def _injected_names(history: Sequence[Any], parameters_cell: str) -> list[str]:
    """Names assigned by the cells papermill injected (``# Parameters`` cells other than the notebook's own)."""
    own = parameters_cell.strip()
    out: list[str] = []
    for src in history:
        if isinstance(src, str) and src.lstrip().startswith("# Parameters") and src.strip() != own:
            out += [n for n in _assigned_names(src) if n not in out]
    return out


def check_notebook_parameters(namespace: dict[str, Any], notebook: str | os.PathLike[str]) -> None:
    """Refuse, in a running notebook, a parameter its ``parameters`` cell does not declare, and
    merge a partial ``train`` / ``task`` mapping (or a key of them given by name) into the cell's.

    papermill only warns about an unknown name (``-p strid 2``) and injects it anyway, in a cell
    after the parameters cell. Called first thing in the notebook with ``globals()``, this finds
    the injected names in the kernel's input history (``In``: the executed ``# Parameters`` cells
    other than the notebook's own); outside IPython, every plain-data global (text, number,
    boolean, None, list, dict) that the notebook neither declares nor binds anywhere counts as
    injected. Names papermill adds itself (``PAPERMILL_INPUT_PATH`` ...) and private or IPython
    names are not parameters. Then :func:`check_parameters` runs on what was injected plus the
    declared names, and ``namespace``'s ``train`` / ``task`` become :func:`merge_parameters`'
    (papermill replaced the cell's mapping by the one given: the keys it lacks come back with
    the cell's values).

    Args:
        namespace: the notebook's ``globals()``.
        notebook: the notebook's name (``"05_eval_kitti"``) or path (see :func:`notebook_file`).

    Raises:
        ConfigError: as :func:`check_parameters`, with source ``"notebook <name>"``.
    """
    path = notebook_file(notebook)
    declared = declared_parameters(path)
    cell, sources = _parameters_source(path)
    history = namespace.get("In")
    if isinstance(history, list):
        injected = _injected_names(history, cell)
    else:
        bound = set().union(*(_bound_names(s) for s in sources))
        injected = [
            k
            for k, v in namespace.items()
            if isinstance(v, _PLAIN) and not k.startswith("_") and k not in _KERNEL_NAMES and k not in bound
        ]
    given = {k: namespace[k] for k in injected if k in namespace and not k.startswith("PAPERMILL_")}
    given.update({k: namespace[k] for k in declared if k in namespace})
    check_parameters(given, path, f"notebook {path.stem}")
    merged = merge_parameters(given, path)
    for key in WHOLE_MAPPINGS:  # partial mappings and nested keys merged into the cell's mappings
        if key in merged and key in namespace:
            namespace[key] = merged[key]
