"""Synthetic two-view scenes with exact correspondences and ground truth, for the tasks' ``data="synthetic"`` and the tests.

One generator, :func:`two_view`: a pinhole camera ``K`` (``f`` px, principal point at the image
centre), a random motion of camera j (``R = exp(w)``, ``w ~ N(0, rot_sigma^2)``,
``t = (0, 0, -1) + N(0, t_sigma^2)``, ``X_j = R X_i + t``, docs/CONVENTIONS.md: about 1 m
forward), and points of a scene (:class:`BoxScene`: uniform in a box ahead of camera i;
:class:`DepthMapScene`: pixels of image i lifted with a smooth random depth map) drawn in
rounds until ``n_points`` of them lie inside both images (``border_px`` from the far edges)
and more than 1 m in front of camera j. :func:`two_view_set` draws a named set of them from
one seeded stream; each task turns a :class:`TwoView` into its own record (descriptors,
graphs, padding).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from epidiff.geometry.epipolar import essential_from_Rt, fundamental_from_essential
from epidiff.geometry.se3 import so3_exp
from epidiff.geometry.stereo import lift_keypoints

__all__ = [
    "TwoView",
    "BoxScene",
    "DepthMapScene",
    "pinhole_K",
    "random_motion",
    "two_view",
    "two_view_set",
    "synthetic_two_view",
]


@dataclass
class TwoView:
    """One synthetic pair: ``x0, x1 (n, 2)`` float64 px of images i and j, ``P (n, 3)`` the points
    in camera i (m), ``K (3, 3)`` of both images, ``R (3, 3)``, ``t (3,)`` (``X_j = R X_i + t``),
    ``image_hw`` (H, W), ``depth`` (H, W) float32 of image i (:class:`DepthMapScene` only)
    and ``name``."""

    x0: np.ndarray
    x1: np.ndarray
    P: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image_hw: tuple[int, int]
    depth: np.ndarray | None = None
    name: str = "synthetic"

    @property
    def E(self) -> np.ndarray:
        """``(3, 3)`` ground-truth essential matrix ``[t]x R``."""
        return essential_from_Rt(self.R, self.t)

    @property
    def F(self) -> np.ndarray:
        """``(3, 3)`` ground-truth fundamental matrix ``K^-T [t]x R K^-1`` (``x1^T F x0 = 0``)."""
        return fundamental_from_essential(self.E, self.K, self.K)


def pinhole_K(image_hw: tuple[int, int] = (480, 640), f: float = 500.0) -> np.ndarray:
    """``(3, 3)`` float64 intrinsics: focal length ``f`` px, principal point ``(W / 2, H / 2)``."""
    H, W = image_hw
    return np.array([[f, 0, W / 2.0], [0, f, H / 2.0], [0, 0, 1.0]])


def random_motion(rng: np.random.Generator, rot_sigma: float, t_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)``: ``R = exp(w)``, ``w ~ N(0, rot_sigma^2 I)``, ``t = (0, 0, -1) + N(0, t_sigma^2 I)``."""
    R = so3_exp(rng.normal(scale=rot_sigma, size=3))
    t = np.array([0.0, 0.0, -1.0]) + rng.normal(scale=t_sigma, size=3)
    return R, t


