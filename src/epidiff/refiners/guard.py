"""The refiner guard: a pair keeps its raw matches where the refined ones are less consistent with them.

A refiner moves the matches towards one epipolar geometry. Where that geometry is wrong (a
consensus fit gone astray, a denoiser following its prior on motion it never saw), the refined
matches agree with each other and with the wrong geometry, so their own consistency says
nothing; what does is how well the geometry the refined matches imply explains the matches the
refiner started from. :func:`refined_or_raw` estimates both geometries the same way, with the
MAGSAC++ row's estimator (OpenCV USAC_MAGSAC on the pixels with ``K``, 1 px; not the consensus
step's own estimate, which the refined matches agree with by construction), and compares their
MSAC costs on the raw matches (Sampson distances truncated at ``threshold_px^2``, summed): the
refined matches are kept while the refined geometry's cost is at most ``max_ratio`` times the raw
geometry's. No ground truth enters.

:class:`GuardedRefiner` wraps any refiner with it and counts the pairs it kept raw; the
evaluation builds it from ``PartsConfig.refiner_guard`` (notebooks 05 and 06 ``refiner_guard``;
``None``: no guard, the paper).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from epidiff.errors import ConfigError
from epidiff.estimators import make_estimator
from epidiff.geometry.epipolar import fundamental_from_essential, sampson_distance
from epidiff.matchers.base import Correspondences
from epidiff.models.ddpm.config import DDPMConfig

__all__ = ["GuardedRefiner", "check_guard", "msac_cost", "refined_or_raw"]

#: The truncation of the MSAC cost (px): the consensus step's inlier threshold.
THRESHOLD_PX = DDPMConfig.geo_threshold_px


def check_guard(max_ratio: Any, name: str = "refiner_guard") -> float | None:
    """``max_ratio`` as a float >= 1, or None (no guard); ConfigError naming ``name`` otherwise."""
    if max_ratio is None:
        return None
    if isinstance(max_ratio, bool) or not isinstance(max_ratio, (int, float)) or not max_ratio >= 1.0:
        raise ConfigError(f"{name}: expected null (no guard) or a number >= 1, got {max_ratio!r}")
    return float(max_ratio)


def msac_cost(F: np.ndarray, x0: np.ndarray, x1: np.ndarray, threshold_px: float = THRESHOLD_PX) -> float:
    """Sum over the matches of their Sampson distance under ``F``, each at most ``threshold_px^2``."""
    return float(np.minimum(sampson_distance(x0, x1, F), threshold_px**2).sum())


def _geometry(corr: Correspondences, K: np.ndarray) -> np.ndarray | None:
    """F of the MAGSAC++ row's estimate of ``corr``, or None where it finds none."""
    res = make_estimator("MAGSAC++").estimate(corr.x0, corr.x1, K)
    return fundamental_from_essential(res.E, K, K) if res.ok and res.E is not None else None


def refined_or_raw(
    raw: Correspondences, refined: Correspondences, K: np.ndarray, max_ratio: float, threshold_px: float = THRESHOLD_PX
) -> tuple[Correspondences, bool]:
    """``(refined, False)`` where the refined matches' geometry explains ``raw`` at most
    ``max_ratio`` times worse than the raw matches' own (MSAC cost on ``raw``), else ``(raw, True)``.

    No estimate from the raw matches (too few, degenerate): the refined ones are kept (there is
    nothing to compare with); none from the refined ones while the raw give one: raw.
    """
    F_raw = _geometry(raw, K)
    if F_raw is None:
        return refined, False
    F_ref = _geometry(refined, K)
    if F_ref is None:
        return raw, True
    base = msac_cost(F_raw, raw.x0, raw.x1, threshold_px)
    if msac_cost(F_ref, raw.x0, raw.x1, threshold_px) <= max_ratio * base:
        return refined, False
    return raw, True


class GuardedRefiner:
    """``refiner`` with :func:`refined_or_raw` after each pair.

    Attributes:
        name: the wrapped refiner's; pairs / kept_raw: pairs refined so far, and of them those
            that kept their raw matches.
    """

    def __init__(self, refiner: Any, max_ratio: float, threshold_px: float = THRESHOLD_PX) -> None:
        self.refiner, self.name = refiner, refiner.name
        self.max_ratio = check_guard(max_ratio)
        if self.max_ratio is None:
            raise ConfigError("GuardedRefiner: max_ratio must be a number >= 1")
        self.threshold_px = float(threshold_px)
        self.pairs = self.kept_raw = 0

    def refine(self, img0: np.ndarray, img1: np.ndarray, corr: Correspondences, K: np.ndarray) -> Correspondences:
        refined = self.refiner.refine(img0, img1, corr, K)
        out, kept_raw = refined_or_raw(corr, refined, np.asarray(K, np.float64), self.max_ratio, self.threshold_px)
        self.pairs += 1
        self.kept_raw += int(kept_raw)
        return out

    def report(self) -> dict[str, float | int]:
        """``{"max_ratio", "pairs", "kept_raw"}`` for metrics.json."""
        return {"max_ratio": self.max_ratio, "pairs": self.pairs, "kept_raw": self.kept_raw}
