"""Tests of the Stage-1 collapse check (epidiff.eval.collapse): measured-like held-out rows, no training."""

from __future__ import annotations

import numpy as np
import pytest

from epidiff.errors import ConfigError
from epidiff.eval.collapse import stage1_collapse, uniform_assignment_sampson_px2

# Held-out rows of notebook 02 on 19 real KITTI 06 pairs (240x320 network input, 50 matches kept).
SIFT = {
    "pairs": 19,
    "matches_per_pair": 1105.0,
    "inlier_ratio": 0.949,
    "median_gt_sampson_px2": 0.0226,
    "estimator_failures": 0,
    "median_flow_px": 15.65,
}
PURE_SAMPSON = {
    "pairs": 19,
    "matches_per_pair": 50.0,
    "inlier_ratio": 0.553,
    "median_gt_sampson_px2": 2.86,
    "estimator_failures": 3,
    "median_flow_px": 4.99,
}
SUPERVISED_SHORT = {
    "pairs": 19,
    "matches_per_pair": 50.0,
    "inlier_ratio": 0.510,
    "median_gt_sampson_px2": 3.27,
    "estimator_failures": 2,
    "median_flow_px": 6.38,
}  # depth-supervised, a short training
UNTRAINED = {
    "pairs": 19,
    "matches_per_pair": 35.4,
    "inlier_ratio": 0.333,
    "median_gt_sampson_px2": 1372.0,
    "estimator_failures": 3,
    "median_flow_px": 73.8,
}
UNIFORM_PX2 = 276.0
HEALTHY = {
    "pairs": 19,
    "matches_per_pair": 50.0,
    "inlier_ratio": 0.80,
    "median_gt_sampson_px2": 0.5,
    "estimator_failures": 0,
    "median_flow_px": 14.0,
}


def test_pure_sampson_collapse_is_flagged_with_the_remedy():
    msg = stage1_collapse(PURE_SAMPSON, SIFT, uniform_sampson_px2=UNIFORM_PX2, supervised_weight=0.0)
    assert msg is not None
    assert "median flow" in msg and "4.99" in msg and "15.7" in msg
    assert "supervised_weight: 1.0" in msg and "train_depth: sgbm" in msg


def test_healthy_rows_pass():
    assert stage1_collapse(SIFT, SIFT, uniform_sampson_px2=UNIFORM_PX2) is None
    assert stage1_collapse(HEALTHY, SIFT, uniform_sampson_px2=UNIFORM_PX2, supervised_weight=1.0) is None
    assert stage1_collapse(HEALTHY, SIFT, uniform_sampson_px2=UNIFORM_PX2, supervised_weight=0.0) is None


def test_supervised_run_gets_other_advice():
    msg = stage1_collapse(SUPERVISED_SHORT, SIFT, uniform_sampson_px2=UNIFORM_PX2, supervised_weight=1.0)
    assert msg is not None and "on already" in msg and "train longer" in msg
    assert "Set supervised_weight" not in msg


def test_no_better_than_uniform_assignment_is_flagged():
    msg = stage1_collapse(UNTRAINED, SIFT, uniform_sampson_px2=UNIFORM_PX2)
    assert msg is not None and "uniform assignment" in msg
    assert stage1_collapse(UNTRAINED, SIFT) is None  # flow and matches alone look fine


def test_few_matches_and_estimator_failures():
    row = {**HEALTHY, "matches_per_pair": 3.0}
    assert "matches per pair" in stage1_collapse(row)
    row = {**HEALTHY, "estimator_failures": 12}
    assert "12 of 19" in stage1_collapse(row)


def test_missing_or_nan_values_skip_their_checks():
    assert stage1_collapse({"median_flow_px": float("nan")}, SIFT) is None
    assert stage1_collapse(PURE_SAMPSON) is None  # no reference: no flow check
    assert stage1_collapse(PURE_SAMPSON, {"median_flow_px": None}) is None


def test_bad_arguments_raise():
    with pytest.raises(ConfigError):
        stage1_collapse([1, 2])  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        stage1_collapse(HEALTHY, SIFT, min_flow_ratio=2.0)


class _Seq:
    """Pure forward motion: the epipole is the principal point, the image centre."""

    image_size = (240, 320)
    K = np.array([[200.0, 0, 159.5], [0, 200.0, 119.5], [0, 0, 1]])

    def T_i_j(self, i, j):
        T = np.eye(4)
        T[2, 3] = float(j - i)
        return T


def test_uniform_assignment_sampson_forward_motion_is_zero():
    # every token's soft match is the image centre = the epipole: on every epipolar line
    assert uniform_assignment_sampson_px2(_Seq(), [(0, 1), (1, 2)], (10, 10)) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ConfigError):
        uniform_assignment_sampson_px2(_Seq(), [], (10, 10))


def test_slow_but_accurate_matches_are_not_a_collapse():
    """Rendered data give the true match: matches within a few pixels of it are right, whatever their flow."""
    from epidiff.eval.collapse import stage1_collapse

    row = {
        "matches_per_pair": 512.0,
        "median_flow_px": 4.18,
        "median_gt_sampson_px2": 0.13,
        "pairs": 10,
        "median_true_error_px": 1.15,
    }
    sift = {"median_flow_px": 11.4}
    assert stage1_collapse(row, sift, supervised_weight=1.0) is None
    wrong = dict(row, median_true_error_px=28.8)  # the same flow, far from the truth: the collapse
    assert "median flow" in stage1_collapse(wrong, sift, supervised_weight=1.0)
