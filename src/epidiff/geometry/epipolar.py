"""Two-view epipolar geometry for numpy arrays and torch tensors alike.

Conventions (docs/CONVENTIONS.md): ``x0`` are points of image i, ``x1`` of image j, ``(R, t)`` is the
point transform i -> j (``X_j = R X_i + t``), ``E = [t]x R`` and ``x1^T E x0 = 0`` for normalized
homogeneous points, ``F = K1^-T E K0^-1`` so that ``x1^T F x0 = 0`` in pixels.

Every public function accepts ``np.ndarray`` or ``torch.Tensor``: when any argument is a tensor
the computation runs in torch (numpy arguments are moved to that tensor's device and dtype) and a
tensor comes back, differentiable; otherwise numpy in, numpy out. Leading dimensions broadcast.
Torch computations are exact under ``torch.autocast``: they run with autocast off
(:func:`epidiff.geometry.precision.exact_geometry`) and float16 / bfloat16 tensors are computed
in float32, so a result inside an autocast region equals the one outside it.
"""

from __future__ import annotations

from typing import Any, Sequence, Union

import numpy as np
import torch

from ..errors import ConfigError
from .precision import REDUCED_DTYPES, exact_geometry

Array = Union[np.ndarray, torch.Tensor]

#: Added to the denominators of the Sampson distance and of the line projection, which are
#: computed with ``Fm`` scaled to unit Frobenius norm (both quantities are invariant to the
#: scale of ``Fm``), so the guard is relative and only matters for degenerate lines (a ~ b ~ 0).
DEFAULT_EPS = 1e-15


# ----------------------------------------------------------------------------- backend helpers
def _common(*xs: Any) -> list[Any]:
    """Bring the arguments to one backend and one floating dtype (``None`` passes through).

    Tensors: the promoted dtype of the tensor arguments, float64 for integer ones, float32 for
    float16 / bfloat16 ones (geometry never runs in reduced precision)."""
    tensors = [x for x in xs if isinstance(x, torch.Tensor)]
    if tensors:
        dtype = tensors[0].dtype
        for t in tensors[1:]:
            dtype = torch.promote_types(dtype, t.dtype)
        if not dtype.is_floating_point:
            dtype = torch.float64
        elif dtype in REDUCED_DTYPES:
            dtype = torch.float32
        device = tensors[0].device
        out = []
        for x in xs:
            if x is None:
                out.append(None)
            elif isinstance(x, torch.Tensor):
                out.append(x.to(device=device, dtype=dtype))
            else:
                out.append(torch.as_tensor(np.asarray(x), device=device, dtype=dtype))
        return out
    arrays = [None if x is None else np.asarray(x) for x in xs]
    dtype = np.result_type(*[a.dtype for a in arrays if a is not None], np.float32)
    return [None if a is None else a.astype(dtype, copy=False) for a in arrays]


def _is_torch(x: Any) -> bool:
    return isinstance(x, torch.Tensor)


def _mT(x: Array) -> Array:
    """Swap the last two axes."""
    return x.transpose(-1, -2) if _is_torch(x) else np.swapaxes(x, -1, -2)


def _cat(xs: Sequence[Array], axis: int) -> Array:
    return torch.cat(list(xs), dim=axis) if _is_torch(xs[0]) else np.concatenate(xs, axis=axis)


def _stack(xs: Sequence[Array], axis: int) -> Array:
    return torch.stack(list(xs), dim=axis) if _is_torch(xs[0]) else np.stack(xs, axis=axis)


def _inv(x: Array) -> Array:
    return torch.linalg.inv(x) if _is_torch(x) else np.linalg.inv(x)


def _ones_like(x: Array) -> Array:
    return torch.ones_like(x) if _is_torch(x) else np.ones_like(x)


def _zeros_like(x: Array) -> Array:
    return torch.zeros_like(x) if _is_torch(x) else np.zeros_like(x)


def _sqrt(x: Array) -> Array:
    return torch.sqrt(x) if _is_torch(x) else np.sqrt(x)


