"""Argument checks that every layer shares: integers, numbers, configuration fields, pixel pairs and intrinsics.

A bad argument is a bad parameter: the raising checks raise :class:`epidiff.errors.ConfigError`
(a ``ValueError``) with a message that names the caller and the argument. The predicates
(:func:`is_int`, :func:`is_number`) leave the message to the caller. The ``require_*`` checks
test named fields of a configuration dataclass in order and stop at the first bad one; the
message is ``"<prefix><field>: expected ..., got ..."``, so ``prefix`` carries the class name
and its separator (``"DDPMConfig."``, ``"graph task "``).
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from .errors import ConfigError

__all__ = [
    "is_int",
    "is_number",
    "check_int",
    "check_pos_num",
    "require_ints",
    "require_pos_nums",
    "require_floats",
    "require_at_least",
    "check_pixel_pairs",
    "check_intrinsics",
]


def is_int(v: Any) -> bool:
    """True for a Python or numpy integer; False for a bool (``True`` is not the count 1)."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def is_number(v: Any) -> bool:
    """True for a Python or numpy integer or float; False for a bool."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def check_int(name: str, v: Any, minimum: int = 1) -> None:
    """ConfigError naming ``name`` unless ``v`` is a Python ``int >= minimum``.

    Stricter than :func:`is_int`: a bool and a numpy integer are refused.
    """
    if not isinstance(v, int) or isinstance(v, bool) or v < minimum:
        raise ConfigError(f"{name}: expected an integer >= {minimum}, got {v!r}")


def check_pos_num(name: str, v: Any, zero_ok: bool = False) -> None:
    """ConfigError naming ``name`` unless ``v`` is a finite Python number > 0 (>= 0 with ``zero_ok``; not a bool)."""
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (v >= 0 if zero_ok else v > 0)
    if not ok:
        raise ConfigError(f"{name}: expected a number {'>=' if zero_ok else '>'} 0, got {v!r}")


def require_ints(obj: Any, names: Iterable[str], prefix: str, minimum: int = 1) -> None:
    """:func:`check_int` on each field ``names`` of ``obj`` (message ``"<prefix><field>: expected an integer >= ..."``)."""
    for f in names:
        check_int(f"{prefix}{f}", getattr(obj, f), minimum)


def require_pos_nums(obj: Any, names: Iterable[str], prefix: str, zero_ok: bool = False) -> None:
    """:func:`check_pos_num` on each field ``names`` of ``obj``."""
    for f in names:
        check_pos_num(f"{prefix}{f}", getattr(obj, f), zero_ok)


def require_floats(
    obj: Any, names: Iterable[str], prefix: str, low: float = 0, strict: bool = True, expected: str | None = None
) -> None:
    """ConfigError unless ``float(v) > low`` (``>= low`` when not ``strict``) for each field ``names`` of ``obj``.

    The value goes through ``float()`` (so NaN fails, and a value ``float()`` cannot read raises
    its ``TypeError`` / ``ValueError``). ``expected`` is the message's wording, by default
    ``"a number > <low>"`` (``>=`` when not ``strict``).
    """
    what = expected if expected is not None else f"a number {'>' if strict else '>='} {low}"
    for f in names:
        v = getattr(obj, f)
        x = float(v)
        if not (x > low if strict else x >= low):
            raise ConfigError(f"{prefix}{f}: expected {what}, got {v!r}")


def require_at_least(obj: Any, names: Iterable[str], prefix: str, low: int = 1) -> None:
    """ConfigError ``"<prefix><field>: expected >= <low>, got <v>"`` for the first field ``names`` of ``obj`` below ``low``.

    Compares only (no type check): a value that cannot be compared with ``low`` raises its ``TypeError``.
    """
    for f in names:
        v = getattr(obj, f)
        if v < low:
            raise ConfigError(f"{prefix}{f}: expected >= {low}, got {v}")


def check_pixel_pairs(x0: Any, x1: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Contiguous float64 copies of matched pixels ``x0, x1 (N, 2)``.

    Raises:
        ConfigError: ``x0`` is not ``(N, 2)`` or ``x1`` not of its shape (``name`` prefixes the message).
    """
    a = np.ascontiguousarray(x0, dtype=np.float64)
    b = np.ascontiguousarray(x1, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ConfigError(f"{name}: x0 must have shape (N, 2), got {a.shape}")
    if b.shape != a.shape:
        raise ConfigError(f"{name}: x1 must have the shape of x0 {a.shape}, got {b.shape}")
    return a, b


def check_intrinsics(K: Any, name: str) -> np.ndarray:
    """A contiguous float64 copy of the intrinsics ``K (3, 3)`` (finite, positive focal lengths).

    Raises:
        ConfigError: another shape, a non-finite entry or ``fx, fy <= 0`` (``name`` prefixes the message).
    """
    Km = np.ascontiguousarray(K, dtype=np.float64)
    if Km.shape != (3, 3) or not np.isfinite(Km).all() or Km[0, 0] <= 0 or Km[1, 1] <= 0:
        raise ConfigError(f"{name}: K must be a finite (3, 3) intrinsics matrix, got {K!r}")
    return Km
