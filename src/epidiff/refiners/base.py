"""The refiner registry: ``name -> refiner class`` (:class:`epidiff.registry.Registry`).

A refiner moves matched keypoints before the estimator (the "+ DDPM" rows); its object's
``refine(img0, img1, corr, K)`` returns moved :class:`epidiff.matchers.Correspondences`. Table
rows name refiners by these keys, so a new refiner is one registered class (declaring
``trained`` / ``uses_device`` when it needs a checkpoint / a device).
"""

from __future__ import annotations

from ..registry import Registry

__all__ = ["REFINERS", "register_refiner"]

#: Refiner classes by row-name part, in registration order (the order of the tables' comparisons).
REFINERS: Registry = Registry("refiner")

#: Class decorator adding a refiner class to :data:`REFINERS` under ``name``.
register_refiner = REFINERS.register
