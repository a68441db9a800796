"""Resizing with consistent K / keypoints (pixel-centre convention) and the pair index."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from epidiff.data.pairs import build_pair_index, sample_pairs
from epidiff.data.resize import keypoints_to_network, keypoints_to_original, resize_image_and_K, scale_K
from epidiff.errors import ConfigError

K = np.array([[707.0912, 0.0, 601.8873], [0.0, 707.0912, 183.1104], [0.0, 0.0, 1.0]])


def _project(K_: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = X @ K_.T
    return x[:, :2] / x[:, 2:]


def _blob(size_hw: tuple[int, int], centre: tuple[float, float], sigma: float) -> np.ndarray:
    v, u = np.mgrid[: size_hw[0], : size_hw[1]].astype(np.float64)
    return np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / (2 * sigma**2)).astype(np.float32)


def _centroid(img: np.ndarray) -> np.ndarray:
    v, u = np.mgrid[: img.shape[0], : img.shape[1]]
    w = img.astype(np.float64)
    return np.array([(u * w).sum(), (v * w).sum()]) / w.sum()


class TestResize:
    @pytest.mark.parametrize("size_hw", [(480, 640), (185, 613), (740, 2452)])
    def test_K_projects_to_resized_position(self, size_hw: tuple[int, int]) -> None:
        img = np.zeros((370, 1226), np.uint8)
        img_r, K_r, s = resize_image_and_K(img, K, size_hw)
        assert img_r.shape == size_hw and img_r.dtype == np.uint8
        np.testing.assert_allclose(s, [size_hw[1] / 1226, size_hw[0] / 370])
        rng = np.random.default_rng(0)
        X = np.c_[rng.uniform(-10, 10, (50, 2)), rng.uniform(2, 80, 50)]
        x = _project(K, X)
        np.testing.assert_allclose(_project(K_r, X), keypoints_to_network(x, s), atol=1e-9)
        np.testing.assert_allclose(keypoints_to_original(keypoints_to_network(x, s), s), x, atol=1e-9)
        np.testing.assert_allclose(K_r, scale_K(K, s))
        assert K_r.flags["C_CONTIGUOUS"] and K_r.dtype == np.float64

    @pytest.mark.parametrize(
        ("size_hw", "interp"),
        [((120, 160), cv2.INTER_LINEAR), ((120, 160), cv2.INTER_AREA), ((100, 150), None), ((430, 500), None)],
    )
    def test_convention_matches_cv2_resize(self, size_hw: tuple[int, int], interp: int | None) -> None:
        """The centroid of a blob after cv2.resize is where keypoints_to_network puts it."""
        centre = np.array([[123.3, 71.8]])
        img = _blob((200, 300), tuple(centre[0]), sigma=6.0)
        img_r, _, s = resize_image_and_K(img, np.eye(3), size_hw, interpolation=interp)
        np.testing.assert_allclose(_centroid(img_r), keypoints_to_network(centre, s)[0], atol=0.02)
        # the naive convention u * s would be off by (s - 1) / 2 px, which this test resolves
        assert np.abs(_centroid(img_r) - centre[0] * s).max() > 0.1

    def test_channels_batches_and_torch(self) -> None:
        img = np.zeros((30, 40, 3), np.uint8)
        img_r, _, s = resize_image_and_K(img, K, (15, 20))
        assert img_r.shape == (15, 20, 3)
        assert resize_image_and_K(np.zeros((30, 40, 1), np.float32), K, (60, 80))[0].shape == (60, 80, 1)
        x = np.random.default_rng(1).uniform(0, 40, (2, 7, 2))
        np.testing.assert_allclose(keypoints_to_network(x, s)[1], keypoints_to_network(x[1], s))
        torch = pytest.importorskip("torch")
        xt = torch.tensor(x, dtype=torch.float32)
        out = keypoints_to_original(xt, s)
        assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
        np.testing.assert_allclose(out.numpy(), keypoints_to_original(x, s), atol=1e-4)

    def test_real_image(self, kitti_root: Path) -> None:
        img = cv2.imread(str(kitti_root / "sequences/06/image_0/000000.png"), cv2.IMREAD_GRAYSCALE)
        img_r, K_r, s = resize_image_and_K(img, K, (480, 640))
        assert img_r.shape == (480, 640) and abs(img_r.mean() - img.mean()) < 2.0
        assert K_r[0, 0] == pytest.approx(707.0912 * 640 / 1226) and K_r[1, 1] == pytest.approx(707.0912 * 480 / 370)

    def test_bad_arguments(self) -> None:
        with pytest.raises(ConfigError, match="size_hw"):
            resize_image_and_K(np.zeros((4, 4)), K, (0, 4))
        with pytest.raises(ConfigError, match="size_hw"):
            resize_image_and_K(np.zeros((4, 4)), K, (2.5, 4))
        with pytest.raises(ConfigError, match="K"):
            resize_image_and_K(np.zeros((4, 4)), np.eye(4), (2, 2))
        with pytest.raises(ConfigError, match="img"):
            resize_image_and_K(np.zeros(4), K, (2, 2))
        with pytest.raises(ConfigError, match="scale_xy"):
            keypoints_to_original(np.zeros((3, 2)), (0.0, 1.0))
        with pytest.raises(ConfigError, match="x"):
            keypoints_to_network(np.zeros((3, 3)), (1.0, 1.0))


def _brute_force(lengths, B, stride):
    return [
        (s, i, j)
        for s, n in enumerate(lengths)
        for i in range(0, n, stride)
        for j in range(i + 1, min(i + B, n - 1) + 1)
    ]


class TestPairs:
    @pytest.mark.parametrize(
        ("lengths", "B", "stride"), [([5, 0, 3], 2, 1), ([10, 7], 3, 2), ([1, 4], 5, 1), ([20], 1, 3)]
    )
    def test_matches_brute_force(self, lengths, B, stride) -> None:
        idx = build_pair_index(lengths, B, stride)
        assert idx.dtype == np.int64 and idx.shape[1] == 3
        assert [tuple(r) for r in idx.tolist()] == _brute_force(lengths, B, stride)
        d = idx[:, 2] - idx[:, 1]
        assert d.size == 0 or (d.min() >= 1 and d.max() <= B)

    def test_empty(self) -> None:
        assert build_pair_index([], 3).shape == (0, 3)
        assert build_pair_index([1, 1], 3).shape == (0, 3)

    def test_sampling_is_deterministic(self) -> None:
        idx = build_pair_index([30, 20], 4)
        a = sample_pairs(idx, 25, np.random.default_rng(7))
        b = sample_pairs(idx, 25, np.random.default_rng(7))
        c = sample_pairs(idx, 25, np.random.default_rng(8))
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a, c)
        assert len({tuple(r) for r in a.tolist()}) == 25  # without replacement
        assert {tuple(r) for r in a.tolist()} <= {tuple(r) for r in idx.tolist()}
        assert sample_pairs(idx, 500, np.random.default_rng(0), replace=True).shape == (500, 3)

    def test_bad_arguments(self) -> None:
        with pytest.raises(ConfigError, match="max_baseline"):
            build_pair_index([5], 0)
        with pytest.raises(ConfigError, match="stride"):
            build_pair_index([5], 1, stride=0)
        with pytest.raises(ConfigError, match=r"lengths\[1\]"):
            build_pair_index([5, -1], 1)
        with pytest.raises(ConfigError, match="lengths"):
            build_pair_index(5, 1)
        idx = build_pair_index([5], 1)
        with pytest.raises(ConfigError, match="n: asked for 5 pairs from an index of 4"):
            sample_pairs(idx, 5, np.random.default_rng(0))
        with pytest.raises(ConfigError, match="rng"):
            sample_pairs(idx, 2, np.random.RandomState(0))
        with pytest.raises(ConfigError, match="index"):
            sample_pairs(idx[:, :2], 2, np.random.default_rng(0))
        with pytest.raises(ConfigError, match="index"):
            sample_pairs(np.zeros((0, 3), np.int64), 1, np.random.default_rng(0), replace=True)