def _clamp_min(x: Array, lo: float) -> Array:
    return torch.clamp(x, min=lo) if _is_torch(x) else np.maximum(x, lo)


def _shape(x: Any) -> tuple[int, ...]:
    return tuple(x.shape)


def _check_points(fn: str, name: str, x: Array, dim: int = 2) -> None:
    if x.ndim < 2 or x.shape[-1] != dim:
        raise ConfigError(f"{fn}: {name} must have shape (*, N, {dim}), got {_shape(x)}")


def _check_mat(fn: str, name: str, m: Array, rows: int = 3, cols: int = 3) -> None:
    if m.ndim < 2 or m.shape[-2:] != (rows, cols):
        raise ConfigError(f"{fn}: {name} must have shape (*, {rows}, {cols}), got {_shape(m)}")


def _check_same_n(fn: str, x0: Array, x1: Array) -> None:
    if x0.shape[-2] != x1.shape[-2]:
        raise ConfigError(f"{fn}: x0 and x1 must hold the same number of points N, got {_shape(x0)} and {_shape(x1)}")


def _check_pair(fn: str, x0: Array, x1: Array, names: tuple[str, str] = ("x0", "x1")) -> None:
    """Two point sets ``(*, N, 2)`` with the same N (``names``: the arguments, for messages)."""
    _check_points(fn, names[0], x0)
    _check_points(fn, names[1], x1)
    _check_same_n(fn, x0, x1)


def _unit_frobenius(m: Array) -> Array:
    """``m / ||m||_F`` over the last two axes (zero matrices stay zero)."""
    norm = _sqrt((m * m).sum(-1).sum(-1))
    tiny = float(torch.finfo(m.dtype).tiny) if _is_torch(m) else float(np.finfo(m.dtype).tiny)
    return m / _clamp_min(norm, tiny)[..., None, None]


# ----------------------------------------------------------------------------- public functions
@exact_geometry()
def to_homogeneous(x: Array) -> Array:
    """Append a coordinate 1: ``(*, D) -> (*, D + 1)``."""
    (x,) = _common(x)
    if x.ndim < 1:
        raise ConfigError(f"to_homogeneous: x must have at least one dimension, got shape {_shape(x)}")
    return _cat([x, _ones_like(x[..., :1])], -1)


@exact_geometry()
def skew(t: Array) -> Array:
    """Cross-product matrix ``[t]x`` with ``[t]x b = t x b`` (H&Z A4.5): ``(*, 3) -> (*, 3, 3)``."""
    (t,) = _common(t)
    if t.ndim < 1 or t.shape[-1] != 3:
        raise ConfigError(f"skew: t must have shape (*, 3), got {_shape(t)}")
    t1, t2, t3 = t[..., 0], t[..., 1], t[..., 2]
    z = _zeros_like(t1)
    rows = [_stack([z, -t3, t2], -1), _stack([t3, z, -t1], -1), _stack([-t2, t1, z], -1)]
    return _stack(rows, -2)


@exact_geometry()
def essential_from_Rt(R: Array, t: Array) -> Array:
    """Essential matrix ``E = [t]x R`` (paper Sec. III-E; H&Z eq. 9.12).

    Args:
        R: ``(*, 3, 3)`` rotation of the point transform i -> j (``X_j = R X_i + t``).
        t: ``(*, 3)`` translation of the same transform (any scale).

    Returns:
        ``(*, 3, 3)`` with ``x1^T E x0 = 0`` for normalized homogeneous points.
    """
    R, t = _common(R, t)
    _check_mat("essential_from_Rt", "R", R)
    return skew(t) @ R


