"""Non-linear refinement of an essential matrix on its manifold (numpy, float64).

The linear 8-point projected onto the essential manifold is a poor fit for the short forward
motions of driving sequences: the projection to singular values ``(1, 1, 0)`` moves the estimate
off the minimum of the pixel error. :func:`refine_essential` minimises the robust Sampson error
over the manifold itself, the way a gold-standard two-view estimate is polished (Hartley &
Zisserman, Sec. 11.4.3 and 11.5): ``E = U diag(1, 1, 0) V^T`` with ``U = U0 exp([a]x)``,
``V = V0 exp([b]x)``, the six rotation parameters ``(a, b)`` (one of them a gauge of the
manifold's five dimensions, which the damping of the solver absorbs), and the residuals

    r_i = sqrt(w_i) * (x1_i^T F x0_i) / sqrt(g_i)       (pixels; r_i^2 is the Sampson distance)

with ``F = K1^-T E K0^-1``, ``g_i`` the squared gradient of the algebraic residual, ``w_i >= 0``
optional per-correspondence weights. The loss is Cauchy's, ``sigma^2 log(1 + r^2 / sigma^2)``,
minimised by Levenberg-Marquardt on the iteratively reweighted residuals (Cauchy weights
``1 / (1 + r^2 / sigma^2)``) with the analytic Jacobian of ``r`` in the local parameters
``U exp([a]x)``, ``V exp([b]x)`` (:func:`_jacobian`): one residual evaluation per trial step,
none for the Jacobian (finite differences took six), and no general solver's overhead per
iteration. The tests check the Jacobian against central differences and the minimum against
:func:`scipy.optimize.least_squares` (trust-region reflective on the same cost), which this
replaces where the fit runs once per training access (the DDPM's consensus features).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..checks import check_int, check_pos_num
from ..errors import ConfigError

__all__ = ["refine_essential", "robust_sampson_cost"]

_SIGMA = np.diag([1.0, 1.0, 0.0])
#: ``[e_k]x`` for the unit vectors ``e_1, e_2, e_3``: the generators of so(3).
_GEN = np.array(
    [[[0, 0, 0], [0, 0, -1], [0, 1, 0]], [[0, 0, 1], [0, 0, 0], [-1, 0, 0]], [[0, -1, 0], [1, 0, 0], [0, 0, 0]]],
    dtype=np.float64,
)
#: Levenberg-Marquardt damping: start, factor, and bounds. Measured on the consensus fits of 30
#: rendered TartanAir and 30 KITTI-layout pairs (20 evaluations): a start of 1e-4 reaches the
#: cost scipy's trust-region solver reaches within 0.1 %, 1e-3 within 1.5 %.
_LM_START, _LM_FACTOR, _LM_MIN, _LM_MAX = 1e-4, 10.0, 1e-12, 1e12
#: Relative decrease of the cost below which the fit stops (scipy's default ``ftol``).
_FTOL = 1e-8


def _residuals(U: np.ndarray, V: np.ndarray, h0: np.ndarray, h1: np.ndarray, Ki: tuple, sw: np.ndarray):
    """Weighted signed Sampson residuals (px) of ``E = U diag(1, 1, 0) V^T``; ``Ki = (K0^-1, K1^-1)``.

    ``U``, ``V``: ``(..., 3, 3)``; returns ``(..., N)`` (one row per leading index)."""
    Fm = Ki[1].T @ (U @ _SIGMA @ np.swapaxes(V, -1, -2)) @ Ki[0]
    Fm = Fm / np.linalg.norm(Fm, axis=(-2, -1), keepdims=True)
    Fx0 = h0 @ np.swapaxes(Fm, -1, -2)  # rows: F x0_i
    Ftx1 = h1 @ Fm  # rows: F^T x1_i
    num = np.einsum("nj,...nj->...n", h1, Fx0)
    g = Fx0[..., 0] ** 2 + Fx0[..., 1] ** 2 + Ftx1[..., 0] ** 2 + Ftx1[..., 1] ** 2
    return sw * num / np.sqrt(g + 1e-30)


def _jacobian(U: np.ndarray, V: np.ndarray, h0T: np.ndarray, h1T: np.ndarray, Ki: tuple, sw: np.ndarray):
    """``(N, 6)`` derivatives of :func:`_residuals` in ``(a, b)`` of ``U exp([a]x)``, ``V exp([b]x)``
    at ``a = b = 0`` (``h0T``, ``h1T``: the ``(3, N)`` homogeneous pixels).

    ``dE/da_k = U [e_k]x S V^T``, ``dE/db_k = -U S [e_k]x V^T`` (``S = diag(1, 1, 0)``); ``r`` is
    homogeneous of degree 0 in ``F``, so ``dr = sw (dnum / sqrt(g) - num dg / (2 g^1.5))`` with
    ``num = x1^T F x0`` and ``g`` as in :func:`_residuals`, on ``F`` and ``dF`` scaled alike.
    """
    dE = np.concatenate([U @ _GEN @ _SIGMA @ V.T, -(U @ _SIGMA @ _GEN @ V.T)])  # (6, 3, 3)
    Fm = Ki[1].T @ (U @ _SIGMA @ V.T) @ Ki[0]
    scale = np.sqrt((Fm * Fm).sum())
    Fm, dF = Fm / scale, (Ki[1].T @ dE @ Ki[0]) / scale
    Fx0, Ftx1 = Fm @ h0T, Fm.T @ h1T  # (3, N): F x0_i, F^T x1_i
    dFx0, dFtx1 = dF @ h0T, np.swapaxes(dF, 1, 2) @ h1T  # (6, 3, N)
    num = (h1T * Fx0).sum(0)
    dnum = (h1T * dFx0).sum(1)  # (6, N)
    g = Fx0[0] ** 2 + Fx0[1] ** 2 + Ftx1[0] ** 2 + Ftx1[1] ** 2 + 1e-30
    dg = 2.0 * (Fx0[0] * dFx0[:, 0] + Fx0[1] * dFx0[:, 1] + Ftx1[0] * dFtx1[:, 0] + Ftx1[1] * dFtx1[:, 1])
    return (sw * (dnum / np.sqrt(g) - 0.5 * num * dg / g**1.5)).T


def _exp(w: np.ndarray) -> np.ndarray:
    """``exp([w]x)`` of one rotation vector (OpenCV's Rodrigues: a tenth of the time of the
    batched :func:`epidiff.geometry.se3.so3_exp` on a single vector)."""
    return cv2.Rodrigues(np.ascontiguousarray(w, dtype=np.float64))[0]


def _cauchy_cost(r: np.ndarray, sigma_px: float) -> float:
    """``sum_i sigma^2 log(1 + r_i^2 / sigma^2)`` of residuals ``r`` (pixels)."""
    return float(np.sum(sigma_px**2 * np.log1p((r / sigma_px) ** 2)))


def _inputs(E, x0, x1, K, w, K1=None):
    K1 = K if K1 is None else K1
    E, x0, x1, K, K1 = (np.asarray(v, dtype=np.float64) for v in (E, x0, x1, K, K1))
    if E.shape != (3, 3) or K.shape != (3, 3) or K1.shape != (3, 3):
        raise ConfigError(f"refine_essential: E, K and K1 must be (3, 3), got {E.shape}, {K.shape}, {K1.shape}")
    if x0.ndim != 2 or x0.shape[1] != 2 or x1.shape != x0.shape:
        raise ConfigError(f"refine_essential: x0, x1 must be (N, 2) of one shape, got {x0.shape}, {x1.shape}")
    w = np.ones(len(x0)) if w is None else np.asarray(w, dtype=np.float64)
    if w.shape != (len(x0),) or not np.isfinite(w).all() or (w < 0).any():
        raise ConfigError(f"refine_essential: w must be ({len(x0)},) finite and >= 0, got shape {w.shape}")
    ones = np.ones((len(x0), 1))
    return E, np.hstack([x0, ones]), np.hstack([x1, ones]), (np.linalg.inv(K), np.linalg.inv(K1)), np.sqrt(w)


def robust_sampson_cost(
    E: np.ndarray,
    x0: np.ndarray,
    x1: np.ndarray,
    K: np.ndarray,
    w: np.ndarray | None = None,
    sigma_px: float = 1.0,
    K1: np.ndarray | None = None,
) -> float:
    """``sum_i sigma^2 log(1 + w_i d_S(x0_i, x1_i; F) / sigma^2)``, the cost :func:`refine_essential` minimises."""
    E, h0, h1, Ki, sw = _inputs(E, x0, x1, K, w, K1)
    U, _, Vt = np.linalg.svd(E)
    return _cauchy_cost(_residuals(U, Vt.T, h0, h1, Ki, sw), sigma_px)


def refine_essential(
    E: np.ndarray,
    x0: np.ndarray,
    x1: np.ndarray,
    K: np.ndarray,
    w: np.ndarray | None = None,
    sigma_px: float = 1.0,
    max_evals: int = 20,
    K1: np.ndarray | None = None,
) -> np.ndarray:
    """``E`` polished by minimising the robust Sampson error on the essential manifold.

    Args:
        E: ``(3, 3)`` initial essential matrix (any scale or sign; projected to the manifold).
        x0, x1: ``(N, 2)`` pixel correspondences of images i and j (``N >= 6``).
        K: ``(3, 3)`` intrinsics of image i (and of image j when ``K1`` is None).
        w: ``(N,)`` non-negative weights of the residuals (None: all 1).
        sigma_px: width of the Cauchy loss (pixels).
        max_evals: cap on residual evaluations, the start's included (each accepted step also
            evaluates the analytic Jacobian, no residuals).
        K1: ``(3, 3)`` intrinsics of image j (None: ``K``).

    Returns:
        ``(3, 3)`` essential matrix with singular values ``(1, 1, 0)``: the solver's minimum (the
        projected input where no step lowers the cost: the refinement never raises it).

    Raises:
        ConfigError: on shapes, weights or parameters out of range.
    """
    check_pos_num("refine_essential: sigma_px", sigma_px)
    check_int("refine_essential: max_evals", max_evals)
    E, h0, h1, Ki, sw = _inputs(E, x0, x1, K, w, K1)
    if len(h0) < 6:
        raise ConfigError(f"refine_essential: at least 6 correspondences expected, got {len(h0)}")
    U0, _, V0t = np.linalg.svd(E)
    U, V = U0 * np.sign(np.linalg.det(U0)), V0t.T * np.sign(np.linalg.det(V0t))  # both in SO(3)
    E0 = U @ _SIGMA @ V.T
    r = _residuals(U, V, h0, h1, Ki, sw)
    if not np.isfinite(r).all():
        return E0
    U, V = _levenberg_marquardt(U, V, r, h0, h1, Ki, sw, float(sigma_px), int(max_evals) - 1)
    return U @ _SIGMA @ V.T


def _levenberg_marquardt(U, V, r, h0, h1, Ki, sw, sigma_px: float, evals: int):
    """``(U, V)`` after at most ``evals`` trial steps of Levenberg-Marquardt on the Cauchy cost of
    the residuals ``r`` (those of the start): each step solves the reweighted normal equations
    ``(J^T W J + lambda diag(J^T W J)) d = -J^T W r``, ``W = diag(1 / (1 + r^2 / sigma^2))``, and is
    kept only where it lowers the cost (so the cost never rises)."""
    cost, lam = _cauchy_cost(r, sigma_px), _LM_START
    h0T, h1T = np.ascontiguousarray(h0.T), np.ascontiguousarray(h1.T)
    J = None
    for _ in range(max(evals, 0)):
        if J is None:  # at a new point: its Jacobian and normal equations
            J = _jacobian(U, V, h0T, h1T, Ki, sw)
            w = 1.0 / (1.0 + (r / sigma_px) ** 2)
            A, grad = J.T @ (w[:, None] * J), J.T @ (w * r)
            if not np.isfinite(A).all() or not np.any(grad):
                break
            D = np.diag(np.maximum(A.diagonal(), 1e-12 * max(A.trace(), 1e-300)))
        d = np.linalg.solve(A + lam * D, -grad)
        U1, V1 = U @ _exp(d[:3]), V @ _exp(d[3:])
        r1 = _residuals(U1, V1, h0, h1, Ki, sw)
        cost1 = _cauchy_cost(r1, sigma_px) if np.isfinite(r1).all() else np.inf
        if cost1 < cost:
            # scipy.optimize.least_squares' default tolerances (ftol, xtol 1e-8)
            converged = cost - cost1 <= _FTOL * cost or float(d @ d) < _FTOL**4
            U, V, r, cost, J = U1, V1, r1, cost1, None
            lam = max(lam / _LM_FACTOR, _LM_MIN)
            if converged:
                break
        else:
            lam *= _LM_FACTOR
            if lam > _LM_MAX:
                break
    return U, V
