"""Refiners: parts that move matched keypoints before the estimator (SPEC 3, "+ DDPM" rows).

Importing this package registers every refiner in :data:`epidiff.eval.parts.REFINERS`
(``name -> factory(checkpoint=..., device=...)``; the object's ``refine(img0, img1, corr, K)``
returns moved :class:`epidiff.matchers.Correspondences`).
"""

from .consensus_refiner import ConsensusRefiner, make_consensus_refiner
from .ddpm_refiner import DDPMRefiner, make_ddpm_refiner

__all__ = ["ConsensusRefiner", "DDPMRefiner", "make_consensus_refiner", "make_ddpm_refiner"]
