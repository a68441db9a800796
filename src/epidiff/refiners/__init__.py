"""Refiners: parts that move matched keypoints before the estimator (the paper's Sec. III, "+ DDPM" rows).

Importing this package registers every refiner in :data:`epidiff.refiners.base.REFINERS`
(``name -> factory(checkpoint=..., device=...)``; the object's ``refine(img0, img1, corr, K)``
returns moved :class:`epidiff.matchers.Correspondences`), DDPM first, then Consensus.
"""

from .base import REFINERS, register_refiner
from .ddpm_refiner import DDPMRefiner, make_ddpm_refiner
from .consensus_refiner import ConsensusRefiner, make_consensus_refiner  # noqa: E402,I001  (after DDPM: table order)

__all__ = [
    "REFINERS",
    "register_refiner",
    "ConsensusRefiner",
    "DDPMRefiner",
    "make_consensus_refiner",
    "make_ddpm_refiner",
]