@exact_geometry()
def fundamental_from_essential(E: Array, K0: Array, K1: Array | None = None) -> Array:
    """Fundamental matrix ``F = K1^-T E K0^-1`` (H&Z eq. 9.12; ``F = K^-T E K^-1`` of docs/CONVENTIONS.md if K1 = K0).

    Args:
        E: ``(*, 3, 3)`` essential matrix.
        K0: ``(*, 3, 3)`` intrinsics of image i (pixels).
        K1: ``(*, 3, 3)`` intrinsics of image j; ``None`` means ``K0``.

    Returns:
        ``(*, 3, 3)`` with ``x1^T F x0 = 0`` for homogeneous pixel points.
    """
    E, K0, K1 = _common(E, K0, K1)
    K1 = K0 if K1 is None else K1
    for name, m in (("E", E), ("K0", K0), ("K1", K1)):
        _check_mat("fundamental_from_essential", name, m)
    return _mT(_inv(K1)) @ E @ _inv(K0)


def fundamental_from_motion(T_i_j: np.ndarray, K0: np.ndarray, K1: np.ndarray | None = None) -> np.ndarray:
    """Ground-truth ``F = K1^-T [t]x R K0^-1`` of a camera motion (numpy, float64).

    Args:
        T_i_j: ``(4, 4)`` pose of camera j in the frame of camera i (``StereoSequence.T_i_j``);
            ``(R, t)`` is its inverse, the point transform ``X_j = R X_i + t`` (docs/CONVENTIONS.md).
        K0, K1: ``(3, 3)`` intrinsics of images i and j (``K1`` None: ``K0``).

    Returns:
        ``(3, 3)`` with ``x_j^T F x_i = 0``.
    """
    from .se3 import point_transform

    R, t = point_transform(np.asarray(T_i_j, np.float64))
    return fundamental_from_essential(essential_from_Rt(R, t), np.asarray(K0, np.float64), K1)


@exact_geometry()
def normalize_with_K(x: Array, K: Array) -> Array:
    """Pixel points to normalized camera coordinates, ``K^-1 [u, v, 1]^T`` dehomogenised.

    Args:
        x: ``(*, N, 2)`` pixels.
        K: ``(*, 3, 3)`` intrinsics.

    Returns:
        ``(*, N, 2)`` normalized coordinates (z = 1 plane of the camera).
    """
    x, K = _common(x, K)
    _check_points("normalize_with_K", "x", x)
    _check_mat("normalize_with_K", "K", K)
    xn = to_homogeneous(x) @ _mT(_inv(K))
    return xn[..., :2] / xn[..., 2:3]


def _epipolar_inputs(fn: str, x0: Array, x1: Array, Fm: Array) -> tuple[Array, Array, Array, Array, Array]:
    """``x0, x1, Fm`` on one backend and checked, then ``(x0, x1, Fm / |Fm|_F, x0 homogeneous, x1 homogeneous)``."""
    x0, x1, Fm = _common(x0, x1, Fm)
    _check_pair(fn, x0, x1)
    _check_mat(fn, "Fm", Fm)
    return x0, x1, _unit_frobenius(Fm), to_homogeneous(x0), to_homogeneous(x1)


@exact_geometry()
def sampson_terms(x0: Array, x1: Array, Fm: Array) -> tuple[Array, Array]:
    """Numerator and denominator of :func:`sampson_distance`, with ``Fm`` scaled to unit Frobenius norm.

    Returns:
        ``(r^2, g)``, each ``(*, N)``: the squared algebraic residual ``(x1^T F x0)^2`` and its squared
        gradient ``(F x0)_1^2 + (F x0)_2^2 + (F^T x1)_1^2 + (F^T x1)_2^2`` (the weight ``1 / g`` turns
        the algebraic error into the Sampson error, H&Z Sec. 11.4.3).
    """
    x0, x1, Fn, x0h, x1h = _epipolar_inputs("sampson_distance", x0, x1, Fm)
    Fx0 = x0h @ _mT(Fn)  # rows (F x0)^T, (*, N, 3)
    Ftx1 = x1h @ Fn  # rows (F^T x1)^T
    num = (x1h * Fx0).sum(-1) ** 2
    den = Fx0[..., 0] ** 2 + Fx0[..., 1] ** 2 + Ftx1[..., 0] ** 2 + Ftx1[..., 1] ** 2
    return num, den


