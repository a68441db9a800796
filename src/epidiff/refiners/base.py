"""The refiner registry: ``name -> factory(checkpoint=..., device=...)``.

A refiner moves matched keypoints before the estimator (the "+ DDPM" rows); its object's
``refine(img0, img1, corr, K)`` returns moved :class:`epidiff.matchers.Correspondences`. Table
rows name refiners by these keys, so a new refiner is one registered factory.
"""

from __future__ import annotations

from typing import Any, Callable, TypeVar

from ..errors import ConfigError

__all__ = ["REFINERS", "register_refiner"]

#: Refiner factories by row-name part, in registration order (the order of the tables' comparisons).
REFINERS: dict[str, Callable[..., Any]] = {}

F = TypeVar("F", bound=Callable[..., Any])


def register_refiner(name: str) -> Callable[[F], F]:
    """Decorator adding a refiner factory to :data:`REFINERS` under ``name``.

    Raises:
        ConfigError: ``name`` is already registered to another factory.
    """

    def deco(factory: F) -> F:
        old = REFINERS.get(name)
        if old is not None and old is not factory:
            raise ConfigError(f"refiner name {name!r} is already registered to {old!r}")
        REFINERS[name] = factory
        return factory

    return deco
