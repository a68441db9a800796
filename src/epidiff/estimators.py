"""Robust relative-pose estimators: RANSAC, MAGSAC and MAGSAC++ (the paper's Sec. III).

Each estimator runs ITS OWN robust essential-matrix estimation and then the SAME pose recovery
(``cv2.recoverPose``: four-solution decomposition of E plus chirality on the estimator's
inliers), so that the table rows differ only by the estimator:

- ``"RANSAC"``: ``cv2.findEssentialMat(method=cv2.RANSAC)`` (Nister five-point + RANSAC).
- ``"MAGSAC++"``: ``cv2.findEssentialMat(method=cv2.USAC_MAGSAC)`` (OpenCV's USAC MAGSAC++).
- ``"MAGSAC"``: ``pymagsac.findEssentialMatrix(use_magsac_plus_plus=False)`` (original MAGSAC).

Convention (docs/CONVENTIONS.md): ``x0`` are pixels of image i, ``x1`` of image j, and the result satisfies
``x1_n^T E x0_n = 0`` with ``E = [t]x R`` and ``X_j = R X_i + t`` (``t`` unit length).

Failures (too few points, no model, degenerate zero motion, chirality failure, a library error)
are returned as ``ok=False`` with a readable ``status``; an estimator never raises on data and
never substitutes another estimator. Malformed inputs (wrong shapes, a bad K) do raise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from .config import config_or_default, from_dict
from .errors import ConfigError, EpidiffError
from .geometry.epipolar import fundamental_from_essential, sampson_distance
from .registry import registrar

__all__ = [
    "EstimatorResult",
    "Estimator",
    "RansacConfig",
    "MagsacPPConfig",
    "MagsacConfig",
    "RansacEstimator",
    "MagsacPPEstimator",
    "MagsacEstimator",
    "ESTIMATORS",
    "register_estimator",
    "make_estimator",
    "recover_pose_cv2",
    "check_correspondences",
    "precheck_motion",
]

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
        self,
        x0: np.ndarray,
        x1: np.ndarray,
        K: np.ndarray,
        image_size_hw: tuple[int, int] | None = None,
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
        ValueError: a shape or K is not as described (the message names the argument).
    """
    a = np.ascontiguousarray(x0, dtype=np.float64)
    b = np.ascontiguousarray(x1, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name}: x0 must have shape (N, 2), got {a.shape}")
    if b.shape != a.shape:
        raise ValueError(f"{name}: x1 must have the shape of x0 {a.shape}, got {b.shape}")
    Km = np.ascontiguousarray(K, dtype=np.float64)
    if Km.shape != (3, 3) or not np.isfinite(Km).all() or Km[0, 0] <= 0 or Km[1, 1] <= 0:
        raise ValueError(f"{name}: K must be a finite (3, 3) intrinsics matrix, got {K!r}")
    return a, b, Km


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
            f"degenerate: median flow {flow:.3g} px < min_flow_px {min_flow_px:g} "
            "(zero motion, translation undefined)"
        )
    return None


