"""Correspondences, the matcher registry and the SIFT matcher (vs OpenCV BFMatcher, real KITTI)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import essential_from_Rt, fundamental_from_essential, sampson_distance
from epidiff.geometry.se3 import point_transform, relative_pose
from epidiff.matchers import (
    MATCHERS, Correspondences, SiftConfig, SiftMatcher, make_matcher, register_matcher,
)  # fmt: skip
from epidiff.matchers.sift import ratio_mutual_match


def textured_image(seed: int = 0, h: int = 240, w: int = 320) -> np.ndarray:
    """Blurred noise at several scales: a deterministic image full of SIFT blobs."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float64)
    for s in (2, 4, 8):
        img += cv2.GaussianBlur(rng.normal(0, 1, (h, w)), (0, 0), s) * s
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


def opencv_reference(d0: np.ndarray, d1: np.ndarray, ratio: float, mutual: bool) -> set[tuple[int, int]]:
    """Ratio test (+ mutual) with OpenCV's BFMatcher, the independent reference."""
    bf = cv2.BFMatcher(cv2.NORM_L2)
    back = {m.queryIdx: m.trainIdx for m in bf.match(d1, d0)}
    out = set()
    for a, b in bf.knnMatch(d0, d1, k=2):
        if a.distance < ratio * b.distance and (not mutual or back[a.trainIdx] == a.queryIdx):
            out.add((a.queryIdx, a.trainIdx))
    return out


class TestCorrespondences:
    def test_validation_len_subset(self):
        rng = np.random.default_rng(0)
        d0, d1 = rng.random((6, 8)), rng.random((6, 8))
        c = Correspondences(rng.random((6, 2)), rng.random((6, 2)), np.arange(6), d0, d1)
        assert len(c) == 6 and c.x0.dtype == np.float64 and c.scores.dtype == np.float64
        s = c.subset(c.scores > 2.5)
        assert len(s) == 3 and np.array_equal(s.x0, c.x0[3:]) and np.array_equal(s.desc1, c.desc1[3:])
        idx = c.subset(np.array([5, 0]))
        assert np.array_equal(idx.x1, c.x1[[5, 0]]) and np.array_equal(idx.scores, [5.0, 0.0])
        assert len(Correspondences.empty()) == 0
        with pytest.raises(ValueError, match=r"x0: expected shape \(N, 2\)"):
            Correspondences(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3))
        with pytest.raises(ValueError, match="x1"):
            Correspondences(np.zeros((3, 2)), np.zeros((4, 2)), np.zeros(3))
        with pytest.raises(ValueError, match="scores"):
            Correspondences(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(2))
        with pytest.raises(ValueError, match="finite"):
            Correspondences(np.full((3, 2), np.nan), np.zeros((3, 2)), np.zeros(3))
        with pytest.raises(ValueError, match="desc0"):
            Correspondences(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(3), d0[:2], d1[:3])
        with pytest.raises(ValueError, match="both"):
            Correspondences(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(3), np.zeros((3, 4)))
        with pytest.raises(ValueError, match="bool mask"):
            c.subset(np.ones(5, bool))
        with pytest.raises(ValueError, match="out of range"):
            c.subset(np.array([6]))


class TestRegistry:
    def test_make_matcher(self):
        assert MATCHERS["SIFT"] is SiftMatcher
        m = make_matcher("SIFT", ratio=0.7, n_features=500)
        assert isinstance(m, SiftMatcher) and m.name == "SIFT" and m.cfg.ratio == 0.7
        with pytest.raises(ConfigError, match=r"known matchers are \[.*'SIFT'"):
            make_matcher("ORB")
        with pytest.raises(ConfigError, match="nfeatures"):
            make_matcher("SIFT", nfeatures=10)
        with pytest.raises(ConfigError, match="ratio"):
            SiftConfig(ratio=1.5)

    def test_register_factory_function(self):
        @register_matcher("_test_dummy")
        def factory(offset: float = 0.0):
            return "built", offset

        try:
            assert make_matcher("_test_dummy", offset=2.0) == ("built", 2.0)
            with pytest.raises(ConfigError, match="already registered"):
                register_matcher("_test_dummy")(lambda: None)
        finally:
            MATCHERS.pop("_test_dummy")


class TestRatioMutualMatch:
    @pytest.mark.parametrize("mutual", [True, False])
    def test_equals_opencv_bfmatcher(self, mutual):
        rng = np.random.default_rng(3)
        d1 = rng.random((300, 32)).astype(np.float32)
        near = d1[:150] + 0.02 * rng.normal(size=(150, 32)).astype(np.float32)
        d0 = np.r_[near, rng.random((100, 32)).astype(np.float32)]
        i0, i1, r = ratio_mutual_match(d0, d1, 0.8, mutual, block_rows=64)  # several blocks
        assert set(zip(i0.tolist(), i1.tolist())) == opencv_reference(d0, d1, 0.8, mutual)
        assert np.all(r < 0.8) and len(i0) >= 140

    def test_degenerate_sizes(self):
        d = np.random.default_rng(0).random((5, 8)).astype(np.float32)
        assert len(ratio_mutual_match(d[:0], d, 0.8, True)[0]) == 0
        assert len(ratio_mutual_match(d, d[:1], 0.8, True)[0]) == 0
        with pytest.raises(ValueError, match="descriptors"):
            ratio_mutual_match(d, d[:, :4], 0.8, True)


