"""Learned models of the three stages (the paper's Sec. III): Stage 1 is the Sparse Epipolar Matcher.

:mod:`epidiff.models.registry` names every trained network and rebuilds one from its
checkpoint (:func:`load_model`) without the training code.
"""

from .matcher import SparseEpiMatcher, SparseEpiMatcherConfig
from .matcher_loss import SparseEpiMatcherLoss, SparseEpiMatcherLossConfig
from .registry import MODELS, LoadedModel, ModelSpec, describe_model, known_models, load_model, rebuild_model
from .resnet import ResNet34, load_torchvision_weights

__all__ = [
    "ResNet34",
    "load_torchvision_weights",
    "SparseEpiMatcher",
    "SparseEpiMatcherConfig",
    "SparseEpiMatcherLoss",
    "SparseEpiMatcherLossConfig",
    "MODELS",
    "ModelSpec",
    "LoadedModel",
    "known_models",
    "describe_model",
    "load_model",
    "rebuild_model",
]
