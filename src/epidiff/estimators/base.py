"""The estimator interface: result type, protocol, input checks, shared pose recovery and registry.

Every relative-pose estimator of the paper's Sec. III (:mod:`epidiff.estimators.opencv`,
:mod:`~epidiff.estimators.magsac`, :mod:`~epidiff.estimators.eight_point` and the learned ones in
:mod:`epidiff.estimators.learned`) checks its input with :func:`checked_input` (most of them through
:class:`CheckedEstimator`), runs its own essential-matrix estimation and finishes with the SAME pose recovery, :func:`recover_pose_cv2`
(``cv2.recoverPose``: four-solution decomposition of E plus chirality on the estimator's
inliers), so that the table rows differ only by the estimator.

Convention (docs/CONVENTIONS.md): ``x0`` are pixels of image i, ``x1`` of image j, and the result satisfies
``x1_n^T E x0_n = 0`` with ``E = [t]x R`` and ``X_j = R X_i + t`` (``t`` unit length).

Failures (too few points, no model, degenerate zero motion, chirality failure, a library error)
are returned as ``ok=False`` with a readable ``status``; an estimator never raises on data and
never substitutes another estimator. Malformed inputs (wrong shapes, a bad K) raise ConfigError.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from ..checks import check_intrinsics, check_pixel_pairs
from ..errors import ConfigError
from ..geometry.epipolar import fundamental_from_essential, sampson_distance
from ..registry import Registry

# the public names are listed (and re-exported) by epidiff.estimators

#: Points of the minimal five-point sample; fewer correspondences cannot define E.
MIN_POINTS = 5


@dataclass
class EstimatorResult:
    """Outcome of one relative-pose estimation.

    Attributes:
        E: ``(3, 3)`` essential matrix with ``x1_n^T E x0_n = 0``, or None on failure.
        R: ``(3, 3)`` rotation of the point transform i -> j (``X_j = R X_i + t``), or None.
        t: ``(3,)`` unit translation of the same transform, or None.
        inliers: ``(N,)`` bool, the estimator's inliers of E (all False on failure).
        ok: True when E, R and t are valid.
        status: ``"ok"`` or a readable reason of the failure.
        n_in_front: inliers that passed the chirality check of the pose recovery.
    """

    E: np.ndarray | None
    R: np.ndarray | None
    t: np.ndarray | None
    inliers: np.ndarray
    ok: bool
    status: str
    n_in_front: int = 0

    @property
    def n_inliers(self) -> int:
        """Number of inliers of E."""
        return int(np.count_nonzero(self.inliers))

    @classmethod
    def failure(cls, n: int, status: str, inliers: np.ndarray | None = None) -> "EstimatorResult":
        """A failed result for ``n`` correspondences with reason ``status``."""
        mask = np.zeros(n, bool) if inliers is None else np.asarray(inliers, bool).reshape(n)
        return cls(E=None, R=None, t=None, inliers=mask, ok=False, status=status)


@runtime_checkable
class Estimator(Protocol):
    """Interface of every relative-pose estimator (the paper's Sec. III)."""

    name: str

    def estimate(
        self, x0: np.ndarray, x1: np.ndarray, K: np.ndarray, image_size_hw: tuple[int, int] | None = None
    ) -> EstimatorResult:
        """Estimate the pose of image j relative to image i from pixel correspondences.

        Args:
            x0: ``(N, 2)`` pixels in image i (ORIGINAL resolution).
            x1: ``(N, 2)`` matched pixels in image j.
            K: ``(3, 3)`` intrinsics shared by both images.
            image_size_hw: ``(H, W)`` of the images, when the estimator uses it; default
                ``(2 cy, 2 cx)`` from K.
        """
        ...


def check_correspondences(
    x0: Any, x1: Any, K: Any, name: str = "estimate"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contiguous float64 copies of ``x0, x1 (N, 2)`` pixels and ``K (3, 3)`` (the paper's Sec. III: USAC
    returns None for a K view).

    Args:
        x0, x1: ``(N, 2)`` matched pixels of images i and j.
        K: ``(3, 3)`` intrinsics (finite, positive focal lengths).
        name: prefix of the error messages (the calling function).

    Raises:
        ConfigError: a shape or K is not as described (the message names the argument).
    """
    a, b = check_pixel_pairs(x0, x1, name)
    return a, b, check_intrinsics(K, name)


def precheck_motion(x0: np.ndarray, x1: np.ndarray, min_flow_px: float, min_points: int = MIN_POINTS) -> str | None:
    """Reason why no pose can be estimated from these ``(N, 2)`` points, or None.

    Too few points (``N < min_points``: 5 for the five-point estimators, 8 for 8-point ones),
    non-finite points, or a median flow ``|x1 - x0|`` below ``min_flow_px`` pixels (zero motion:
    the translation direction is undefined).
    """
    n = len(x0)
    if n < min_points:
        return f"too few correspondences ({n} < {min_points})"
    if not (np.isfinite(x0).all() and np.isfinite(x1).all()):
        return "non-finite correspondences"
    flow = float(np.median(np.linalg.norm(x1 - x0, axis=1)))
    if flow < min_flow_px:
        return (
            f"degenerate: median flow {flow:.3g} px < min_flow_px {min_flow_px:g} (zero motion, translation undefined)"
        )
    return None


def checked_input(
    x0: Any, x1: Any, K: Any, min_flow_px: float, min_points: int = MIN_POINTS, name: str = "estimate"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, EstimatorResult | None]:
    """:func:`check_correspondences` then :func:`precheck_motion`, the first steps of every estimator.

    Returns:
        ``(x0, x1, K, failure)``: the float64 inputs and, when no pose can be estimated from them,
        the ``ok=False`` result to return (else None).

    Raises:
        ConfigError: malformed input (see :func:`check_correspondences`).
    """
    a, b, Km = check_correspondences(x0, x1, K, name)
    reason = precheck_motion(a, b, min_flow_px, min_points)
    return a, b, Km, None if reason is None else EstimatorResult.failure(len(a), reason)


def recover_pose_cv2(
    E_stack: np.ndarray, x0: np.ndarray, x1: np.ndarray, K: np.ndarray, inliers: np.ndarray, threshold_px: float
) -> EstimatorResult:
    """Pose from the estimator's E by ``cv2.recoverPose`` on its inliers (H&Z Result 9.19).

    Args:
        E_stack: ``(3k, 3)`` one or ``k`` stacked essential matrices (OpenCV returns several
            solutions for minimal samples).
        x0: ``(N, 2)`` float64 pixels of image i.
        x1: ``(N, 2)`` float64 pixels of image j.
        K: ``(3, 3)`` contiguous float64 intrinsics.
        inliers: ``(N,)`` bool inliers reported by the estimator.
        threshold_px: inlier threshold (px); with ``k > 1`` candidates each candidate's inliers
            are the estimator's inliers whose Sampson distance is below ``threshold_px^2``.

    Returns:
        The result of the candidate with the most inliers in front of both cameras.
    """
    n = len(x0)
    E_all = np.asarray(E_stack, dtype=np.float64)
    if E_all.ndim != 2 or E_all.shape[1] != 3 or E_all.shape[0] % 3 or E_all.shape[0] == 0:
        return EstimatorResult.failure(n, f"estimator returned E of shape {E_all.shape}")
    cands = E_all.reshape(-1, 3, 3)
    best: EstimatorResult | None = None
    for E in cands:
        if not np.isfinite(E).all():
            continue
        s = np.linalg.svd(E, compute_uv=False)
        if s[0] <= 0 or s[1] <= 1e-9 * s[0]:
            continue
        mask = inliers.copy()
        if len(cands) > 1:
            d = sampson_distance(x0, x1, fundamental_from_essential(E, K, K))
            mask &= d <= threshold_px**2
        if np.count_nonzero(mask) < MIN_POINTS:
            continue
        n_front, R, t, _ = cv2.recoverPose(E, x0, x1, K, mask=mask.astype(np.uint8)[:, None])
        if best is None or n_front > best.n_in_front:
            t = np.asarray(t, np.float64).reshape(3)
            best = EstimatorResult(
                E=E.copy(),
                R=np.asarray(R, np.float64),
                t=t / np.linalg.norm(t),
                inliers=mask,
                ok=True,
                status="ok",
                n_in_front=int(n_front),
            )
    if best is None:
        return EstimatorResult.failure(
            n, f"no valid essential matrix with >= {MIN_POINTS} inliers among {len(cands)}", inliers
        )
    if best.n_in_front < MIN_POINTS:
        return EstimatorResult(
            E=best.E, R=None, t=None, inliers=best.inliers, ok=False,
            status=f"chirality: only {best.n_in_front} inliers in front of both cameras",
            n_in_front=best.n_in_front,
        )  # fmt: skip
    return best


class CheckedEstimator:
    """Base of the estimators whose :meth:`estimate` is :func:`checked_input` then :meth:`solve`.

    Subclasses set ``name``, ``config_cls`` (a configuration with ``min_flow_px``), ``min_points``
    and implement :meth:`solve`; ``cfg`` is their configuration, ``input_name`` prefixes the
    messages of malformed input.
    """

    name = ""
    min_points = MIN_POINTS
    input_name = "estimate"
    cfg: Any

    def estimate(
        self, x0: np.ndarray, x1: np.ndarray, K: np.ndarray, image_size_hw: tuple[int, int] | None = None
    ) -> EstimatorResult:
        """See :class:`Estimator`: the checked input goes to :meth:`solve` unless no pose can be estimated."""
        a, b, Km, failure = checked_input(x0, x1, K, self.cfg.min_flow_px, self.min_points, self.input_name)
        if failure is not None:
            return failure
        return self.solve(a, b, Km, image_size_hw)

    def solve(
        self, x0: np.ndarray, x1: np.ndarray, K: np.ndarray, image_size_hw: tuple[int, int] | None
    ) -> EstimatorResult:
        """The estimate from checked input: ``(N, 2)`` float64 pixels (``N >= min_points``, finite,
        moving) and contiguous float64 ``K (3, 3)``."""
        raise NotImplementedError


@dataclass(frozen=True)
class RobustConfig:
    """The fields every sampling estimator's configuration shares, checked once.

    Attributes:
        prob: required confidence.
        threshold_px: inlier threshold, pixels (its exact meaning is the estimator's).
        max_iters: iteration limit.
        min_flow_px: below this median flow ``|x1 - x0|`` (px) the pair is degenerate (ok=False).
    """

    prob: float = 0.999
    threshold_px: float = 1.0
    max_iters: int = 1000
    min_flow_px: float = 0.3

    def __post_init__(self) -> None:
        name = type(self).__name__
        if not 0.0 < self.prob < 1.0:
            raise ConfigError(f"{name}.prob: expected in (0, 1), got {self.prob}")
        if not self.threshold_px > 0:
            raise ConfigError(f"{name}.threshold_px: expected > 0, got {self.threshold_px}")
        if self.max_iters < 1:
            raise ConfigError(f"{name}.max_iters: expected >= 1, got {self.max_iters}")
        if self.min_flow_px < 0:
            raise ConfigError(f"{name}.min_flow_px: expected >= 0, got {self.min_flow_px}")


#: Registry of estimator classes by row-name part; each class has ``config_cls``
#: (:class:`epidiff.registry.Registry`; a learned one declares ``trained`` and ``uses_device``).
ESTIMATORS: Registry = Registry("estimator")

#: Class decorator adding an estimator (with a ``config_cls``) to :data:`ESTIMATORS`.
register_estimator = ESTIMATORS.register


def make_estimator(name: str, device: str = "cpu", **cfg: Any) -> Estimator:
    """Build the estimator registered as ``name`` ("RANSAC", "MAGSAC", "MAGSAC++", ...) from the spec ``cfg``.

    Args:
        name: registry key.
        device: where it runs, for an estimator that declares ``uses_device`` (else unused).
        **cfg: its options (``checkpoint`` for one that declares ``trained``), checked strictly.

    Raises:
        ConfigError: unknown ``name`` (the message lists the known names) or a bad parameter.
    """
    return ESTIMATORS.build({"name": name, **cfg}, device)
