"""Minimal and least-squares two-view solvers (paper Sec. III "Minimal Solvers"; H&Z ch. 9, 11, 12).

All solves run in float64 (docs/CONVENTIONS.md); torch inputs of another dtype are promoted and the
result cast back. Functions accept numpy or torch (see ``epipolar``); the torch path is batched
and differentiable, its SVDs going through :func:`safe_svd`, whose backward guards the
``1 / (s_j^2 - s_i^2)`` terms. Every solve runs with autocast off
(:func:`epidiff.geometry.precision.exact_geometry`), so it is exact inside a mixed-precision
region too. Conventions: ``x1^T E x0 = 0``, ``E = [t]x R``, ``X_j = R X_i + t``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..errors import ConfigError
from .epipolar import (
    Array,
    _check_mat,
    _check_pair,
    _check_points,
    _common,
    _is_torch,
    _mT,
    _sqrt,
    _stack,
    _unit_frobenius,
    normalize_with_K,
    to_homogeneous,
)
from .precision import exact_float, exact_geometry

#: Relative guard of the SVD backward: ``|s_j^2 - s_i^2|`` is clamped to at least
#: ``SVD_EPS * max(s^2)`` (sign kept), so near-repeated singular values give bounded gradients.
SVD_EPS = 1e-12


class _SafeSVD(torch.autograd.Function):
    """SVD of square matrices with a guarded backward (Townsend 2016, "Differentiating the SVD")."""

    @staticmethod
    def forward(ctx: Any, A: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        U, S, Vh = torch.linalg.svd(A, full_matrices=False)
        V = Vh.transpose(-1, -2)
        ctx.save_for_backward(U, S, V)
        ctx.eps = eps
        return U, S, V

    @staticmethod
    @exact_geometry()
    def backward(ctx: Any, gU: torch.Tensor, gS: torch.Tensor, gV: torch.Tensor) -> tuple[torch.Tensor, None]:
        U, S, V = ctx.saved_tensors
        s2 = S * S
        diff = s2[..., None, :] - s2[..., :, None]  # diff[i, j] = s_j^2 - s_i^2
        floor = ctx.eps * s2.amax(-1, keepdim=True)[..., None] + torch.finfo(S.dtype).tiny
        safe = torch.where(diff.abs() < floor, torch.where(diff < 0, -floor, floor), diff)
        n = S.shape[-1]
        off = 1.0 - torch.eye(n, dtype=S.dtype, device=S.device)
        Fij = off / safe
        UtgU = U.transpose(-1, -2) @ gU
        VtgV = V.transpose(-1, -2) @ gV
        J = Fij * (UtgU - UtgU.transpose(-1, -2))
        K = Fij * (VtgV - VtgV.transpose(-1, -2))
        inner = J * S[..., None, :] + S[..., :, None] * K + torch.diag_embed(gS)
        return U @ inner @ V.transpose(-1, -2), None


@exact_geometry()
def safe_svd(A: torch.Tensor, eps: float = SVD_EPS) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Differentiable SVD ``A = U diag(S) V^T`` of square matrices with a gradient-safe backward.

    The backward is the standard SVD derivative (Townsend 2016) with ``1 / (s_j^2 - s_i^2)``
    replaced by ``1 / max(|s_j^2 - s_i^2|, eps * max(s^2))`` (sign kept): gradients stay finite
    for repeated singular values, and are exact when they are separated. Only quantities that do
    not depend on the sign of singular-vector pairs (e.g. ``U f(S) V^T``) have well-defined
    gradients, as for any SVD.

    Args:
        A: ``(*, n, n)`` tensor.
        eps: relative guard of the squared-singular-value gaps.

    Returns:
        ``U (*, n, n)``, ``S (*, n)`` descending, ``V (*, n, n)`` (not ``V^T``).
    """
    if not isinstance(A, torch.Tensor):
        raise ConfigError(f"safe_svd: A must be a torch.Tensor, got {type(A).__name__}")
    if A.ndim < 2 or A.shape[-1] != A.shape[-2]:
        raise ConfigError(f"safe_svd: A must have shape (*, n, n), got {tuple(A.shape)}")
    return _SafeSVD.apply(exact_float(A), eps)


