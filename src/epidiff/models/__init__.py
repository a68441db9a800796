"""Learned models of the three stages (SPEC 3): Stage 1 is the Sparse Epipolar Matcher."""

from .matcher import SparseEpiMatcher, SparseEpiMatcherConfig
from .matcher_loss import SparseEpiMatcherLoss, SparseEpiMatcherLossConfig
from .resnet import ResNet34, load_torchvision_weights

__all__ = [
    "ResNet34",
    "load_torchvision_weights",
    "SparseEpiMatcher",
    "SparseEpiMatcherConfig",
    "SparseEpiMatcherLoss",
    "SparseEpiMatcherLossConfig",
]
