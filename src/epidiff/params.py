"""Parameter profiles: ``params/<profile>/NN.yaml``, each profile stating what differs from the one it extends.

A profile is a folder under ``params/``: one YAML file per notebook it sets (``05.yaml`` for
``05_eval_kitti``) and, optionally, ``profile.yaml`` with ``extends: <parent>``. The parameters of
notebook ``NN`` under a profile (:func:`resolve`) are those of its parent, resolved the same way,
with the profile's own file merged in: a mapping key by key at any depth, any other value (a
list too) replaced whole. The chain ends at a profile that extends nothing; below it are the
notebook's parameters cell, the one place of every default (``defaults=True``). So ``paper-mini``
is ``paper`` with its sizes, roots and device, and ``ci`` is ``default`` with its sizes.

``python -m epidiff.params show PROFILE NN`` prints what notebook ``NN`` gets under ``PROFILE``;
``python -m epidiff.params chain PROFILE`` the profiles it extends; ``python -m epidiff.params
check [PROFILE]`` the keys of a profile's files that restate what they would be without them.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import yaml

from .cli import ArgumentParser, reports_errors
from .config import declared_parameters, merge_mappings
from .errors import ConfigError
from .paths import repo_root

__all__ = [
    "PROFILE_FILE",
    "chain",
    "load_file",
    "merge",
    "notebook_path",
    "profile_dir",
    "profiles",
    "resolve",
    "restated",
]

#: The file of a profile folder that names the profile it extends.
PROFILE_FILE = "profile.yaml"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def _root(root: Path | None) -> Path:
    return repo_root() if root is None else Path(root)


def profiles(root: Path | None = None) -> list[str]:
    """The profile names: the folders directly under ``root/params``."""
    pdir = _root(root) / "params"
    return sorted(p.name for p in pdir.iterdir() if p.is_dir()) if pdir.is_dir() else []


def profile_dir(name: str, root: Path | None = None) -> Path:
    """``root/params/<name>``, for a plain profile name only.

    Raises:
        ConfigError: ``name`` is a path (a separator, ``..``, absolute) or names no folder
            under ``params/``; the message lists the known profiles.
    """
    root = _root(root)
    known = profiles(root)
    if not isinstance(name, str) or not _NAME.fullmatch(name) or ".." in name:
        raise ConfigError(f"--profile {name!r}: expected the name of a folder under params/ (one of {known})")
    if name not in known:
        raise ConfigError(f"--profile {name!r}: no folder params/{name}; known profiles: {known}")
    return root / "params" / name


def _at(mark: Any) -> str:
    return f"line {mark.line + 1}, column {mark.column + 1}"


def _yaml_message(shown: Path, exc: yaml.YAMLError) -> str:
    """One line naming the file, the line and what is wrong."""
    problem = " ".join(str(getattr(exc, "problem", None) or exc).split())
    mark, context = getattr(exc, "problem_mark", None), getattr(exc, "context_mark", None)
    where = f", {_at(mark)}" if mark is not None else ""
    if isinstance(exc, yaml.constructor.ConstructorError):
        return (
            f"{shown}{where}: {problem}; a profile holds plain values only (text, numbers, true/false, "
            "null, lists and mappings): remove the tag"
        )
    started = f"{exc.context} at {_at(context)}: " if getattr(exc, "context", None) and context is not None else ""
    return f"{shown}{where}: not valid YAML ({started}{problem})"


def load_file(path: Path, root: Path | None = None) -> dict[str, Any]:
    """The mapping of one profile file (``{}`` when the file is absent).

    Raises:
        ConfigError: naming the file (and, for a YAML error, the line and column): not
            plain YAML (``!!python/...`` tags are refused), or not a mapping of names.
    """
    root = _root(root)
    shown = path.relative_to(root) if path.is_relative_to(root) else path
    if not path.is_file():
        return {}
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ConfigError(_yaml_message(shown, exc)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{shown}: cannot be read ({exc})") from None
    data = {} if data is None else data
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise ConfigError(f"{shown}: expected a mapping of parameter names to values, got {type(data).__name__}")
    return data


def chain(name: str, root: Path | None = None) -> list[str]:
    """``[name, its parent, ..., the profile that extends nothing]``.

    Raises:
        ConfigError: a profile names an unknown parent, a ``profile.yaml`` holds another key,
            or the chain comes back to a profile already in it.
    """
    root = _root(root)
    out = [name]
    while True:
        pdir = profile_dir(out[-1], root)
        meta = load_file(pdir / PROFILE_FILE, root)
        extra = set(meta) - {"extends", "description"}
        if extra:
            raise ConfigError(
                f"params/{out[-1]}/{PROFILE_FILE}: unknown key(s) {sorted(extra)}; expected extends, description"
            )
        parent = meta.get("extends")
        if parent is None:
            return out
        if parent in out:
            raise ConfigError(
                f"params/{out[-1]}/{PROFILE_FILE}: extends {parent!r}, a cycle: {' -> '.join([*out, parent])}"
            )
        try:
            profile_dir(parent, root)
        except ConfigError as exc:
            raise ConfigError(f"params/{out[-1]}/{PROFILE_FILE}: extends {parent!r}: {exc}") from None
        out.append(parent)


#: ``base`` with ``over`` merged in (:func:`epidiff.config.merge_mappings`): how a profile's file
#: merges over its parent's.
merge = merge_mappings


def notebook_path(nb: str, root: Path | None = None) -> Path:
    """The notebook ``NN_*.ipynb`` of ``notebooks/`` for ``nb`` = ``"05"`` (or its full stem)."""
    root = _root(root)
    found = sorted((root / "notebooks").glob(f"{nb[:2]}_*.ipynb"))
    if len(found) != 1 or (len(nb) > 2 and found[0].stem != nb):
        known = sorted(p.stem for p in (root / "notebooks").glob("[0-9][0-9]_*.ipynb"))
        raise ConfigError(f"notebook {nb!r}: expected a number or name of {known}")
    return found[0]


def resolve(name: str, nb: str, root: Path | None = None, defaults: bool = False) -> dict[str, Any]:
    """The parameters notebook ``nb`` (``"05"``) gets under profile ``name`` (module docstring).

    Args:
        name: the profile; nb: the notebook number (or stem); root: the repository root.
        defaults: start from the notebook's parameters cell (every parameter), not from nothing
            (what the profiles set; the notebook merges it into its cell itself).
    """
    root = _root(root)
    out: dict[str, Any] = {}
    if defaults:
        out = dict(declared_parameters(notebook_path(nb, root)))
    for prof in reversed(chain(name, root)):
        out = merge(out, load_file(root / "params" / prof / f"{nb[:2]}.yaml", root))
    return out


def _leaves(values: dict[str, Any], prefix: tuple[str, ...] = ()):
    for key, value in values.items():
        if isinstance(value, dict) and value:
            yield from _leaves(value, (*prefix, key))
        else:
            yield (*prefix, key), value


_ABSENT = object()


def _at_path(values: Any, path: tuple[str, ...]) -> Any:
    for key in path:
        if not isinstance(values, dict) or key not in values:
            return _ABSENT
        values = values[key]
    return values


def restated(name: str, nb: str, root: Path | None = None) -> list[str]:
    """The keys of ``params/<name>/NN.yaml`` that set the value they would have without it.

    The base is the parent profile's resolved parameters (cell included) or, for a profile that
    extends nothing, the notebook's parameters cell: a profile states only what differs from it.
    A mapping is compared key by key, any other value (a list too) whole.

    Returns:
        The dotted key paths (``"train.lr"``), in file order; empty when the file is absent.
    """
    root = _root(root)
    own = load_file(root / "params" / name / f"{nb[:2]}.yaml", root)
    parents = chain(name, root)[1:]
    base = resolve(parents[0], nb, root, defaults=True) if parents else declared_parameters(notebook_path(nb, root))
    return [".".join(path) for path, value in _leaves(own) if _at_path(base, path) == value]


@reports_errors("python -m epidiff.params")
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m epidiff.params", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    show = sub.add_parser("show", help="the parameters of a notebook under a profile, as YAML")
    show.add_argument("profile")
    show.add_argument("notebook", help="its number, e.g. 05")
    show.add_argument("--own", action="store_true", help="only what the profile chain sets (no cell defaults)")
    ch = sub.add_parser("chain", help="the profiles a profile extends")
    ch.add_argument("profile")
    chk = sub.add_parser("check", help="the keys of a profile's files that restate their base's value (exit 1)")
    chk.add_argument("profile", nargs="?", help="one profile (default: every profile)")
    args = ap.parse_args(argv)
    if args.cmd == "chain":
        print(" -> ".join(chain(args.profile)))
        return 0
    if args.cmd == "check":
        found = [
            f"params/{name}/{f.name}: {key}"
            for name in ([args.profile] if args.profile else profiles())
            for f in sorted(profile_dir(name).glob("[0-9][0-9].yaml"))
            for key in restated(name, f.stem)
        ]
        print("\n".join(found) if found else "every profile states only what differs from its base")
        return 1 if found else 0
    values = resolve(args.profile, args.notebook, defaults=not args.own)
    sys.stdout.write(yaml.safe_dump(values, sort_keys=False, default_flow_style=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
