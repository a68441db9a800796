"""Matchers: two images in, correspondences in ORIGINAL pixels out (SPEC 3).

Importing this package registers the built-in matchers in :data:`MATCHERS`; stages that add a
matcher ("Sparse Epi Matcher", "XFeat") register it with :func:`register_matcher` in their
module and import that module here.
"""

from .base import MATCHERS, Correspondences, Matcher, check_image, make_matcher, register_matcher
from .sift import SiftConfig, SiftFeatures, SiftMatcher

__all__ = [
    "MATCHERS",
    "Correspondences",
    "Matcher",
    "check_image",
    "make_matcher",
    "register_matcher",
    "SiftConfig",
    "SiftFeatures",
    "SiftMatcher",
]
