"""Rigid transforms in numpy, batched over leading dimensions (docs/CONVENTIONS.md).

``T_w_c`` is camera-to-world (4x4). The relative pose of a pair is ``T_i_j = inv(T_w_ci) @ T_w_cj``
(camera j in camera i); the point transform i -> j is ``(R, t) = inv(T_i_j)``, ``X_j = R X_i + t``.
Quaternions are ``(qx, qy, qz, qw)`` (scipy / TartanAir / TUM order), unit norm.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError


def _as_mats(fn: str, name: str, x: np.ndarray, n: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 2 or x.shape[-2:] != (n, n):
        raise ConfigError(f"{fn}: {name} must have shape (*, {n}, {n}), got {x.shape}")
    return x


def _as_vecs(fn: str, name: str, x: np.ndarray, n: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 1 or x.shape[-1] != n:
        raise ConfigError(f"{fn}: {name} must have shape (*, {n}), got {x.shape}")
    return x


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous transform ``[[R, t], [0, 1]]``: ``(*, 3, 3), (*, 3) -> (*, 4, 4)`` float64."""
    R = _as_mats("make_T", "R", R, 3)
    t = _as_vecs("make_T", "t", t, 3)
    lead = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(lead + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms in closed form ``[[R^T, -R^T t], [0, 1]]``: ``(*, 4, 4)``."""
    T = _as_mats("invert_T", "T", T, 4)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_T(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def relative_pose(T_w_ci: np.ndarray, T_w_cj: np.ndarray) -> np.ndarray:
    """``T_i_j = inv(T_w_ci) @ T_w_cj``: camera j expressed in camera i, ``(*, 4, 4)``."""
    T_w_ci = _as_mats("relative_pose", "T_w_ci", T_w_ci, 4)
    T_w_cj = _as_mats("relative_pose", "T_w_cj", T_w_cj, 4)
    return invert_T(T_w_ci) @ T_w_cj


def point_transform(T_i_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Point transform i -> j of a relative pose: ``(R, t)`` of ``inv(T_i_j)``, ``X_j = R X_i + t``.

    Args:
        T_i_j: ``(*, 4, 4)`` relative pose (camera j in camera i).

    Returns:
        ``R (*, 3, 3)``, ``t (*, 3)`` (metres), as used in ``E = [t]x R``.
    """
    T = invert_T(_as_mats("point_transform", "T_i_j", T_i_j, 4))
    return T[..., :3, :3].copy(), T[..., :3, 3].copy()


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation in Frobenius norm (polar factor via SVD, det = +1): ``(*, 3, 3)``."""
    R = _as_mats("orthonormalize", "R", R, 3)
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle of ``R`` in degrees (log-map norm), ``(*, 3, 3) -> (*)``.

    ``R`` is orthonormalised first; the angle is ``atan2(||vee(R - R^T)|| / 2, (tr R - 1) / 2)``,
    which equals ``arccos((tr R - 1) / 2)`` but keeps full precision near 0 and 180 degrees
    (arccos loses half the digits near 0). Used for RRE (docs/CONVENTIONS.md) with ``R_est^T R_gt``.
    """
    R = orthonormalize(_as_mats("rotation_angle_deg", "R", R, 3))
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.linalg.norm(v, axis=-1) / 2.0
    return np.degrees(np.arctan2(s, c))


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula ``exp([w]x)`` for rotation vectors (radians): ``(*, 3) -> (*, 3, 3)``.

    Uses the Taylor series of ``sin(th)/th`` and ``(1 - cos th)/th^2`` below ``th = 1e-4``.
    """
    w = _as_vecs("so3_exp", "w", w, 3)
    th2 = (w * w).sum(-1)
    th = np.sqrt(th2)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    W[..., 1, 0], W[..., 2, 0], W[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def quat_xyzw_to_R(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions ``(qx, qy, qz, qw)`` (normalised first): ``(*, 4) -> (*, 3, 3)``."""
    q = _as_vecs("quat_xyzw_to_R", "q", q, 4)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise ConfigError("quat_xyzw_to_R: q contains a zero quaternion, expected unit (qx, qy, qz, qw)")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def R_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(qx, qy, qz, qw)`` with ``qw >= 0`` of rotations: ``(*, 3, 3) -> (*, 4)``.

    Shepperd's method: of the four candidate formulas the one with the largest pivot
    (``1 + tr R`` or ``1 + 2 R_kk - tr R``) is used, which is stable for every rotation.
    """
    R = orthonormalize(_as_mats("R_to_quat_xyzw", "R", R, 3))
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    # Unnormalised candidates (each equals 4 * q_pivot * q); columns x, y, z, w.
    cand = np.stack(
        [
            np.stack([d21, d02, d10, 1 + tr], -1),
            np.stack([1 + 2 * m00 - tr, s01, s02, d21], -1),
            np.stack([s01, 1 + 2 * m11 - tr, s12, d02], -1),
            np.stack([s02, s12, 1 + 2 * m22 - tr, d10], -1),
        ],
        -2,
    )  # (*, 4, 4)
    pivots = np.stack([1 + tr, 1 + 2 * m00 - tr, 1 + 2 * m11 - tr, 1 + 2 * m22 - tr], -1)
    k = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)
