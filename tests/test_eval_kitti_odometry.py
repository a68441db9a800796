"""KITTI devkit segment metrics against closed forms."""

import numpy as np
import pytest

from epidiff.eval.kitti_odometry import kitti_relative_metrics, segment_errors, trajectory_distances
from epidiff.geometry.se3 import so3_exp


def _straight(n: int, step: float) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = step * np.arange(n)
    return T


def test_exact_trajectory_has_zero_error():
    T = _straight(300, 1.0)
    m = kitti_relative_metrics(T, T.copy())
    assert m["segments"] > 0 and m["t_rel_pct"] == pytest.approx(0.0) and m["r_rel_deg_per_100m"] == pytest.approx(0.0)


def test_scale_error_gives_its_percentage():
    gt = _straight(300, 1.0)
    est = gt.copy()
    est[:, :3, 3] *= 1.02  # 2 % too long: every segment's translation error is 2 % of its length
    m = kitti_relative_metrics(gt, est)
    # devkit rule: the segment ends at the first frame whose distance EXCEEDS L, here L + 1 m
    segs = [(f, L) for f in range(0, 300, 10) for L in range(100, 900, 100) if f + L + 1 < 300]
    expected = np.mean([2.0 * (L + 1) / L for _, L in segs])
    assert m["segments"] == len(segs)
    assert m["t_rel_pct"] == pytest.approx(expected, rel=1e-9)


def test_constant_rotation_drift():
    """Each frame adds a yaw of a degrees to the estimate: a segment spanning L + 1 frames has an
    angular error of (L + 1) * a degrees."""
    n, a = 300, 0.01
    gt = _straight(n, 1.0)
    est = np.tile(np.eye(4), (n, 1, 1))
    step = np.eye(4)
    step[:3, :3] = so3_exp(np.array([0.0, np.radians(a), 0.0]))
    step[2, 3] = 1.0
    for k in range(1, n):
        est[k] = est[k - 1] @ step
    m = kitti_relative_metrics(gt, est)
    segs = [(f, L) for f in range(0, n, 10) for L in range(100, 900, 100) if f + L + 1 < n]
    expected = np.mean([100 * a * (L + 1) / L for _, L in segs])  # L + 1 frames of drift per segment
    assert m["r_rel_deg_per_100m"] == pytest.approx(expected, rel=1e-6)


def test_short_path_has_no_segment():
    assert kitti_relative_metrics(_straight(50, 1.0), _straight(50, 1.0))["t_rel_pct"] is None
    assert trajectory_distances(_straight(3, 2.0)).tolist() == [0.0, 2.0, 4.0]
    assert segment_errors(_straight(50, 1.0), _straight(50, 1.0)).shape == (0, 4)
