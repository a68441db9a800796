"""Matchers: two images in, correspondences in ORIGINAL pixels out (the paper's Sec. III).

Importing this package registers the built-in matchers in :data:`MATCHERS`; stages that add a
matcher ("Sparse Epi Matcher", "XFeat") register it with :func:`register_matcher` in their
module and import that module here.
"""

from .base import MATCHERS, Correspondences, Matcher, check_image, make_matcher, register_matcher
from .sift import SiftConfig, SiftFeatures, SiftMatcher
from . import epi  # noqa: E402,F401  registers "Sparse Epi Matcher" (its model imports are lazy)
from . import xfeat  # noqa: E402,F401  registers "XFeat" (the wheel is imported when the matcher is built)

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
