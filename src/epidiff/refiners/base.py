"""The refiner registry: ``name -> factory(checkpoint=..., device=...)``.

A refiner moves matched keypoints before the estimator (the "+ DDPM" rows); its object's
``refine(img0, img1, corr, K)`` returns moved :class:`epidiff.matchers.Correspondences`. Table
rows name refiners by these keys, so a new refiner is one registered factory.
"""

from __future__ import annotations

from typing import Any, Callable

from ..registry import registrar

__all__ = ["REFINERS", "register_refiner"]

#: Refiner factories by row-name part, in registration order (the order of the tables' comparisons).
REFINERS: dict[str, Callable[..., Any]] = {}

#: Decorator adding a refiner factory to :data:`REFINERS` under ``name``.
register_refiner = registrar(REFINERS, "refiner")