class _ProjectEssential(torch.autograd.Function):
    """``U diag(1, 1, 0) V^T`` with the SVD derivative simplified in closed form.

    With ``P = U^T G V`` the generic SVD backward reduces to ``grad = U X V^T`` where, for the
    top pair, ``X_01 = (P_01 - P_10) / (s_0 + s_1)`` (finite when ``s_0 = s_1``, the case of an
    input that is already essential, where the generic ``1 / (s_1^2 - s_0^2)`` form breaks down),
    and, for ``i < 2``, ``X_i2 = (s_2 P_2i + s_i P_i2) / (s_i^2 - s_2^2)``,
    ``X_2i = (s_i P_2i + s_2 P_i2) / (s_i^2 - s_2^2)`` (guarded as in :func:`safe_svd`).
    """

    @staticmethod
    def forward(ctx: Any, E: torch.Tensor, eps: float) -> torch.Tensor:
        U, S, Vh = torch.linalg.svd(E)
        V = Vh.transpose(-1, -2)
        ctx.save_for_backward(U, S, V)
        ctx.eps = eps
        return U[..., :, :2] @ Vh[..., :2, :]

    @staticmethod
    @exact_geometry()
    def backward(ctx: Any, G: torch.Tensor) -> tuple[torch.Tensor, None]:
        U, S, V = ctx.saved_tensors
        P = U.transpose(-1, -2) @ G @ V
        tiny = torch.finfo(S.dtype).tiny
        floor = ctx.eps * (S[..., 0] ** 2)[..., None] + tiny  # (*, 1)
        s0, s1, s2 = S[..., 0:1], S[..., 1:2], S[..., 2:3]
        X = torch.zeros_like(P)
        X[..., 0, 1] = (P[..., 0, 1] - P[..., 1, 0]) / torch.clamp(s0 + s1, min=tiny)[..., 0]
        X[..., 1, 0] = -X[..., 0, 1]
        for i, si in ((0, s0), (1, s1)):
            gap = torch.clamp(si * si - s2 * s2, min=0.0)
            gap = torch.maximum(gap, floor)[..., 0]
            X[..., i, 2] = (s2[..., 0] * P[..., 2, i] + si[..., 0] * P[..., i, 2]) / gap
            X[..., 2, i] = (si[..., 0] * P[..., 2, i] + s2[..., 0] * P[..., i, 2]) / gap
        return U @ X @ V.transpose(-1, -2), None


def _svd(A: Array) -> tuple[Array, Array, Array]:
    """``U, S, V`` (V not transposed) for either backend."""
    if _is_torch(A):
        return safe_svd(A)
    U, S, Vt = np.linalg.svd(A)
    return U, S, np.swapaxes(Vt, -1, -2)


def _f64(*xs: Any) -> tuple[list[Any], Any]:
    """Common backend in float64; also return the dtype to cast results back to (torch)."""
    xs = _common(*xs)
    ref = next(x for x in xs if x is not None)
    if _is_torch(ref):
        return [None if x is None else x.to(torch.float64) for x in xs], ref.dtype
    return [None if x is None else x.astype(np.float64, copy=False) for x in xs], np.float64


def _cast(x: Array, dtype: Any) -> Array:
    return x.to(dtype) if _is_torch(x) else x.astype(dtype, copy=False)


@exact_geometry()
def hartley_normalization(x: Array, w: Array | None = None) -> tuple[Array, Array]:
    """Weighted Hartley normalisation (H&Z Alg. 11.1 step (i), with weights).

    Translates the weighted centroid to the origin and scales so that the weighted mean
    distance to it is ``sqrt(2)``.

    Args:
        x: ``(*, N, 2)`` points.
        w: ``(*, N)`` non-negative weights (``None``: all ones).

    Returns:
        ``x_n (*, N, 2)`` and the similarity ``T (*, 3, 3)`` with ``x_n~ = T x~``.
    """
    x, w = _common(x, w)
    _check_points("hartley_normalization", "x", x)
    if w is None:
        w = x[..., 0] * 0 + 1
    elif w.shape[-1:] != x.shape[-2:-1]:
        raise ConfigError(f"hartley_normalization: w must have shape (*, N) = (*, {x.shape[-2]}), got {tuple(w.shape)}")
    tiny = 1e-30
    wsum = w.sum(-1)[..., None] + tiny  # (*, 1)
    c = (w[..., None] * x).sum(-2) / wsum  # (*, 2)
    d = x - c[..., None, :]
    dist = _sqrt((d * d).sum(-1) + tiny)
    s = np.sqrt(2.0) / ((w * dist).sum(-1)[..., None] / wsum + tiny)  # (*, 1)
    x_n = s[..., None] * d
    z = s[..., 0] * 0
    o = z + 1
    sc = s[..., 0]
    T = _stack([_stack([sc, z, -sc * c[..., 0]], -1), _stack([z, sc, -sc * c[..., 1]], -1), _stack([z, z, o], -1)], -2)
    return x_n, T


