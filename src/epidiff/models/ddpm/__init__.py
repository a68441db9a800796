"""Stage 2: DDPM realignment of matched keypoints onto their epipolar geometry (the paper's Sec. III).

The diffused quantity is the 4-D offset of each match to its pseudo ground truth, divided by
``DDPMConfig.patch_size``. The modules, in the order they build on each other:

- :mod:`.config`: :class:`DDPMConfig` and the names of its choice fields.
- :mod:`.targets`: the pseudo ground truth (:func:`offset_targets`, paper Sec. III-E).
- :mod:`.consensus`: the robust epipolar geometry of the matches themselves (OpenCV) and the
  step towards it (:func:`consensus_fundamental`, :func:`consensus_offsets`); the "Consensus"
  refiner applies that step alone.
- :mod:`.conditioning`: the per-correspondence condition of the denoiser (:func:`pair_condition`:
  normalised keypoints, :func:`consensus_features`, :func:`patch_descriptors`).
- :mod:`.network`: the set-transformer denoiser (:class:`KeypointDenoiser`).
- :mod:`.diffusion`: :class:`KeypointDiffusion`, the denoiser with the schedule, the losses and
  the DDPM / DDIM samplers.
"""

from .conditioning import GEO_OFFSETS, POSITIONS, consensus_features, pair_condition, patch_descriptors
from .config import CONSENSUS_MODELS, PRIORS, SCHEDULES, TARGETS, DDPMConfig
from .consensus import consensus_fundamental, consensus_offsets
from .diffusion import KeypointDiffusion, beta_schedule
from .network import KeypointDenoiser
from .targets import offset_targets

__all__ = [
    "DDPMConfig",
    "KeypointDiffusion",
    "beta_schedule",
    "offset_targets",
    "consensus_offsets",
    "consensus_fundamental",
    "consensus_features",
    "patch_descriptors",
    "pair_condition",
    "TARGETS",
    "PRIORS",
    "CONSENSUS_MODELS",
    "KeypointDenoiser",
    "SCHEDULES",
    "POSITIONS",
    "GEO_OFFSETS",
]
