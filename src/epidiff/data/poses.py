"""Trajectory files: KITTI (12 numbers per line) and TUM (``t tx ty tz qx qy qz qw``).

Both writers are atomic and print every number with ``repr`` (the shortest text that reads
back to the same float64), so a written file round-trips exactly and ``evo_ape kitti`` /
``evo_ape tum`` read it (docs/CONVENTIONS.md). One reader and one writer per format (evo style); the
KITTI reader is the dataset reader's, :func:`epidiff.data.kitti.read_kitti_poses`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from epidiff.data.kitti import read_kitti_poses
from epidiff.data.reading import numeric_rows
from epidiff.errors import ConfigError, DatasetError
from epidiff.geometry.se3 import R_to_quat_xyzw, quat_xyzw_to_R
from epidiff.io.atomic_files import atomic_write

__all__ = ["write_kitti_poses", "read_kitti_poses", "write_tum_poses", "read_tum_poses"]

_ROTATION_TOL = 1e-3


def _check_T(T_w_c: np.ndarray) -> np.ndarray:
    T = np.asarray(T_w_c, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ConfigError(f"T_w_c: expected (N, 4, 4) poses with N >= 1, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        bad = int(np.flatnonzero(~np.isfinite(T).all(axis=(1, 2)))[0])
        raise ConfigError(f"T_w_c: pose {bad} has non-finite values")
    if not np.allclose(T[:, 3, :], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ConfigError("T_w_c: expected homogeneous poses with bottom row [0, 0, 0, 1]")
    return T


def _fmt(values: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in values)


def write_kitti_poses(path: str | os.PathLike[str], T_w_c: np.ndarray) -> None:
    """Write poses in KITTI format: per line the row-major 3x4 top of ``T_w_c``.

    Args:
        path: output file (written atomically).
        T_w_c: ``(N, 4, 4)`` camera-to-world poses, metres.
    """
    T = _check_T(T_w_c)
    with atomic_write(path, "w") as fh:
        for Tk in T:
            fh.write(_fmt(Tk[:3, :].reshape(12)) + "\n")


def write_tum_poses(path: str | os.PathLike[str], times: np.ndarray, T_w_c: np.ndarray) -> None:
    """Write poses in TUM format: ``t tx ty tz qx qy qz qw`` per line.

    Args:
        path: output file (written atomically).
        times: ``(N,)`` timestamps in seconds.
        T_w_c: ``(N, 4, 4)`` camera-to-world poses, metres. The rotation blocks must be
            rotations to 1e-3 (KITTI's printed poses, and products of many of them, are only
            orthonormal to ~1e-7 .. 1e-4); each is projected to the nearest rotation first.
    """
    T = _check_T(T_w_c)
    t = np.asarray(times, dtype=np.float64)
    if t.shape != (len(T),) or not np.all(np.isfinite(t)):
        raise ConfigError(f"times: expected ({len(T)},) finite seconds, got shape {t.shape}")
    R = T[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    if np.any(err > _ROTATION_TOL) or np.any(np.linalg.det(R) <= 0):
        bad = int(np.argmax((err > _ROTATION_TOL) | (np.linalg.det(R) <= 0)))
        raise ConfigError(
            f"T_w_c: rotation blocks must be proper rotations (|R^T R - I| <= {_ROTATION_TOL}, det > 0); "
            f"pose {bad} has |R^T R - I| = {err[bad]:.3g}"
        )
    q = R_to_quat_xyzw(R)
    with atomic_write(path, "w") as fh:
        for tk, Tk, qk in zip(t, T, q):
            fh.write(_fmt(np.concatenate([[tk], Tk[:3, 3], qk])) + "\n")


def read_tum_poses(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory (``#`` comments allowed) -> ``(times (N,), T_w_c (N, 4, 4))``.

    Raises:
        DatasetError: missing file, no poses, or a line without 8 numbers (or with a non-numeric one).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: TUM trajectory file not found (expected 't tx ty tz qx qy qz qw' lines)")
    rows = numeric_rows(path, 8, "8 (t tx ty tz qx qy qz qw)", comments=True)
    if not rows:
        raise DatasetError(f"{path}: no poses found")
    M = np.asarray(rows)
    T = np.tile(np.eye(4), (len(M), 1, 1))
    T[:, :3, :3] = quat_xyzw_to_R(M[:, 4:8])
    T[:, :3, 3] = M[:, 1:4]
    return M[:, 0].copy(), T