def recover_pose_cv2(
    E_stack: np.ndarray,
    x0: np.ndarray,
    x1: np.ndarray,
    K: np.ndarray,
    inliers: np.ndarray,
    threshold_px: float,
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


def _check_common(
    name: str, prob: float, threshold_px: float, max_iters: int, min_flow_px: float
) -> None:
    if not 0.0 < prob < 1.0:
        raise ConfigError(f"{name}.prob: expected in (0, 1), got {prob}")
    if not threshold_px > 0:
        raise ConfigError(f"{name}.threshold_px: expected > 0, got {threshold_px}")
    if max_iters < 1:
        raise ConfigError(f"{name}.max_iters: expected >= 1, got {max_iters}")
    if min_flow_px < 0:
        raise ConfigError(f"{name}.min_flow_px: expected >= 0, got {min_flow_px}")


@dataclass(frozen=True)
class _OpenCVEssentialConfig:
    """Fields shared by the two ``cv2.findEssentialMat`` estimators (see the subclasses)."""

    prob: float = 0.999
    threshold_px: float = 1.0
    max_iters: int = 1000
    min_flow_px: float = 0.3

    def __post_init__(self) -> None:
        _check_common(type(self).__name__, self.prob, self.threshold_px, self.max_iters, self.min_flow_px)


@dataclass(frozen=True)
class RansacConfig(_OpenCVEssentialConfig):
    """OpenCV RANSAC on the five-point solver (``cv2.RANSAC``).

    Attributes:
        prob: required confidence.
        threshold_px: maximum point-to-epipolar-line distance of an inlier, pixels.
        max_iters: iteration limit.
        min_flow_px: below this median flow ``|x1 - x0|`` (px) the pair is degenerate (ok=False).
    """


@dataclass(frozen=True)
class MagsacPPConfig(_OpenCVEssentialConfig):
    """OpenCV USAC MAGSAC++ (``cv2.USAC_MAGSAC``).

    Attributes:
        prob: required confidence.
        threshold_px: OpenCV's threshold (maximum noise scale of MAGSAC++), pixels.
        max_iters: iteration limit.
        min_flow_px: below this median flow (px) the pair is degenerate (ok=False).
    """


@dataclass(frozen=True)
class MagsacConfig:
    """Original MAGSAC from ``pymagsac`` (``use_magsac_plus_plus=False``).

    Attributes:
        prob: required confidence (pymagsac ``conf``).
        threshold_px: maximum noise scale sigma_max (pymagsac ``sigma_th``), pixels; pymagsac
            divides it by the mean focal length.
        max_iters: iteration limit.
        min_iters: minimum iterations.
        partition_num: sigma-consensus partitions (pymagsac ``partition_num``).
        sampler: 0 uniform, 1 PROSAC (points sorted by quality), 2 P-NAPSAC (uses the image
            size). 3/4 need per-point probabilities that this interface does not carry.
        min_flow_px: below this median flow (px) the pair is degenerate (ok=False).
    """

    prob: float = 0.999
    threshold_px: float = 1.0
    max_iters: int = 1000
    min_iters: int = 50
    partition_num: int = 5
    sampler: int = 0
    min_flow_px: float = 0.3

    def __post_init__(self) -> None:
        _check_common("MagsacConfig", self.prob, self.threshold_px, self.max_iters, self.min_flow_px)
        if self.sampler not in (0, 1, 2):
            raise ConfigError(
                f"MagsacConfig.sampler: expected 0 (uniform), 1 (PROSAC) or 2 (P-NAPSAC), got "
                f"{self.sampler} (3/4 need per-point probabilities)"
            )
        if not 1 <= self.min_iters <= self.max_iters:
            raise ConfigError(
                f"MagsacConfig.min_iters: expected in [1, max_iters={self.max_iters}], "
                f"got {self.min_iters}"
            )
        if self.partition_num < 1:
            raise ConfigError(f"MagsacConfig.partition_num: expected >= 1, got {self.partition_num}")


#: Registry of estimator classes by row-name part; each class has ``config_cls``.
ESTIMATORS: dict[str, type] = {}

#: Class decorator adding an estimator (with a ``config_cls``) to :data:`ESTIMATORS`.
register_estimator = registrar(ESTIMATORS, "estimator")


class _OpenCVEssential:
    """Shared body of the two ``cv2.findEssentialMat`` estimators."""

    name = ""
    method = 0
    config_cls: type = RansacConfig

    def __init__(self, cfg: Any = None) -> None:
        self.cfg = config_or_default(cfg, self.config_cls, type(self).__name__)

    def estimate(
        self, x0: np.ndarray, x1: np.ndarray, K: np.ndarray, image_size_hw: tuple[int, int] | None = None
    ) -> EstimatorResult:
        """See :class:`Estimator`; ``image_size_hw`` is unused by OpenCV."""
        a, b, Km = check_correspondences(x0, x1, K)
        reason = precheck_motion(a, b, self.cfg.min_flow_px)
        if reason is not None:
            return EstimatorResult.failure(len(a), reason)
        try:
            E, mask = cv2.findEssentialMat(
                a, b, Km, method=self.method, prob=self.cfg.prob,
                threshold=self.cfg.threshold_px, maxIters=self.cfg.max_iters,
            )  # fmt: skip
        except cv2.error as exc:
            return EstimatorResult.failure(len(a), f"{self.name}: cv2.findEssentialMat failed: {exc}")
        if E is None or mask is None or np.size(E) == 0:
            return EstimatorResult.failure(len(a), f"{self.name}: no essential matrix found")
        inl = np.asarray(mask).reshape(-1).astype(bool)
        return recover_pose_cv2(E, a, b, Km, inl, self.cfg.threshold_px)


@register_estimator("RANSAC")
class RansacEstimator(_OpenCVEssential):
    """``cv2.findEssentialMat(method=cv2.RANSAC)`` + ``cv2.recoverPose``."""

    name = "RANSAC"
    method = cv2.RANSAC
    config_cls = RansacConfig


@register_estimator("MAGSAC++")
class MagsacPPEstimator(_OpenCVEssential):
    """``cv2.findEssentialMat(method=cv2.USAC_MAGSAC)`` (MAGSAC++) + ``cv2.recoverPose``."""

    name = "MAGSAC++"
    method = cv2.USAC_MAGSAC
    config_cls = MagsacPPConfig


@register_estimator("MAGSAC")
class MagsacEstimator:
    """``pymagsac.findEssentialMatrix(use_magsac_plus_plus=False)`` + ``cv2.recoverPose``.

    pymagsac takes ``correspondences (N, 4) = [x0 | x1]`` in pixels of image i then j and
    returns E with ``x1_n^T E x0_n = 0`` (checked in tests/test_estimators.py). Its sampler is
    randomly seeded, so repeated runs may differ slightly.
    """

    name = "MAGSAC"
    config_cls = MagsacConfig
    deterministic = False  #: pymagsac seeds its sampler from std::random_device (no seed parameter)

    def __init__(self, cfg: MagsacConfig | None = None) -> None:
        self.cfg = config_or_default(cfg, MagsacConfig, "MagsacEstimator")
        try:
            import pymagsac
        except ImportError as exc:  # pragma: no cover - pymagsac is a declared dependency
            raise EpidiffError(f"MAGSAC needs the pymagsac package ({exc})") from exc
        self._pymagsac = pymagsac

    def estimate(
        self, x0: np.ndarray, x1: np.ndarray, K: np.ndarray, image_size_hw: tuple[int, int] | None = None
    ) -> EstimatorResult:
        """See :class:`Estimator`; ``image_size_hw`` defaults to ``(2 cy, 2 cx)``."""
        a, b, Km = check_correspondences(x0, x1, K)
        reason = precheck_motion(a, b, self.cfg.min_flow_px)
        if reason is not None:
            return EstimatorResult.failure(len(a), reason)
        if image_size_hw is None:
            h, w = 2.0 * Km[1, 2], 2.0 * Km[0, 2]
        else:
            h, w = float(image_size_hw[0]), float(image_size_hw[1])
        corr = np.ascontiguousarray(np.hstack([a, b]))
        try:
            out = self._pymagsac.findEssentialMatrix(
                corr, Km, Km.copy(), w, h, w, h, np.zeros(0), sampler=self.cfg.sampler,
                use_magsac_plus_plus=False, sigma_th=self.cfg.threshold_px, conf=self.cfg.prob,
                min_iters=self.cfg.min_iters, max_iters=self.cfg.max_iters,
                partition_num=self.cfg.partition_num,
            )  # fmt: skip
        except (ValueError, RuntimeError) as exc:
            return EstimatorResult.failure(len(a), f"MAGSAC: pymagsac failed: {exc}")
        E, mask = out[0], out[1]
        if E is None or mask is None:
            return EstimatorResult.failure(len(a), "MAGSAC: no essential matrix found")
        inl = np.asarray(mask).reshape(-1).astype(bool)
        if not np.any(np.asarray(E)) or not inl.any():  # pymagsac's "no model": E = 0, no inlier
            return EstimatorResult.failure(len(a), "MAGSAC: no essential matrix found (pymagsac: no model)")
        return recover_pose_cv2(np.asarray(E, np.float64), a, b, Km, inl, self.cfg.threshold_px)


def make_estimator(name: str, **cfg: Any) -> Estimator:
    """Build the estimator registered as ``name`` ("RANSAC", "MAGSAC", "MAGSAC++", ...).

    Raises:
        ConfigError: unknown ``name`` (the message lists the known names) or a bad parameter.
    """
    if name not in ESTIMATORS:
        raise ConfigError(f"estimator: unknown name {name!r}; known estimators are {sorted(ESTIMATORS)}")
    cls = ESTIMATORS[name]
    return cls(from_dict(cls.config_cls, cfg))


@dataclass(frozen=True)
class EightPointConfig:
    """Configuration of the unweighted least-squares 8-point reference (no robustness)."""

    min_flow_px: float = 0.3  #: median flow below this: zero motion, flagged failure


@register_estimator("8-point")
class EightPointEstimator:
    """Unweighted Hartley-normalised 8-point on ALL correspondences (H&Z Alg. 11.1), then the
    chirality test: the non-robust reference that learned weighting must beat."""

    name = "8-point"
    config_cls: type = EightPointConfig

    def __init__(self, cfg: EightPointConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else EightPointConfig()

    def estimate(self, x0: np.ndarray, x1: np.ndarray, K: np.ndarray,
                 image_size_hw: tuple[int, int] | None = None) -> EstimatorResult:
        """See :class:`Estimator`; every correspondence counts as an inlier."""
        from .geometry.epipolar import normalize_with_K
        from .geometry.solvers import recover_pose, weighted_eight_point

        a, b, Km = check_correspondences(x0, x1, K, "8-point")
        reason = precheck_motion(a, b, self.cfg.min_flow_px, min_points=8)
        if reason is not None:
            return EstimatorResult.failure(len(a), reason)
        E = weighted_eight_point(a, b, None, Km, Km)
        if not np.all(np.isfinite(E)):
            return EstimatorResult.failure(len(a), "8-point: non-finite essential matrix")
        R, t, n_front = recover_pose(E, normalize_with_K(a, Km), normalize_with_K(b, Km))
        if n_front == 0:
            return EstimatorResult.failure(len(a), "8-point: no decomposition puts points in front of both cameras")
        return EstimatorResult(E=E, R=R, t=t, inliers=np.ones(len(a), bool), ok=True, status="ok",
                               n_in_front=int(n_front))
