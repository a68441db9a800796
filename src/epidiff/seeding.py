"""One seed for every random number generator the suite touches."""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator

import numpy as np


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python, NumPy, torch (CPU and CUDA) and OpenCV's global RNG (``cv2.setRNGSeed``).

    The evaluated rows draw from none of them: ``cv2.findEssentialMat`` (RANSAC and USAC
    MAGSAC++) samples with a fixed internal seed that ``cv2.setRNGSeed`` does not change (same
    input, same result), the DDPM refiner and DSAC use their own seeded ``torch.Generator``,
    and pymagsac has no seed: its MAGSAC is marked ``deterministic = False`` and the evaluation
    can draw it several times, ``EvalConfig.repeats``.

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


@contextlib.contextmanager
def preserved_rng() -> Iterator[None]:
    """Restore the global Python, NumPy and torch RNG states (CPU, and CUDA when initialised)
    on exit, whatever the block drew from them.

    The trainer builds its datasets inside this block: building them may construct a network
    (a matcher whose weights are initialised before its checkpoint is loaded) only when a match
    cache misses, and the training draws after it must not depend on that. OpenCV's RNG cannot
    be read back and is not covered.
    """
    import torch

    py, np_state, cpu = random.getstate(), np.random.get_state(), torch.get_rng_state()
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() and torch.cuda.is_initialized() else None
    try:
        yield
    finally:
        random.setstate(py)
        np.random.set_state(np_state)
        torch.set_rng_state(cpu)
        if cuda is not None:
            torch.cuda.set_rng_state_all(cuda)