def _sign_fix(f: Array) -> Array:
    """Make the largest-magnitude entry of each ``(*, 9)`` null vector positive (determinism)."""
    if _is_torch(f):
        k = f.abs().argmax(-1, keepdim=True)
        return f * torch.sign(torch.gather(f, -1, k))
    k = np.abs(f).argmax(-1)[..., None]
    return f * np.sign(np.take_along_axis(f, k, -1))


def _eight_point_core(x0: Array, x1: Array, w: Array, rank2: bool) -> Array:
    """Weighted, Hartley-normalised linear solve of ``x1^T F x0 = 0``; unit-Frobenius result."""
    x0n, T0 = hartley_normalization(x0, w)
    x1n, T1 = hartley_normalization(x1, w)
    a0, a1 = to_homogeneous(x0n), to_homogeneous(x1n)
    A = (a1[..., :, :, None] * a0[..., :, None, :]).reshape(a0.shape[:-1] + (9,))  # a_{3r+c} = x1_r x0_c
    M = _mT(A) @ (A * w[..., None])  # (*, 9, 9) = A^T diag(w) A
    _, _, V = _svd(M)
    f = _sign_fix(V[..., :, 8])
    Fn = f.reshape(f.shape[:-1] + (3, 3))
    if rank2:
        U, S, V = _svd(Fn)
        Fn = (U[..., :, :2] * S[..., None, :2]) @ _mT(V[..., :, :2])
    return _unit_frobenius(_mT(T1) @ Fn @ T0)


@exact_geometry()
def weighted_eight_point(
    x0: Array, x1: Array, w: Array | None = None, K0: Array | None = None, K1: Array | None = None
) -> Array:
    """Weighted normalised 8-point algorithm (paper "8-Point Method"; H&Z Alg. 11.1), float64.

    Minimises ``sum_i w_i (x1_i^T F x0_i)^2`` over unit ``||F||`` after Hartley normalisation of
    each image's points with the same weights; the null vector comes from the SVD of the 9x9
    ``A^T diag(w) A``.

    Args:
        x0: ``(*, N, 2)`` points of image i, ``N >= 8`` (pixels if K given).
        x1: ``(*, N, 2)`` points of image j.
        w: ``(*, N)`` non-negative weights, at least 8 positive (``None``: all ones).
        K0: ``(*, 3, 3)`` intrinsics of image i; when given, points are normalised by it and an
            essential matrix is returned.
        K1: intrinsics of image j (``None``: ``K0``).

    Returns:
        ``(*, 3, 3)``: without K the rank-2 fundamental matrix (unit Frobenius norm); with K the
        essential matrix projected to singular values ``(1, 1, 0)``. Same kind as ``x0``.
    """
    (x0, x1, w, K0, K1), dtype = _f64(x0, x1, w, K0, K1)
    _check_pair("weighted_eight_point", x0, x1)
    if x0.shape[-2] < 8:
        raise ConfigError(f"weighted_eight_point: needs N >= 8 correspondences, got N = {x0.shape[-2]}")
    if w is None:
        w = x0[..., 0] * 0 + 1
    elif w.shape[-1:] != x0.shape[-2:-1]:
        raise ConfigError(f"weighted_eight_point: w must have shape (*, N) = (*, {x0.shape[-2]}), got {tuple(w.shape)}")
    if K1 is not None and K0 is None:
        raise ConfigError("weighted_eight_point: K1 given without K0")
    if K0 is None:
        return _cast(_eight_point_core(x0, x1, w, rank2=True), dtype)
    _check_mat("weighted_eight_point", "K0", K0)
    x0 = normalize_with_K(x0, K0)
    x1 = normalize_with_K(x1, K0 if K1 is None else K1)
    return _cast(project_to_essential(_eight_point_core(x0, x1, w, rank2=False)), dtype)