class TestSiftMatcher:
    def test_known_shift_grey_and_rgb(self):
        img0 = textured_image(0)
        M = np.float32([[1, 0, 7.0], [0, 1, -4.0]])
        img1 = cv2.warpAffine(img0, M, (img0.shape[1], img0.shape[0]), borderMode=cv2.BORDER_REFLECT)
        m = SiftMatcher(SiftConfig(n_features=1000))
        c = m.match(img0, img1)
        assert len(c) > 100
        err = np.linalg.norm(c.x1 - c.x0 - [7.0, -4.0], axis=1)
        assert np.mean(err < 1.0) > 0.9
        assert np.all(np.diff(c.scores) <= 0) and np.all((c.scores >= 0) & (c.scores <= 1))
        rgb = m.match(np.dstack([img0] * 3), np.dstack([img1] * 3))
        assert np.array_equal(rgb.x0, c.x0) and np.array_equal(rgb.x1, c.x1)
        with pytest.raises(ValueError, match="uint8"):
            m.match(img0.astype(np.float32), img1)

    def test_features_match_opencv_pipeline(self):
        img0, img1 = textured_image(1), textured_image(1)[5:, 3:].copy()
        m = SiftMatcher(SiftConfig(n_features=800, return_descriptors=True))
        f0, f1 = m.detect(img0), m.detect(img1)
        sift = cv2.SIFT_create(nfeatures=800)
        k0, d0 = sift.detectAndCompute(img0, None)
        assert np.allclose(f0.kpts, [k.pt for k in k0]) and np.array_equal(f0.desc, d0)
        c = m.match_features(f0, f1)
        ref = opencv_reference(f0.desc, f1.desc, 0.8, True)
        assert len(c) == len(ref) > 50
        ref_xy = np.array(sorted(tuple(f0.kpts[i]) + tuple(f1.kpts[j]) for i, j in ref))
        got_xy = np.array(sorted(tuple(a) + tuple(b) for a, b in zip(c.x0, c.x1)))
        assert np.array_equal(ref_xy, got_xy)
        assert c.desc0.shape == (len(c), 128)
        assert np.median(np.linalg.norm(c.x0 - c.x1 - [3.0, 5.0], axis=1)) < 0.5

    def test_empty_image_gives_no_matches(self):
        flat = np.full((100, 120), 128, np.uint8)
        m = SiftMatcher()
        assert len(m.detect(flat)) == 0
        assert len(m.match(flat, textured_image(0))) == 0

    def test_a_sequence_detects_each_frame_once(self, monkeypatch):
        from epidiff.eval.pipeline import _match  # how the evaluation matches a sequence's pairs

        imgs = [textured_image(0)[:, k * 3 : k * 3 + 280].copy() for k in range(4)]
        m = SiftMatcher(SiftConfig(n_features=500))
        pairwise = [m.match(imgs[k], imgs[k + 1]) for k in range(3)]
        calls = []
        orig = m.detect
        monkeypatch.setattr(m, "detect", lambda img: calls.append(1) or orig(img))
        images, features = dict(enumerate(imgs)), {}
        seq = [_match(m, "SIFT", images, features, k, k + 1) for k in range(3)]
        assert len(seq) == 3 and len(calls) == 4
        for a, b in zip(seq, pairwise):
            assert np.array_equal(a.x0, b.x0) and np.array_equal(a.x1, b.x1)


def test_kitti_sift_matches_follow_ground_truth_epipolar_geometry(kitti_root):
    """Real KITTI 06, frames 0 -> 1: GT-F Sampson median of SIFT matches ~0.2 px^2 (data README)."""
    seq = kitti_root / "sequences" / "06"
    line = next(ln for ln in (seq / "calib.txt").read_text().splitlines() if ln.startswith("P0:"))
    K = np.array(line.split()[1:], dtype=np.float64).reshape(3, 4)[:, :3]
    T = np.loadtxt(kitti_root / "poses" / "06.txt")[:2].reshape(2, 3, 4)
    T = np.concatenate([T, np.tile(np.array([[[0.0, 0.0, 0.0, 1.0]]]), (2, 1, 1))], axis=1)
    R, t = point_transform(relative_pose(T[0], T[1]))
    F = fundamental_from_essential(essential_from_Rt(R, t), K)
    img0 = cv2.imread(str(seq / "image_0" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    img1 = cv2.imread(str(seq / "image_0" / "000001.png"), cv2.IMREAD_GRAYSCALE)
    c = make_matcher("SIFT").match(img0, img1)
    assert len(c) > 500
    d = sampson_distance(c.x0, c.x1, F)
    assert np.median(d) < 0.5, np.median(d)
    assert np.mean(d < 4.0) > 0.9
