"""One seed for every random number generator the suite touches."""

from __future__ import annotations

import random

import numpy as np


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python, NumPy, torch (CPU and CUDA) and OpenCV (whose RNG drives its RANSAC-type
    estimators; pymagsac has no seed and stays slightly non-deterministic).

    Returns:
        A fresh ``np.random.Generator`` seeded with ``seed`` for the caller's own draws.
    """
    import cv2
    import torch

    from .errors import ConfigError

    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: expected an integer >= 0, got {seed!r}")
    seed = int(seed)
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    cv2.setRNGSeed(seed)
    return np.random.default_rng(seed)
