"""Refiners: parts that move matched keypoints before the estimator (the paper's Sec. III, "+ DDPM" rows).

Importing this package registers every refiner in :data:`epidiff.refiners.base.REFINERS`
(``name -> class``, built from a spec by :meth:`epidiff.registry.Registry.build`; the object's ``refine(img0, img1, corr, K)``
returns moved :class:`epidiff.matchers.Correspondences`), DDPM first, then Consensus.
"""

from .base import REFINERS, register_refiner
from .ddpm_refiner import DDPMRefiner
from .consensus_refiner import ConsensusRefiner  # noqa: E402,I001  (after DDPM: table order)

__all__ = ["REFINERS", "register_refiner", "ConsensusRefiner", "DDPMRefiner"]
