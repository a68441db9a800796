"""Describing each frame once: the one rule for how a matcher describes a single frame.

A matcher that offers ``match_features(f0, f1)`` and a way to describe one frame (``detect`` or
``extract``; several at once: ``extract_batch``) lets a caller describe every frame once and
match each pair from the stored features; any other matcher is called as ``match(img0, img1)``.
Training (``epidiff.train.tasks.pair_matching``), evaluation (``epidiff.eval.pipeline``) and the
benchmarks use :func:`frame_describer` for that choice and keep the features as they need them.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

__all__ = ["frame_describer"]


def frame_describer(matcher: Any, batched: bool = True) -> Callable[[list[np.ndarray]], list[Any]] | None:
    """``describe(images) -> [features]`` for ``matcher.match_features``, or None when the matcher
    only matches image pairs.

    Args:
        matcher: any matcher.
        batched: use the matcher's ``extract_batch`` (the images of a call in one batch) when it
            offers one; ``False``, or without it: ``detect`` (else ``extract``) image by image.
    """
    if not hasattr(matcher, "match_features"):
        return None
    if batched and hasattr(matcher, "extract_batch"):
        return matcher.extract_batch
    one = getattr(matcher, "detect", None) or getattr(matcher, "extract", None)
    return None if one is None else (lambda images: [one(im) for im in images])
