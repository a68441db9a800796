"""Argument checks that every layer shares: integers, numbers, pixel pairs and intrinsics.

A bad argument is a bad parameter: the raising checks raise :class:`epidiff.errors.ConfigError`
(a ``ValueError``) with a message that names the caller and the argument. The predicates
(:func:`is_int`, :func:`is_number`) leave the message to the caller.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import ConfigError

__all__ = ["is_int", "is_number", "check_pixel_pairs", "check_intrinsics"]


def is_int(v: Any) -> bool:
    """True for a Python or numpy integer; False for a bool (``True`` is not the count 1)."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def is_number(v: Any) -> bool:
    """True for a Python or numpy integer or float; False for a bool."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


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
