"""Checks of the evaluation notebooks' parameters (05: Table I, 06: Table II), by name.

:func:`check_eval_params` runs in the first code cell of both notebooks, so a bad value stops
the run before any work with a :class:`~epidiff.errors.ConfigError` that names the parameter
(``stride: expected an integer >= 1, got 0``) instead of an error deep in the pipeline.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ConfigError
from .methods import REFERENCE_ROWS, TABLE_I_ROWS, TABLE_II_ROWS, parse_method

__all__ = ["EVAL_PARAMS", "SCALES", "TABLES", "check_eval_params", "check_methods", "parse_int"]

#: Translation scales of the evaluation (:class:`epidiff.eval.pipeline.EvalConfig`).
SCALES = ("stereo", "oracle")

#: Table name -> the paper's rows of it.
TABLES = {"I": TABLE_I_ROWS, "II": TABLE_II_ROWS}

#: Path parameters: text.
_PATH_PARAMS = ("out_dir", "kitti_root", "tartanair_root", "depth_cache", "table_out")

#: Parameters checked where they are used (``epidiff.devices.check_device``, ``epidiff.paths.seq_id``,
#: ``epidiff.data.tartanair.resolve_tartanair_trajectory``, ``epidiff.data.readers``).
_OTHER_PARAMS = ("device", "seq", "env", "difficulty", "traj", "layout", "readers")

#: Every parameter of notebooks 05 and 06 checked here (each notebook has a subset), besides the
#: checkpoint parameters the learned parts declare (:func:`epidiff.eval.parts.checkpoint_params`).
EVAL_PARAMS = (
    (
        "seed",
        "first_frame",
        "n_frames",
        "stride",
        "scale",
        "repeats",
        "methods",
        "sgbm_num_disparities",
        "sgbm_block_size",
    )
    + _PATH_PARAMS
    + _OTHER_PARAMS
)


def parse_int(value: Any, name: str, minimum: int | None = None, also: tuple[int, ...] = ()) -> int:
    """``value`` as an int, or ConfigError naming ``name``.

    Integers (Python or NumPy) and strings of digits (``"4"``, as papermill's ``-r`` passes
    them) are accepted; booleans, floats (``4.5``, but also ``4.0``) and other text are not.

    Args:
        value: the parameter value.
        name: the parameter's name, first word of the message.
        minimum: smallest accepted value (``None``: any).
        also: further accepted values below ``minimum`` (``n_frames = -1``).
    """
    want = "an integer" + (f" >= {minimum}" if minimum is not None else "")
    want += "".join(f" or {a}" for a in also)
    out: int | None = None
    if isinstance(value, (bool, np.bool_)):
        out = None
    elif isinstance(value, (numbers.Integral, np.integer)):
        out = int(value)
    elif isinstance(value, str) and value.strip().lstrip("+-").isdigit():
        out = int(value.strip())
    if out is None:
        raise ConfigError(f"{name}: expected {want}, got {value!r} ({type(value).__name__})")
    if minimum is not None and out < minimum and out not in also:
        raise ConfigError(f"{name}: expected {want}, got {out}")
    return out


def _known_parts() -> dict[str, list[str]]:
    from . import parts as parts_mod

    return {f"{kind}s": sorted(reg) for kind, reg in parts_mod.registries().items()}


def check_methods(methods: Any, table: str | None = None) -> str | list[str]:
    """``methods`` (``"all"``, ``"ROW; ROW"`` or a list of rows) with every row checked.

    A row must parse (``MATCHER [+ REFINER] + ESTIMATOR``) and name only parts this library has;
    the message of a bad row lists the known matchers, refiners, estimators and table rows.

    Returns:
        ``"all"`` or the list of row names (stripped).
    """
    if isinstance(methods, str):
        if methods.strip().lower() == "all":
            return "all"
        rows = [m.strip() for m in methods.split(";") if m.strip()]
    elif isinstance(methods, (list, tuple)) and all(isinstance(m, str) for m in methods):
        rows = [m.strip() for m in methods]
    else:
        raise ConfigError(f"methods: expected 'all' or row names separated by ';', got {methods!r}")
    if not rows:
        raise ConfigError("methods: empty; give 'all' or row names separated by ';'")
    dup = sorted({r for r in rows if rows.count(r) > 1})
    if dup:
        raise ConfigError(f"methods: rows given twice: {dup}")
    known = _known_parts()
    table_rows = list(TABLES[table]) if table is not None else sorted(set(TABLE_I_ROWS) | set(TABLE_II_ROWS))
    table_rows += [r for r in REFERENCE_ROWS if r not in table_rows]
    listing = (
        f"known matchers: {known['matchers']}; refiners: {known['refiners']}; "
        f"estimators: {known['estimators']}; table{' ' + table if table else ''} rows: {table_rows}"
    )
    for row in rows:
        try:
            spec = parse_method(row)
        except ConfigError:
            raise ConfigError(
                f"methods: cannot parse row {row!r} (expected 'MATCHER + ESTIMATOR' or "
                f"'MATCHER + REFINER + ESTIMATOR'); {listing}"
            ) from None
        bad = [
            f"{kind[:-1]} {part!r}"
            for kind, part in (("matchers", spec.matcher), ("refiners", spec.refiner), ("estimators", spec.estimator))
            if part is not None and part not in known[kind]
        ]
        if bad:
            raise ConfigError(f"methods: row {row!r} names an unknown {' and '.join(bad)}; {listing}")
    return rows


def check_eval_params(
    namespace: Mapping[str, Any] | None = None, /, *, table: str | None = None, frames: int | None = None, **params: Any
) -> dict[str, Any]:
    """Check the parameters of notebook 05 / 06 and return them normalised (``"4"`` -> ``4``).

    Args:
        namespace: a mapping holding the parameters among other names, e.g. a notebook's
            ``globals()``: the names of :data:`EVAL_PARAMS` found in it are checked.
        table: ``"I"`` (notebook 05) or ``"II"`` (notebook 06): the table whose rows
            ``methods`` may name (``None``: either).
        frames: frames of the loaded sequence, to check that ``first_frame``, ``n_frames``
            and ``stride`` leave at least one pair (``None``: only what the values alone tell).
        **params: further parameters by name (an unknown name is an error).

    Checks: ``seed``, ``first_frame`` integers >= 0; ``n_frames`` an integer >= 2 or -1 (to
    the end; ``None`` reads as -1); ``stride``, ``repeats`` integers >= 1; ``scale`` one of
    :data:`SCALES`; ``methods`` (:func:`check_methods`); SGBM settings positive integers;
    paths text (checkpoints and ``table_out`` may be None); ``n_frames`` > ``stride``, and with ``frames`` at
    least two frames (one pair) from ``first_frame`` on. ``device``, ``seq``, ``env``,
    ``difficulty`` and ``traj`` are accepted here and checked where they are used.

    Returns:
        The checked parameters by name (integers as ``int``, ``methods`` as given).

    Raises:
        ConfigError: the message starts with the parameter's name.
    """
    from .parts import checkpoint_params

    ckpt_params = tuple(checkpoint_params())
    names = EVAL_PARAMS + ckpt_params
    unknown = sorted(set(params) - set(names))
    if unknown:
        raise ConfigError(f"check_eval_params: unknown parameter(s) {unknown}; known: {sorted(names)}")
    if table is not None and table not in TABLES:
        raise ConfigError(f"table: expected one of {sorted(TABLES)}, got {table!r}")
    given = {k: namespace[k] for k in names if namespace is not None and k in namespace}
    given.update(params)
    out = dict(given)
    for name, minimum in (
        ("seed", 0),
        ("first_frame", 0),
        ("stride", 1),
        ("repeats", 1),
        ("sgbm_num_disparities", 1),
        ("sgbm_block_size", 1),
    ):
        if name in given:
            out[name] = parse_int(given[name], name, minimum)
    if "n_frames" in given:
        out["n_frames"] = -1 if given["n_frames"] is None else parse_int(given["n_frames"], "n_frames", 2, also=(-1,))
    if "scale" in given and given["scale"] not in SCALES:
        raise ConfigError(f"scale: expected one of {list(SCALES)}, got {given['scale']!r}")
    if "methods" in given:
        check_methods(given["methods"], table)
    for name in ckpt_params:
        if name in given and given[name] is not None and not isinstance(given[name], str):
            raise ConfigError(f"{name}: expected a checkpoint path (text), got {given[name]!r}")
    for name in _PATH_PARAMS:
        if name in given and not isinstance(given[name], str) and not (name == "table_out" and given[name] is None):
            raise ConfigError(f"{name}: expected a path (text), got {given[name]!r} ({type(given[name]).__name__})")
    stride, n, first = out.get("stride", 1), out.get("n_frames", -1), out.get("first_frame", 0)
    if n != -1 and n <= stride:
        raise ConfigError(
            f"n_frames: {n} frames with stride {stride} give no pair; expected n_frames >= "
            f"stride + 1 = {stride + 1}, or -1 for the whole sequence"
        )
    if frames is not None:
        frames = parse_int(frames, "frames", 0)
        if first >= frames:
            raise ConfigError(
                f"first_frame: {first} is past the last frame; the sequence has {frames} frames (0..{frames - 1})"
            )
        left = frames - first
        if n != -1 and n > left:
            raise ConfigError(
                f"n_frames: {n} frames asked from first_frame {first}, but the sequence has only "
                f"{left} there ({frames} frames in all); use n_frames -1 for all of them"
            )
        used = left if n == -1 else n
        if used <= stride:
            raise ConfigError(
                f"first_frame / n_frames / stride: {first} / {n} / {stride} leave {used} frame(s) of "
                f"the {frames} and no pair; a pair needs stride + 1 = {stride + 1} frames"
            )
    return out
