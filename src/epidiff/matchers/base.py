"""Correspondences, the matcher interface and the matcher registry (the paper's Sec. III).

A matcher turns two images of ORIGINAL resolution into point correspondences in ORIGINAL pixels
(docs/CONVENTIONS.md: Sampson distances are measured there). Every row of the paper's tables names its
matcher by the registry key ("SIFT", later "Sparse Epi Matcher", "XFeat"), and the evaluation
builds it with :func:`make_matcher`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import ConfigError
from ..registry import Registry

__all__ = ["Correspondences", "Matcher", "MATCHERS", "register_matcher", "make_matcher", "check_image"]


@dataclass(frozen=True)
class Correspondences:
    """N point correspondences between image i (``x0``) and image j (``x1``).

    Attributes:
        x0: ``(N, 2)`` float64 pixel coordinates (x right, y down) in image i, ORIGINAL resolution.
        x1: ``(N, 2)`` float64 pixel coordinates of the matches in image j, ORIGINAL resolution.
        scores: ``(N,)`` float64 match confidence, higher is better (the matcher documents its
            meaning, e.g. ``1 - ratio`` for SIFT).
        desc0: optional ``(N, D)`` descriptors of the ``x0`` keypoints.
        desc1: optional ``(N, D)`` descriptors of the ``x1`` keypoints.

    Raises:
        ConfigError: a shape, a length or a value (non-finite coordinates) is not as described.
    """

    x0: np.ndarray
    x1: np.ndarray
    scores: np.ndarray
    desc0: np.ndarray | None = None
    desc1: np.ndarray | None = None

    def __post_init__(self) -> None:
        x0 = np.ascontiguousarray(self.x0, dtype=np.float64)
        x1 = np.ascontiguousarray(self.x1, dtype=np.float64)
        if x0.ndim != 2 or x0.shape[1] != 2:
            raise ConfigError(f"Correspondences.x0: expected shape (N, 2), got {x0.shape}")
        if x1.shape != x0.shape:
            raise ConfigError(f"Correspondences.x1: expected shape {x0.shape} like x0, got {x1.shape}")
        if not (np.isfinite(x0).all() and np.isfinite(x1).all()):
            raise ConfigError("Correspondences: x0 and x1 must be finite pixel coordinates")
        scores = np.ascontiguousarray(self.scores, dtype=np.float64).reshape(-1)
        if scores.shape != (len(x0),):
            raise ConfigError(f"Correspondences.scores: expected shape ({len(x0)},), got {np.shape(self.scores)}")
        object.__setattr__(self, "x0", x0)
        object.__setattr__(self, "x1", x1)
        object.__setattr__(self, "scores", scores)
        for name in ("desc0", "desc1"):
            d = getattr(self, name)
            if d is None:
                continue
            d = np.asarray(d)
            if d.ndim != 2 or d.shape[0] != len(x0):
                raise ConfigError(f"Correspondences.{name}: expected shape ({len(x0)}, D), got {d.shape}")
            object.__setattr__(self, name, d)
        if (self.desc0 is None) != (self.desc1 is None):
            raise ConfigError("Correspondences: give both desc0 and desc1 or neither")

    def __len__(self) -> int:
        return int(self.x0.shape[0])

    def subset(self, mask: np.ndarray) -> "Correspondences":
        """The correspondences selected by ``mask``.

        Args:
            mask: ``(N,)`` bool mask, or an integer index array into ``[0, N)``.

        Returns:
            A new :class:`Correspondences` holding the selected rows in the given order.
        """
        m = np.asarray(mask)
        if m.dtype == bool:
            if m.shape != (len(self),):
                raise ConfigError(f"subset: bool mask must have shape ({len(self)},), got {m.shape}")
        elif np.issubdtype(m.dtype, np.integer):
            if m.ndim != 1:
                raise ConfigError(f"subset: index array must be 1-D, got shape {m.shape}")
            if m.size and (m.min() < -len(self) or m.max() >= len(self)):
                raise ConfigError(f"subset: index out of range for {len(self)} correspondences")
        else:
            raise ConfigError(f"subset: expected a bool mask or integer indices, got {m.dtype}")
        return Correspondences(
            x0=self.x0[m],
            x1=self.x1[m],
            scores=self.scores[m],
            desc0=None if self.desc0 is None else self.desc0[m],
            desc1=None if self.desc1 is None else self.desc1[m],
        )

    @classmethod
    def empty(cls, desc_dim: int | None = None) -> "Correspondences":
        """No correspondences (``N = 0``), optionally with ``(0, desc_dim)`` descriptors."""
        z = np.zeros((0, 2))
        d = None if desc_dim is None else np.zeros((0, desc_dim), np.float32)
        return cls(x0=z, x1=z.copy(), scores=np.zeros(0), desc0=d, desc1=d)


@runtime_checkable
class Matcher(Protocol):
    """Interface of every matcher (the paper's Sec. III): two images in, correspondences out."""

    name: str

    def match(self, img0: np.ndarray, img1: np.ndarray) -> Correspondences:
        """Match image i (``img0``) to image j (``img1``).

        Args:
            img0: ``(H, W)`` uint8 grey or ``(H, W, 3)`` uint8 RGB, ORIGINAL resolution.
            img1: the same for image j (its size may differ).

        Returns:
            Correspondences with ``x0`` in ``img0`` and ``x1`` in ``img1``, ORIGINAL pixels.
        """
        ...


def check_image(img: np.ndarray, name: str = "img") -> np.ndarray:
    """Check a matcher input image and return it as an ``(H, W)`` or ``(H, W, 3)`` uint8 array.

    Raises:
        ConfigError: not uint8, or not of shape ``(H, W)`` / ``(H, W, 1)`` / ``(H, W, 3)``.
    """
    a = np.asarray(img)
    if a.dtype != np.uint8:
        raise ConfigError(f"{name}: expected a uint8 image, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ConfigError(f"{name}: expected shape (H, W) grey or (H, W, 3) RGB, got {a.shape}")
    if a.shape[0] < 2 or a.shape[1] < 2:
        raise ConfigError(f"{name}: image of shape {a.shape} is too small")
    return a


#: Registry of matcher classes by row-name part ("SIFT", ...): :class:`epidiff.registry.Registry`
#: (a class with a ``config_cls``, declaring ``trained`` / ``uses_device`` when it needs a
#: checkpoint / a device).
MATCHERS: Registry = Registry("matcher")

#: Class decorator adding a matcher to :data:`MATCHERS` under ``name``
#: (ConfigError when ``name`` is registered to another class).
register_matcher = MATCHERS.register


def make_matcher(name: str, device: str = "cpu", **cfg: Any) -> Matcher:
    """Build the matcher registered as ``name`` from the spec ``cfg`` (:meth:`Registry.build`).

    Args:
        name: registry key, e.g. ``"SIFT"``.
        device: where it runs, for a matcher that declares ``uses_device`` (else unused).
        **cfg: its options (``checkpoint`` for one that declares ``trained``), checked strictly by
            :func:`epidiff.config.from_dict` (an unknown key raises :class:`ConfigError`).

    Raises:
        ConfigError: unknown ``name`` (the message lists the known names) or a bad parameter.
    """
    return MATCHERS.build({"name": name, **cfg}, device)