def weighted_eight_point_torch(
    x0: torch.Tensor,
    x1: torch.Tensor,
    w: torch.Tensor | None = None,
    K0: torch.Tensor | None = None,
    K1: torch.Tensor | None = None,
) -> torch.Tensor:
    """Batched differentiable :func:`weighted_eight_point`: ``x0, x1 (B, N, 2)``, ``w (B, N)`` -> ``(B, 3, 3)``."""
    if not isinstance(x0, torch.Tensor) or x0.ndim != 3:
        raise ConfigError(
            f"weighted_eight_point_torch: x0 must be a (B, N, 2) tensor, got {type(x0).__name__} "
            f"of shape {tuple(getattr(x0, 'shape', ()))}"
        )
    return weighted_eight_point(x0, x1, w, K0, K1)


@exact_geometry()
def project_to_essential(E: Array) -> Array:
    """Closest essential matrix in Frobenius norm up to scale: ``U diag(1, 1, 0) V^T`` (H&Z Thm 9.19).

    Args:
        E: ``(*, 3, 3)`` (any scale).

    Returns:
        ``(*, 3, 3)`` with singular values ``(1, 1, 0)``, same kind as ``E``. Torch: differentiable
        with the closed-form backward of ``_ProjectEssential``, exact also when ``E`` already has
        ``s_0 = s_1`` (the guarded generic :func:`safe_svd` backward would be biased there).
    """
    (E,), dtype = _f64(E)
    _check_mat("project_to_essential", "E", E)
    if _is_torch(E):
        return _ProjectEssential.apply(E, SVD_EPS).to(dtype)
    U, _, V = _svd(E)
    return _cast(U[..., :, :2] @ _mT(V[..., :, :2]), dtype)


def project_to_essential_torch(E: torch.Tensor) -> torch.Tensor:
    """Batched differentiable :func:`project_to_essential` for ``(B, 3, 3)`` tensors."""
    if not isinstance(E, torch.Tensor):
        raise ConfigError(f"project_to_essential_torch: E must be a torch.Tensor, got {type(E).__name__}")
    return project_to_essential(E)


@exact_geometry()
def decompose_essential(E: Array) -> tuple[Array, Array]:
    """The four ``(R, t)`` of an essential matrix (paper ``R = U W V^T, t = u3``; H&Z Result 9.19).

    Args:
        E: ``(*, 3, 3)``.

    Returns:
        ``Rs (*, 4, 3, 3)`` proper rotations and unit ``ts (*, 4, 3)``, in the order
        ``(R1, t), (R1, -t), (R2, t), (R2, -t)`` with ``R1 = U W V^T``, ``R2 = U W^T V^T``.
    """
    (E,), dtype = _f64(E)
    _check_mat("decompose_essential", "E", E)
    U, _, V = _svd(E)
    if _is_torch(E):
        U = U * torch.sign(torch.linalg.det(U))[..., None, None]
        V = V * torch.sign(torch.linalg.det(V))[..., None, None]
        W = E.new_tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    else:
        U = U * np.sign(np.linalg.det(U))[..., None, None]
        V = V * np.sign(np.linalg.det(V))[..., None, None]
        W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R1 = U @ W @ _mT(V)
    R2 = U @ _mT(W) @ _mT(V)
    t = U[..., :, 2]
    return _cast(_stack([R1, R1, R2, R2], -3), dtype), _cast(_stack([t, -t, t, -t], -2), dtype)


def _triangulate_h(P0: Array, P1: Array, x0: Array, x1: Array) -> Array:
    """Homogeneous DLT points ``(*, N, 4)`` (unit norm, sign arbitrary)."""
    rows = [
        x0[..., 0:1] * P0[..., None, 2, :] - P0[..., None, 0, :],
        x0[..., 1:2] * P0[..., None, 2, :] - P0[..., None, 1, :],
        x1[..., 0:1] * P1[..., None, 2, :] - P1[..., None, 0, :],
        x1[..., 1:2] * P1[..., None, 2, :] - P1[..., None, 1, :],
    ]
    A = _stack(rows, -2)  # (*, N, 4, 4)
    if _is_torch(A):
        return torch.linalg.svd(A)[2][..., 3, :]
    return np.linalg.svd(A)[2][..., 3, :]


