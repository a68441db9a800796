"""Tests of the held-out matcher comparison (epidiff.eval.matcher_eval) on a tiny rendering."""

from __future__ import annotations

import numpy as np
import pytest

from epidiff.errors import ConfigError
from epidiff.eval.matcher_eval import consecutive_pairs, evaluate_matchers, true_positions
from epidiff.matchers.base import Correspondences
from helpers import tiny_kitti_sequence


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return tiny_kitti_sequence(tmp_path_factory.mktemp("kitti_me"))


class _DepthMatcher:
    """Matches a fixed grid to its exact position in the next frame (from the rendered depth);
    ``sky_only`` keeps the grid points farther than 100 m, ``all`` keeps every visible one."""

    def __init__(self, seq, mode: str) -> None:
        self.seq, self.mode, self.pair = seq, mode, (0, 1)

    def match(self, img0, img1):
        i, j = self.pair
        H, W = self.seq.image_size
        u, v = np.meshgrid(np.arange(4, W, 8.0), np.arange(4, H, 8.0))
        x0 = np.c_[u.ravel(), v.ravel()]
        depth = self.seq.load_depth(i)
        z = depth[x0[:, 1].astype(int), x0[:, 0].astype(int)]
        x1, ok = true_positions(x0, depth, self.seq.K, self.seq.T_i_j(i, j))
        keep = ok & ((z > 100) if self.mode == "sky_only" else np.ones_like(ok))
        return Correspondences(x0[keep], x1[keep], np.ones(int(keep.sum())))


def test_exact_matches_score_zero_and_far_fraction_counts_sky(seq):
    pairs = consecutive_pairs(seq, 1, 1)
    assert pairs == [(0, 1)]
    res = evaluate_matchers(
        [(seq, pairs, seq.load_depth)],
        {"all": _DepthMatcher(seq, "all"), "sky": _DepthMatcher(seq, "sky_only")},
        progress=False,
        warmup=False,
    )
    for name in ("all", "sky"):
        r = res[name]
        assert r["pairs"] == 1 and r["matches_per_pair"] > 10
        assert r["median_true_error_px"] < 1e-6 and r["precision_5px"] == 1.0
        assert r["median_gt_sampson_px2"] < 1e-10
    assert res["sky"]["far_fraction"] == 1.0
    depth = seq.load_depth(0)
    expect_far = np.mean(depth > 100)  # the grid samples the image evenly
    assert 0 < res["all"]["far_fraction"] < 1 and abs(res["all"]["far_fraction"] - expect_far) < 0.15
    # sky matches move by the rotation only: far less flow than the whole-image matches
    assert res["sky"]["median_flow_px"] < res["all"]["median_flow_px"]


def test_bad_inputs_are_named(seq):
    with pytest.raises(ConfigError, match="no pair"):
        evaluate_matchers([(seq, [])], {"all": _DepthMatcher(seq, "all")})
    with pytest.raises(ConfigError, match="matchers"):
        evaluate_matchers([(seq, [(0, 1)])], {})


def test_refinement_summary_closed_form():
    from epidiff.eval.refine_eval import summarise_refinement

    rows = [
        {"initial_sampson_px2": 4.0, "refined_sampson_px2": 2.0, "initial_median_px2": 1.0, "refined_median_px2": 0.5},
        {"initial_sampson_px2": 2.0, "refined_sampson_px2": 3.0, "initial_median_px2": 1.0, "refined_median_px2": 1.5},
        {
            "initial_sampson_px2": float("nan"),
            "refined_sampson_px2": 1.0,
            "initial_median_px2": 9.0,
            "refined_median_px2": 9.0,
        },
    ]
    s = summarise_refinement(rows)
    assert s["pairs"] == 2 and s["pairs_improved"] == 1
    assert s["mean_initial_sampson_px2"] == 3.0 and s["mean_refined_sampson_px2"] == 2.5
    assert s["reduction_pct"] == pytest.approx(100 / 6)
    assert s["median_initial_sampson_px2"] == 1.0 and s["median_refined_sampson_px2"] == 1.0
    assert s["median_reduction_pct"] == 0.0