def _project(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels of the points ``X (m, 3)`` (depth floored at 1e-9) with the pinhole ``K`` (``fx = fy``)."""
    return X[:, :2] / np.maximum(X[:, 2:], 1e-9) * K[0, 0] + K[:2, 2]


@dataclass(frozen=True)
class BoxScene:
    """Points uniform in ``|x| < x_half``, ``|y| < y_half``, ``z_range`` (m) ahead of camera i,
    ``batch`` per round; ``x0`` is their projection."""

    y_half: float
    x_half: float = 15.0
    z_range: tuple[float, float] = (4.0, 40.0)
    batch: int = 512

    def prepare(self, rng: np.random.Generator, K: np.ndarray, image_hw: tuple[int, int]) -> None:
        """Nothing to draw before the motion."""
        return None

    def draw(
        self, rng: np.random.Generator, K: np.ndarray, image_hw: tuple[int, int], state: None, n_points: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """One round: ``(x0 (m, 2), X (m, 3))``."""
        b = self.batch
        X = np.stack(
            [
                rng.uniform(-self.x_half, self.x_half, b),
                rng.uniform(-self.y_half, self.y_half, b),
                rng.uniform(*self.z_range, b),
            ],
            1,
        )
        return _project(X, K), X


@dataclass(frozen=True)
class DepthMapScene:
    """A smooth depth map of image i: a ``grid`` of log-uniform depths in ``depth_range`` (m),
    bicubically upsampled and floored at ``min_depth``; keypoints ``x0`` uniform in
    ``[1, W - 2) x [1, H - 2)`` (``4 n_points`` per round), lifted with it (``lift_keypoints``)."""

    grid: tuple[int, int] = (4, 6)
    depth_range: tuple[float, float] = (5.0, 40.0)
    min_depth: float = 3.0

    def prepare(self, rng: np.random.Generator, K: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
        """The ``(H, W)`` float32 depth map (drawn before the motion)."""
        H, W = image_hw
        lo, hi = self.depth_range
        coarse = np.exp(rng.uniform(np.log(lo), np.log(hi), self.grid)).astype(np.float32)
        return np.clip(cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC), self.min_depth, None)

    def draw(
        self, rng: np.random.Generator, K: np.ndarray, image_hw: tuple[int, int], depth: np.ndarray, n_points: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """One round: ``(x0 (m, 2), P (m, 3))``."""
        H, W = image_hw
        x0 = rng.uniform([1, 1], [W - 2, H - 2], (4 * n_points, 2))
        P, _ = lift_keypoints(x0, depth, K)
        return x0, P


def two_view(
    rng: np.random.Generator,
    n_points: int,
    scene: BoxScene | DepthMapScene,
    rot_sigma: float,
    t_sigma: float,
    image_hw: tuple[int, int] = (480, 640),
    f: float = 500.0,
    border_px: float = 0.0,
    name: str = "synthetic",
) -> TwoView:
    """A two-view scene with exact projections (module docstring).

    Draw order (what a seed gives): ``scene.prepare`` (the depth map), the motion
    (:func:`random_motion`), then rounds of ``scene.draw``. A point is kept when both pixels lie
    in ``(0, W - border_px) x (0, H - border_px)`` and its depth in camera j exceeds 1 m.

    Returns:
        A :class:`TwoView` of exactly ``n_points`` correspondences, in drawing order.
    """
    H, W = image_hw
    K = pinhole_K(image_hw, f)
    state = scene.prepare(rng, K, image_hw)
    R, t = random_motion(rng, rot_sigma, t_sigma)
    lim = [W - border_px, H - border_px]
    got, n = [], 0
    while n < n_points:
        x0, X = scene.draw(rng, K, image_hw, state, n_points)
        Xj = X @ R.T + t
        x1 = _project(Xj, K)
        ok = (Xj[:, 2] > 1) & np.all((x0 > 0) & (x0 < lim) & (x1 > 0) & (x1 < lim), 1)
        got.append(np.concatenate([x0[ok], x1[ok], X[ok]], 1))
        n += int(ok.sum())
    a = np.concatenate(got)[:n_points]
    return TwoView(a[:, :2].copy(), a[:, 2:4].copy(), a[:, 4:].copy(), K, R, t, (H, W), state, name)


def two_view_set(
    seed: int | np.random.Generator,
    n_pairs: int,
    n_points: int,
    scene: BoxScene | DepthMapScene,
    rot_sigma: float,
    t_sigma: float,
    **kw,
) -> Iterator[TwoView]:
    """``n_pairs`` scenes of :func:`two_view` named ``"synthetic/<k>"``, drawn one after the other
    from ``np.random.default_rng(seed)`` (or from the generator ``seed`` itself, lazily: a caller
    may draw its own per-pair extras from it between two scenes). ``kw``: of :func:`two_view`."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    for k in range(n_pairs):
        yield two_view(rng, n_points, scene, rot_sigma, t_sigma, name=f"synthetic/{k}", **kw)


def synthetic_two_view(
    rng: np.random.Generator, n_points: int, rot_sigma: float, t_sigma: float, y_half: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`two_view` of a :class:`BoxScene` (640x480, f = 500 px, points ``|x| < 15``,
    ``|y| < y_half``, ``4 < z < 40`` m ahead of camera i) as ``(x0, x1 (n_points, 2), K, R, t)``."""
    v = two_view(rng, n_points, BoxScene(y_half), rot_sigma, t_sigma)
    return v.x0, v.x1, v.K, v.R, v.t
