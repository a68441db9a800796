"""One way to register a part by name: matchers, refiners and estimators share it.

Each kind keeps its own table (``MATCHERS``, ``REFINERS``, ``ESTIMATORS``) in its own layer;
:func:`registrar` makes the decorator that fills one, refusing a name taken by another factory.
"""

from __future__ import annotations

from typing import Any, Callable, TypeVar

from .errors import ConfigError

__all__ = ["registrar"]

F = TypeVar("F", bound=Callable[..., Any])


def registrar(table: dict[str, Any], kind: str) -> Callable[[str], Callable[[F], F]]:
    """The decorator factory ``register(name)`` adding a factory to ``table`` under ``name``.

    Args:
        table: the registry dict of one kind of part.
        kind: its name in error messages (``"matcher"``, ``"refiner"``, ``"estimator"``).

    Raises (from the decorator):
        ConfigError: ``name`` is already registered to another factory.
    """

    def register(name: str) -> Callable[[F], F]:
        def deco(factory: F) -> F:
            old = table.get(name)
            if old is not None and old is not factory:
                raise ConfigError(f"{kind} name {name!r} is already registered to {old!r}")
            table[name] = factory
            return factory

        return deco

    register.__doc__ = f"Decorator adding a {kind} factory to the {kind} registry under ``name``."
    return register
