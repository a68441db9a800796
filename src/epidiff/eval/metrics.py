"""The tables' metrics (docs/CONVENTIONS.md): RRE, RTE, Sampson, ATE, APE, APE-R, and trajectory helpers.

Conventions (docs/CONVENTIONS.md): an estimator returns the point transform ``(R, t)`` of pair (i, j) with
``X_j = R X_i + t``; the relative pose is ``T_i_j = inv([R | t])`` (camera j in camera i) and the
trajectory is ``T_abs(k) = T_abs(k-1) @ T_rel(k)``, ``T_abs(0) = I`` (paper, Step 6).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from ..checks import check_int
from ..geometry.epipolar import essential_from_Rt, fundamental_from_essential, sampson_distance
from ..geometry.se3 import invert_T, make_T, rotation_angle_deg
from .results import APE, APE_R, ATE

__all__ = [
    "rre_deg",
    "rte_m",
    "T_rel_from_Rt",
    "accumulate_trajectory",
    "oracle_scale",
    "stereo_scale",
    "scale_translation",
    "absolute_metrics",
    "fundamental_from_Rt",
    "sampson_mean",
]


def _as_rot(R: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(R, dtype=np.float64)
    if a.ndim < 2 or a.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected shape (*, 3, 3), got {a.shape}")
    return a


def rre_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Relative rotation error: the rotation angle of ``R_est^T R_gt`` in degrees (docs/CONVENTIONS.md).

    Args:
        R_est: ``(*, 3, 3)`` estimated rotations.
        R_gt: ``(*, 3, 3)`` ground-truth rotations (broadcast against ``R_est``).

    Returns:
        ``(*,)`` angles in degrees, in ``[0, 180]``.
    """
    a, b = _as_rot(R_est, "rre_deg: R_est"), _as_rot(R_gt, "rre_deg: R_gt")
    return np.asarray(rotation_angle_deg(np.swapaxes(a, -1, -2) @ b), dtype=np.float64)


