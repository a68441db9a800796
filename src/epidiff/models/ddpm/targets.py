"""Pseudo ground truth of Stage 2: the pixel offsets that move a match onto its epipolar geometry (paper Sec. III-E).

The diffused quantity is the 4-D correspondence offset of each match,
``k0 = [x0_gt - x0, x1_gt - x1] / patch_size`` (both images, pixels of the ORIGINAL resolution
divided by ``DDPMConfig.patch_size``), where ``(x0_gt, x1_gt)`` is the pseudo ground truth of
paper Sec. III-E. Which pseudo ground truth (``DDPMConfig.target``; the paper's two equations
move each point onto the line of the *other, unmoved* point, so applying both at once is not an
epipolar-consistent pair):

- ``"half"`` (default): half of each of the paper's two steps. Moving ``x1`` by the full step
  removes the algebraic residual ``r = x1^T F x0`` to first order, moving ``x0`` by its full
  step removes it too; half of each removes it exactly once, so the pair is consistent to first
  order (the bilinear remainder ``d0^T F d1`` is second order), symmetric in the two images.
- ``"x1"``: the paper's ``x1_gt`` (projection onto ``l1 = F x0``), ``x0`` unmoved; exactly
  consistent; the first two components of ``k0`` are zero.
- ``"sampson"``: the first-order (Sampson) correction, the least-norm 4-D displacement onto
  the epipolar variety (H&Z eq. 4.11 / 12.4), ``d = -r J^T / (J J^T)``,
  ``J = [(F^T x1)_1, (F^T x1)_2, (F x0)_1, (F x0)_2]``.
- ``"paper"``: both paper equations at once (the literal reading; not consistent, kept for
  comparison).
"""

from __future__ import annotations

import numpy as np

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import epipolar_line_projection

from .config import TARGETS

__all__ = ["check_points", "offset_targets"]


def check_points(name: str, x: np.ndarray) -> np.ndarray:
    """``x`` as a float64 ``(N, 2)`` array; ValueError naming ``name`` for any other shape."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2), got {x.shape}")
    return x


def offset_targets(x0: np.ndarray, x1: np.ndarray, Fm: np.ndarray, target: str = "half") -> np.ndarray:
    """Pixel offsets from the matches to their pseudo ground truth (paper Sec. III-E).

    Args:
        x0: ``(N, 2)`` pixels in image i.
        x1: ``(N, 2)`` pixels in image j.
        Fm: ``(3, 3)`` fundamental matrix with ``x1^T Fm x0 = 0``.
        target: one of ``TARGETS`` (module docstring).

    Returns:
        ``(N, 4)`` float64 ``[dx0, dy0, dx1, dy1]`` in pixels.
    """
    x0, x1 = check_points("x0", x0), check_points("x1", x1)
    if target not in TARGETS:
        raise ConfigError(f"target: expected one of {TARGETS}, got {target!r}")
    if target == "sampson":
        Fn = np.asarray(Fm, np.float64) / np.linalg.norm(Fm)
        h0 = np.concatenate([x0, np.ones((len(x0), 1))], 1)
        h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
        l1, l0 = h0 @ Fn.T, h1 @ Fn  # F x0, F^T x1
        r = (h1 * l1).sum(1)
        J = np.concatenate([l0[:, :2], l1[:, :2]], 1)
        return -r[:, None] * J / ((J**2).sum(1, keepdims=True) + 1e-15)
    x0_gt, x1_gt = epipolar_line_projection(x0, x1, Fm)
    d = np.concatenate([x0_gt - x0, x1_gt - x1], 1)
    if target == "half":
        return 0.5 * d
    if target == "x1":
        d[:, :2] = 0.0
    return d