@exact_geometry()
def sampson_distance(x0: Array, x1: Array, Fm: Array, eps: float = DEFAULT_EPS) -> Array:
    """Squared Sampson distance of correspondences (paper Sec. III, ``d_S``; H&Z eq. 11.9).

    ``d = (x1^T F x0)^2 / ((F x0)_1^2 + (F x0)_2^2 + (F^T x1)_1^2 + (F^T x1)_2^2)``

    The value is invariant to the scale of ``Fm``; it is evaluated with ``Fm`` scaled to unit
    Frobenius norm and ``eps`` added to the denominator only (numerator untouched), so an exact
    correspondence scores exactly 0 and a degenerate line (both ``a = b = 0``) stays finite.
    The same convention as ``kornia.geometry.epipolar.sampson_epipolar_distance(pts1, pts2, Fm)``
    with ``pts1 = x0`` (first image) and ``pts2 = x1`` (second image).

    Args:
        x0: ``(*, N, 2)`` points of image i (pixels for a pixel F).
        x1: ``(*, N, 2)`` points of image j.
        Fm: ``(*, 3, 3)`` with ``x1^T Fm x0 = 0``.
        eps: guard added to the denominator (relative to a unit-norm ``Fm``).

    Returns:
        ``(*, N)`` squared distances in the squared units of the points (px^2 for pixels).
    """
    num, den = sampson_terms(x0, x1, Fm)
    return num / (den + eps)


@exact_geometry()
def epipolar_line_projection(x0: Array, x1: Array, Fm: Array, eps: float = DEFAULT_EPS) -> tuple[Array, Array]:
    """Pseudo ground truth: each keypoint projected onto its ground-truth epipolar line (Sec. III-E).

    ``l1 = F x0``, ``x1_gt = x1 - (l1^T x1) / (l1x^2 + l1y^2) [l1x, l1y]``;
    ``l0 = F^T x1``, ``x0_gt = x0 - (l0^T x0) / (l0x^2 + l0y^2) [l0x, l0y]``
    (homogeneous ``x`` with w = 1; the paper's two equations, nothing else). Each point moves
    orthogonally onto the line of the *other, unmoved* point, so ``x1_gt`` lies exactly on
    ``F x0`` and ``x0_gt`` on ``F^T x1``: the pairs ``(x0, x1_gt)`` and ``(x0_gt, x1)`` are
    epipolar-consistent. The pair ``(x0_gt, x1_gt)`` is NOT: moving both points at once flips
    the sign of the algebraic residual ``x1^T F x0`` to first order (its Sampson distance stays
    about the same). Computed with unit-norm ``Fm`` and ``eps`` in the denominators (the result
    does not depend on the scale of ``Fm``).

    Args:
        x0: ``(*, N, 2)`` matched points of image i.
        x1: ``(*, N, 2)`` matched points of image j.
        Fm: ``(*, 3, 3)`` ground-truth fundamental matrix, ``x1^T Fm x0 = 0``.
        eps: guard added to the denominators.

    Returns:
        ``(x0_gt, x1_gt)``, each ``(*, N, 2)`` in the units of the inputs.
    """
    x0, x1, Fn, x0h, x1h = _epipolar_inputs("epipolar_line_projection", x0, x1, Fm)
    l1 = x0h @ _mT(Fn)  # (*, N, 3): F x0, lines in image j
    l0 = x1h @ Fn  # F^T x1, lines in image i
    r1 = (l1 * x1h).sum(-1) / (l1[..., 0] ** 2 + l1[..., 1] ** 2 + eps)
    r0 = (l0 * x0h).sum(-1) / (l0[..., 0] ** 2 + l0[..., 1] ** 2 + eps)
    x1_gt = x1 - r1[..., None] * l1[..., :2]
    x0_gt = x0 - r0[..., None] * l0[..., :2]
    return x0_gt, x1_gt