def rte_m(t_est: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """Relative translation error ``||t_est - t_gt||`` in metres (docs/CONVENTIONS.md).

    Args:
        t_est: ``(*, 3)`` estimated (scaled) translations of the point transform i -> j.
        t_gt: ``(*, 3)`` ground-truth translations of the same transform.

    Returns:
        ``(*,)`` distances in metres.
    """
    a, b = np.asarray(t_est, np.float64), np.asarray(t_gt, np.float64)
    if a.shape[-1:] != (3,) or b.shape[-1:] != (3,):
        raise ValueError(f"rte_m: expected (*, 3) translations, got {a.shape} and {b.shape}")
    return np.linalg.norm(a - b, axis=-1)


def T_rel_from_Rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Relative pose ``T_i_j = inv([R | t])`` from the point transform ``X_j = R X_i + t``.

    Args:
        R: ``(*, 3, 3)`` rotations.
        t: ``(*, 3)`` translations (metres once scaled).

    Returns:
        ``(*, 4, 4)`` poses of camera j in camera i.
    """
    return invert_T(make_T(_as_rot(R, "T_rel_from_Rt: R"), np.asarray(t, np.float64)))


def accumulate_trajectory(T_rel: np.ndarray) -> np.ndarray:
    """Chain relative poses into a trajectory (paper, Step 6).

    Args:
        T_rel: ``(N-1, 4, 4)`` relative poses, ``T_rel[k-1] = T_{k-1,k}`` (camera k in camera k-1).

    Returns:
        ``(N, 4, 4)`` camera-to-world poses with ``T_abs[0] = I`` and
        ``T_abs[k] = T_abs[k-1] @ T_{k-1,k}``.
    """
    T = np.asarray(T_rel, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"accumulate_trajectory: expected shape (N-1, 4, 4), got {T.shape}")
    out = np.empty((len(T) + 1, 4, 4))
    out[0] = np.eye(4)
    for k in range(len(T)):
        out[k + 1] = out[k] @ T[k]
    return out


def oracle_scale(t_gt: np.ndarray) -> float:
    """Ground-truth scale ``||t_gt||`` (``scale=oracle``, the paper's Sec. III), metres."""
    t = np.asarray(t_gt, np.float64).reshape(-1)
    if t.shape != (3,):
        raise ValueError(f"oracle_scale: expected a (3,) translation, got {np.shape(t_gt)}")
    return float(np.linalg.norm(t))


def stereo_scale(
    P_i: np.ndarray,
    x_j: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t_unit: np.ndarray,
    threshold_px: float = 2.0,
    min_points: int = 3,
    max_candidates: int = 1024,
) -> tuple[float, np.ndarray]:
    """Metric scale of a unit translation from stereo-lifted points (the paper's Sec. III).

    Each metric point ``P_i`` of frame i (stereo depth, ``P = z K^-1 x``) must lie on the ray of its
    match ``x_j`` in image j: with ``u = K^-1 [x_j, 1]`` and ``X_j(s) = R P_i + s t``,
    ``u x X_j(s) = a + s b = 0`` where ``a = u x (R P_i)``, ``b = u x t``. Dividing by
    ``|u| |P_i|`` makes each residual about the angle (rad) between the ray and the point, i.e.
    about ``px / f``. The scale is:

    1. ``s0`` = the per-point solution ``s_k = -(a.b)/(b.b)`` with the best consensus: the
       lowest truncated score ``sum min(r^2 / tau^2, 1)`` of all points' normalised residuals
       ``r = |a + s_k b| / n``, ``n = |u| |P_i|``, ``tau = threshold_px / f`` (a one-point
       RANSAC over every candidate; above ``max_candidates`` points, that many evenly spaced
       quantiles of ``s_k`` are the candidates). A consensus, not a median: matches that do not
       move satisfy the epipolar constraint of a forward motion (``x1 = x0``) and all agree on
       ``s = 0``, and wrong SGBM depth of a few near points outweighs the rest in a weighted
       median;
    2. inliers = points whose residual at ``s0`` is below ``tau``;
    3. ``s`` = least squares of the normalised residuals over the inliers,
       ``s = -sum(a.b / n^2) / sum(b.b / n^2)``; steps 2 and 3 run twice (the second time from
       the least-squares ``s``).

    Args:
        P_i: ``(M, 3)`` metric points in camera i (invalid rows: non-finite or ``z <= 0``).
        x_j: ``(M, 2)`` their matches in image j, ORIGINAL pixels.
        K: ``(3, 3)`` intrinsics of image j.
        R: ``(3, 3)`` rotation of ``X_j = R X_i + t``.
        t_unit: ``(3,)`` translation direction (its norm is divided out).
        threshold_px: inlier threshold of step 2, pixels (divided by the mean focal length).
        min_points: fewer inliers give ``nan``.
        max_candidates: most candidate scales scored in step 1.

    Returns:
        ``(scale, inliers)``: the scale in metres (``nan`` when it cannot be determined; negative
        when the points put the camera behind ``t``), and the ``(M,)`` bool inliers used.
    """
    P = np.asarray(P_i, np.float64)
    x = np.asarray(x_j, np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or x.shape != (len(P), 2):
        raise ValueError(f"stereo_scale: expected P_i (M, 3) and x_j (M, 2), got {P.shape}, {x.shape}")
    Km = np.asarray(K, np.float64)
    Rm = _as_rot(R, "stereo_scale: R")
    t = np.asarray(t_unit, np.float64).reshape(-1)
    if Km.shape != (3, 3) or Rm.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"stereo_scale: expected K (3,3), R (3,3), t (3,), got {Km.shape}, {Rm.shape}, {t.shape}")
    check_int("stereo_scale: max_candidates", max_candidates)
    inliers = np.zeros(len(P), bool)
    tn = np.linalg.norm(t)
    valid = np.isfinite(P).all(1) & np.isfinite(x).all(1) & (P[:, 2] > 0)
    if not np.isfinite(tn) or tn == 0 or valid.sum() < min_points:
        return float("nan"), inliers
    t = t / tn
    u = np.linalg.solve(Km, np.c_[x, np.ones(len(x))].T).T
    a = np.cross(u, P @ Rm.T)
    b = np.cross(u, np.broadcast_to(t, u.shape))
    nrm2 = np.einsum("ij,ij->i", u, u) * np.einsum("ij,ij->i", P, P)
    bb = np.einsum("ij,ij->i", b, b)
    ab = np.einsum("ij,ij->i", a, b)
    idx = np.flatnonzero(valid & (bb > 1e-12))
    if len(idx) < min_points:
        return float("nan"), inliers
    # normalised terms: r(s)^2 = aa + 2 s ab + s^2 bb, each about (angle in rad)^2
    aa, ab, bb = (np.einsum("ij,ij->i", a, a) / nrm2)[idx], ab[idx] / nrm2[idx], bb[idx] / nrm2[idx]
    s_k = -ab / bb
    cand = np.sort(s_k)
    if len(cand) > max_candidates:
        cand = cand[np.linspace(0, len(cand) - 1, max_candidates).round().astype(int)]
    tau2 = (threshold_px / (0.5 * (Km[0, 0] + Km[1, 1]))) ** 2
    r2 = aa[:, None] + 2 * cand[None, :] * ab[:, None] + cand[None, :] ** 2 * bb[:, None]
    s = float(cand[np.argmin(np.minimum(r2 / tau2, 1.0).sum(0))])
    for _ in range(2):
        keep = aa + 2 * s * ab + s * s * bb < tau2
        if keep.sum() < min_points:
            return float("nan"), inliers
        s = float(-ab[keep].sum() / bb[keep].sum())
    inliers[idx[keep]] = True
    return s, inliers


def scale_translation(t_unit: np.ndarray, scale: float) -> np.ndarray:
    """Metric translation ``scale * t_unit / ||t_unit||`` (metres).

    Args:
        t_unit: ``(3,)`` translation direction.
        scale: metres, from :func:`stereo_scale` or :func:`oracle_scale`.
    """
    t = np.asarray(t_unit, np.float64).reshape(-1)
    if t.shape != (3,):
        raise ValueError(f"scale_translation: expected a (3,) translation, got {np.shape(t_unit)}")
    n = np.linalg.norm(t)
    if not np.isfinite(n) or n == 0:
        raise ValueError(f"scale_translation: t_unit must be a finite non-zero vector, got {t}")
    return float(scale) * t / n


def absolute_metrics(T_gt: np.ndarray, T_est: np.ndarray) -> dict[str, float]:
    """ATE, APE and APE-R of an estimated trajectory, computed by evo (docs/CONVENTIONS.md).

    - :data:`~epidiff.eval.results.ATE`: evo APE translation RMSE after SE(3) Umeyama alignment
      (no scale correction), what ``evo_ape kitti gt.txt est.txt -a`` prints as rmse.
      NaN when evo cannot align (a stationary or exactly collinear estimate).
    - :data:`~epidiff.eval.results.APE`: evo APE translation RMSE without alignment.
    - :data:`~epidiff.eval.results.APE_R`: evo APE rotation angle (deg) mean without alignment.

    Returns:
        ``{metric key: value}`` of those three metrics.

    Args:
        T_gt: ``(N, 4, 4)`` ground-truth camera-to-world poses.
        T_est: ``(N, 4, 4)`` estimated poses in the same world frame (both start at I).
    """
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PosePath3D

    A, B = np.asarray(T_gt, np.float64), np.asarray(T_est, np.float64)
    if A.ndim != 3 or A.shape[1:] != (4, 4) or B.shape != A.shape or len(A) < 2:
        raise ValueError(f"absolute_metrics: expected two (N, 4, 4) trajectories, N >= 2, got {A.shape}, {B.shape}")
    ref = PosePath3D(poses_se3=list(A))
    est = PosePath3D(poses_se3=list(B))

    def stat(r: PosePath3D, e: PosePath3D, rel: Any, kind: Any) -> float:
        ape = evo_metrics.APE(rel)
        ape.process_data((r, e))
        return float(ape.get_statistic(kind))

    from evo.core.geometry import GeometryException

    PR, ST = evo_metrics.PoseRelation, evo_metrics.StatisticsType
    aligned = copy.deepcopy(est)
    try:
        aligned.align(ref, correct_scale=False)
        ate = stat(ref, aligned, PR.translation_part, ST.rmse)
    except GeometryException:
        # Umeyama needs a non-degenerate covariance: a stationary or exactly straight estimate
        # (e.g. every pair failed) cannot be aligned; evo_ape -a fails on it too.
        ate = float("nan")
    return {
        ATE.key: ate,
        APE.key: stat(ref, est, PR.translation_part, ST.rmse),
        APE_R.key: stat(ref, est, PR.rotation_angle_deg, ST.mean),
    }


def fundamental_from_Rt(R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``F = K^-T [t]x R K^-1`` (docs/CONVENTIONS.md) of the point transform ``X_j = R X_i + t``, ``(3, 3)``."""
    E = essential_from_Rt(_as_rot(R, "fundamental_from_Rt: R"), np.asarray(t, np.float64))
    Km = np.asarray(K, np.float64)
    return np.asarray(fundamental_from_essential(E, Km, Km), np.float64)


def sampson_mean(x0: np.ndarray, x1: np.ndarray, Fm: np.ndarray) -> float:
    """Mean Sampson distance (px^2, ORIGINAL resolution) of correspondences under ``Fm``.

    Args:
        x0: ``(N, 2)`` pixels in image i, x1: ``(N, 2)`` pixels in image j (``x1^T F x0 = 0``).
        Fm: ``(3, 3)`` fundamental matrix (the method's or the ground truth's).

    Returns:
        The mean over the N correspondences, ``nan`` when ``N = 0``.
    """
    a, b = np.asarray(x0, np.float64), np.asarray(x1, np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or b.shape != a.shape:
        raise ValueError(f"sampson_mean: expected x0, x1 of shape (N, 2), got {a.shape}, {b.shape}")
    if len(a) == 0:
        return float("nan")
    return float(np.mean(sampson_distance(a, b, np.asarray(Fm, np.float64))))
