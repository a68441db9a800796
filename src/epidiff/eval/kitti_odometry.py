"""The official KITTI odometry metrics: t_rel (%) and r_rel (deg / 100 m) over 100-800 m segments.

Follows the KITTI odometry devkit (``evaluate_odometry.cpp``): for every 10th first frame and
each segment length L in 100, 200, ..., 800 m, the last frame is the first one whose path
distance from the first exceeds L; the segment error is ``inv(dT_est) @ dT_gt`` with
``dT = inv(T[first]) @ T[last]``; t_rel averages ``|t_err| / L``, r_rel averages
``angle(R_err) / L``. Sequences shorter than 100 m have no segment and give ``None``.
"""

from __future__ import annotations

import numpy as np

from .results import R_REL, T_REL

LENGTHS_M = (100, 200, 300, 400, 500, 600, 700, 800)
STEP_FRAMES = 10


def trajectory_distances(T_w_c: np.ndarray) -> np.ndarray:
    """Cumulative path length (m) of the camera centres, ``(N,)``, starting at 0."""
    p = np.asarray(T_w_c, float)[:, :3, 3]
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]


def segment_errors(T_gt: np.ndarray, T_est: np.ndarray, lengths=LENGTHS_M, step: int = STEP_FRAMES) -> np.ndarray:
    """Per-segment errors, rows ``(first, r_err_rad_per_m, t_err_per_m, length_m)``.

    Args:
        T_gt, T_est: ``(N, 4, 4)`` camera-to-world poses of the same frames.
    """
    T_gt = np.asarray(T_gt, float)
    T_est = np.asarray(T_est, float)
    if T_gt.shape != T_est.shape or T_gt.ndim != 3 or T_gt.shape[1:] != (4, 4):
        raise ValueError(f"segment_errors: expected two (N, 4, 4) trajectories, got {T_gt.shape} and {T_est.shape}")
    dist = trajectory_distances(T_gt)
    rows = []
    for first in range(0, len(T_gt), step):
        for L in lengths:
            last = int(np.searchsorted(dist, dist[first] + L, side="right"))
            if last >= len(T_gt):
                continue
            d_gt = np.linalg.inv(T_gt[first]) @ T_gt[last]
            d_est = np.linalg.inv(T_est[first]) @ T_est[last]
            err = np.linalg.inv(d_est) @ d_gt
            cos = np.clip(0.5 * (np.trace(err[:3, :3]) - 1.0), -1.0, 1.0)
            rows.append((first, np.arccos(cos) / L, np.linalg.norm(err[:3, 3]) / L, L))
    return np.array(rows, float).reshape(-1, 4)


def kitti_relative_metrics(T_gt: np.ndarray, T_est: np.ndarray) -> dict[str, float | int | None]:
    """The KITTI drifts :data:`~epidiff.eval.results.T_REL` and :data:`~epidiff.eval.results.R_REL`
    (by key) and ``"segments"``; ``None`` values when the path is < 100 m."""
    err = segment_errors(T_gt, T_est)
    if len(err) == 0:
        return {T_REL.key: None, R_REL.key: None, "segments": 0}
    return {
        T_REL.key: float(100.0 * err[:, 2].mean()),
        R_REL.key: float(np.degrees(err[:, 1].mean()) * 100.0),
        "segments": int(len(err)),
    }