@exact_geometry()
def triangulate(P0: Array, P1: Array, x0: Array, x1: Array) -> Array:
    """Linear (DLT) triangulation, H&Z Sec. 12.2, as ``cv2.triangulatePoints``.

    Args:
        P0: ``(*, 3, 4)`` camera matrix of image i (``[I | 0]`` for normalized points).
        P1: ``(*, 3, 4)`` camera matrix of image j.
        x0: ``(*, N, 2)`` points of image i in the coordinates ``P0`` maps to.
        x1: ``(*, N, 2)`` points of image j.

    Returns:
        ``(*, N, 3)`` Euclidean points (inf/NaN for points at infinity), frame of ``P``'s world.
    """
    (P0, P1, x0, x1), dtype = _f64(P0, P1, x0, x1)
    _check_mat("triangulate", "P0", P0, 3, 4)
    _check_mat("triangulate", "P1", P1, 3, 4)
    _check_pair("triangulate", x0, x1)
    Xh = _triangulate_h(P0, P1, x0, x1)
    return _cast(Xh[..., :3] / Xh[..., 3:4], dtype)


@exact_geometry()
def recover_pose(E: Array, x0n: Array, x1n: Array, max_depth: float = float("inf")) -> tuple[Array, Array, Any]:
    """Pose from an essential matrix by the chirality test (H&Z Sec. 9.6.3; as ``cv2.recoverPose``).

    Each of the four decompositions triangulates all correspondences (DLT); the one with the most
    points in front of both cameras (``0 < z < max_depth`` in camera i and in camera j) wins.

    Args:
        E: ``(*, 3, 3)`` essential matrix, ``x1n^T E x0n = 0``.
        x0n: ``(*, N, 2)`` normalized coordinates of image i (``K^-1 x``).
        x1n: ``(*, N, 2)`` normalized coordinates of image j.
        max_depth: far limit in units of the unit baseline (OpenCV uses 50).

    Returns:
        ``R (*, 3, 3)``, unit ``t (*, 3)`` with ``X_j = R X_i + t``, and the number of points in
        front (int for a single pair, else an int64 array / tensor of shape ``(*)``).
    """
    (E, x0n, x1n), dtype = _f64(E, x0n, x1n)
    _check_mat("recover_pose", "E", E)
    _check_pair("recover_pose", x0n, x1n, ("x0n", "x1n"))
    Rs, ts = decompose_essential(E)  # (*, 4, 3, 3), (*, 4, 3)
    tor = _is_torch(E)
    Rd, td = (Rs.detach(), ts.detach()) if tor else (Rs, ts)
    eye = torch.eye(3, 4, dtype=E.dtype, device=E.device) if tor else np.eye(3, 4)
    P1 = torch.cat([Rd, td[..., None]], -1) if tor else np.concatenate([Rd, td[..., None]], -1)
    xa, xb = (x0n.detach(), x1n.detach()) if tor else (x0n, x1n)
    Xh = _triangulate_h(eye + 0 * P1, P1, xa[..., None, :, :], xb[..., None, :, :])  # (*, 4, N, 4)
    X = Xh[..., :3] / Xh[..., 3:4]
    z0 = X[..., 2]
    z1 = (X @ _mT(Rd))[..., 2] + td[..., None, 2]
    good = (z0 > 0) & (z1 > 0) & (z0 < max_depth) & (z1 < max_depth)
    counts = good.sum(-1)  # (*, 4)
    if tor:
        k = counts.argmax(-1)
        R = torch.gather(Rs, -3, k[..., None, None, None].expand(k.shape + (1, 3, 3)))[..., 0, :, :]
        t = torch.gather(ts, -2, k[..., None, None].expand(k.shape + (1, 3)))[..., 0, :]
        n = torch.gather(counts, -1, k[..., None])[..., 0]
        return R.to(dtype), t.to(dtype), (int(n) if n.ndim == 0 else n)
    k = counts.argmax(-1)
    R = np.take_along_axis(Rs, k[..., None, None, None], -3)[..., 0, :, :]
    t = np.take_along_axis(ts, k[..., None, None], -2)[..., 0, :]
    n = np.take_along_axis(counts, k[..., None], -1)[..., 0]
    return R, t, (int(n) if np.ndim(n) == 0 else n.astype(np.int64))
