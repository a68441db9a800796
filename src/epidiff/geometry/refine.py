"""Non-linear refinement of an essential matrix on its manifold (numpy, float64).

The linear 8-point projected onto the essential manifold is a poor fit for the short forward
motions of driving sequences: the projection to singular values ``(1, 1, 0)`` moves the estimate
off the minimum of the pixel error. :func:`refine_essential` minimises the robust Sampson error
over the manifold itself, the way a gold-standard two-view estimate is polished (Hartley &
Zisserman, Sec. 11.4.3 and 11.5): ``E = U diag(1, 1, 0) V^T`` with ``U = U0 exp([a]x)``,
``V = V0 exp([b]x)``, the six rotation parameters ``(a, b)`` (one of them a gauge of the
manifold's five dimensions, which the trust-region solver tolerates), and the residuals

    r_i = sqrt(w_i) * (x1_i^T F x0_i) / sqrt(g_i)       (pixels; r_i^2 is the Sampson distance)

with ``F = K1^-T E K0^-1``, ``g_i`` the squared gradient of the algebraic residual, ``w_i >= 0``
optional per-correspondence weights. The loss is Cauchy's, ``sigma^2 log(1 + r^2 / sigma^2)``,
solved by :func:`scipy.optimize.least_squares` (trust-region reflective, robust loss): a
well-tested solver rather than a Levenberg-Marquardt of our own.
"""

from __future__ import annotations

import numpy as np

from ..checks import check_int, check_pos_num
from ..errors import ConfigError
from .se3 import so3_exp

__all__ = ["refine_essential", "robust_sampson_cost"]

_SIGMA = np.diag([1.0, 1.0, 0.0])
#: Relative step of the forward differences (scipy's default for ``jac="2-point"``).
_FD_STEP = float(np.finfo(np.float64).eps) ** 0.5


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
        max_evals: cap on residual evaluations (each iteration also evaluates a numerical
            Jacobian: 6 more).
        K1: ``(3, 3)`` intrinsics of image j (None: ``K``).

    Returns:
        ``(3, 3)`` essential matrix with singular values ``(1, 1, 0)``: the solver's minimum, or the
        projected input when that is no lower (the refinement never raises the cost).

    Raises:
        ConfigError: on shapes, weights or parameters out of range.
    """
    check_pos_num("refine_essential: sigma_px", sigma_px)
    check_int("refine_essential: max_evals", max_evals)
    E, h0, h1, Ki, sw = _inputs(E, x0, x1, K, w, K1)
    if len(h0) < 6:
        raise ConfigError(f"refine_essential: at least 6 correspondences expected, got {len(h0)}")
    U0, _, V0t = np.linalg.svd(E)
    U0, V0 = U0 * np.sign(np.linalg.det(U0)), V0t.T * np.sign(np.linalg.det(V0t))  # both in SO(3)
    E0 = U0 @ _SIGMA @ V0.T

    def fun(p: np.ndarray) -> np.ndarray:  # (6,) -> (N,), or (k, 6) -> (k, N)
        return _residuals(U0 @ so3_exp(p[..., :3]), V0 @ so3_exp(p[..., 3:]), h0, h1, Ki, sw)

    def jac(p: np.ndarray) -> np.ndarray:
        # scipy's "2-point" forward differences (same steps), the six columns in one batched call
        h = _FD_STEP * np.where(p >= 0, 1.0, -1.0) * np.maximum(1.0, np.abs(p))
        dx = (p + h) - p
        r = fun(np.vstack([p, p + np.diag(dx)]))
        return ((r[1:] - r[0]) / dx[:, None]).T

    r0 = fun(np.zeros(6))
    if not np.isfinite(r0).all():
        return E0
    from scipy.optimize import least_squares  # here: scipy.optimize takes half a second to import

    sol = least_squares(
        fun, np.zeros(6), jac=jac, loss="cauchy", f_scale=float(sigma_px), max_nfev=int(max_evals), x_scale=1.0
    )
    E1 = (U0 @ so3_exp(sol.x[:3])) @ _SIGMA @ (V0 @ so3_exp(sol.x[3:])).T
    if not np.isfinite(E1).all() or _cauchy_cost(fun(sol.x), sigma_px) >= _cauchy_cost(r0, sigma_px):
        return E0
    return E1
