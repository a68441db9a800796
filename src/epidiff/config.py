"""Strict construction of frozen configuration dataclasses."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, TypeVar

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
