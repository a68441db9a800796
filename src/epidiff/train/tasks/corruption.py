"""Per-access randomness of the matched-pair datasets: the item RNG, keypoint noise and outliers.

Training items draw fresh randomness at every access from torch's global RNG (covered by the
trainer's seeding and resumption); validation items are fixed by ``(seed, index)``
(:func:`item_rng`). :func:`add_noise` puts isotropic Gaussian noise on both keypoint sets,
:func:`corrupt` then replaces ``x1`` of a share of the rows by a uniformly random pixel.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["item_rng", "add_noise", "corrupt"]


def item_rng(train: bool, seed: int, idx: int) -> np.random.Generator:
    """RNG of one dataset access: fresh from torch's global RNG in training (covered by the
    trainer's seeding and resumption), fixed by ``(seed, idx)`` in validation."""
    s = (
        int(torch.randint(0, 2**62, ()).item())
        if train
        else int(np.random.SeedSequence([seed, idx]).generate_state(1, np.uint64)[0])
    )
    return np.random.default_rng(s)


def add_noise(
    x0: np.ndarray, x1: np.ndarray, sigma_px: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``(x0 + sigma_px n0, x1 + sigma_px n1)``, ``n0`` then ``n1`` standard normal of the points' shape."""
    return x0 + sigma_px * rng.standard_normal(x0.shape), x1 + sigma_px * rng.standard_normal(x1.shape)


def corrupt(
    x0: np.ndarray,
    x1: np.ndarray,
    image_hw: tuple[int, int],
    sigma_px: float,
    outlier_fraction: float,
    rng: np.random.Generator,
    border_px: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gaussian noise ``sigma_px`` (px) on both ``(N, 2)`` keypoint sets (:func:`add_noise`), then
    ``round(outlier_fraction N)`` random rows get a uniformly random ``x1`` in
    ``[0, W - border_px) x [0, H - border_px)``.

    Returns:
        ``(x0, x1, is_outlier (N,) bool)``.
    """
    n = len(x0)
    a, b = add_noise(x0, x1, sigma_px, rng)
    out = np.zeros(n, bool)
    k = int(round(outlier_fraction * n))
    if k:
        rows = rng.choice(n, k, replace=False)
        H, W = image_hw
        b[rows] = rng.uniform([0.0, 0.0], [W - border_px, H - border_px], size=(k, 2))
        out[rows] = True
    return a, b, out
