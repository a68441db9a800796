"""epidiff.geometry.stereo on the real KITTI pair and closed forms; epidiff.geometry.graph
against brute-force references."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from epidiff.config import from_dict
from epidiff.errors import ConfigError
from epidiff.geometry.graph import edges_to_mask, knn_graph, mst_edges, steiner_graph
from epidiff.geometry.stereo import (
    SGBMConfig,
    depth_from_disparity,
    fill_disparity_holes,
    lift_keypoints,
    sgbm_disparity,
)

K_KITTI = np.array([[707.0912, 0.0, 601.8873], [0.0, 707.0912, 183.1104], [0.0, 0.0, 1.0]])
BASELINE = 0.53715


@pytest.fixture(scope="module")
def kitti_pair(kitti_root):
    seq = kitti_root / "sequences" / "06"
    left = cv2.imread(str(seq / "image_0" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(seq / "image_1" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    assert left is not None and right is not None
    return left, right


class TestSGBMConfig:
    def test_defaults_and_strict_construction(self):
        cfg = SGBMConfig()
        assert (cfg.num_disparities, cfg.block_size, cfg.p1, cfg.p2) == (128, 5, 200, 800)
        assert from_dict(SGBMConfig, {"block_size": 7}).p1 == 8 * 49
        with pytest.raises(ConfigError, match="multiple of 16"):
            SGBMConfig(num_disparities=100)
        with pytest.raises(ConfigError, match="unknown parameter"):
            from_dict(SGBMConfig, {"blocksize": 5})


class TestStereoKitti:
    def test_density_and_agreement_with_sift_stereo_matches(self, kitti_pair):
        left, right = kitti_pair
        raw = sgbm_disparity(left, right, SGBMConfig(fill_holes=False))
        disp = sgbm_disparity(left, right, SGBMConfig())
        assert raw.dtype == disp.dtype == np.float32 and disp.shape == left.shape
        assert np.nanmin(raw) >= 1.0  # min_valid_disparity
        dens_raw, dens = np.isfinite(raw).mean(), np.isfinite(disp).mean()
        assert dens > 0.8 and dens >= dens_raw
        np.testing.assert_array_equal(disp[np.isfinite(raw)], raw[np.isfinite(raw)])
        # Independent reference: SIFT matches between the rectified left and right images.
        sift = cv2.SIFT_create()
        k0, d0 = sift.detectAndCompute(left, None)
        k1, d1 = sift.detectAndCompute(right, None)
        good = [a for a, b in cv2.BFMatcher().knnMatch(d0, d1, k=2) if a.distance < 0.8 * b.distance]
        xl = np.array([k0[m.queryIdx].pt for m in good])
        xr = np.array([k1[m.trainIdx].pt for m in good])
        keep = (np.abs(xl[:, 1] - xr[:, 1]) < 1.0) & (xl[:, 0] - xr[:, 0] > 1.0)  # rectified: same row
        xl, xr = xl[keep], xr[keep]
        assert len(xl) > 300
        d_at = disp[np.rint(xl[:, 1]).astype(int), np.rint(xl[:, 0]).astype(int)]
        ok = np.isfinite(d_at)
        err = np.abs(d_at[ok] - (xl[ok, 0] - xr[ok, 0]))
        assert ok.mean() > 0.9 and np.median(err) < 1.0  # measured 0.20 px
        # Depth and lifting of the same keypoints: P_z = f b / d, reprojection = keypoint.
        depth = depth_from_disparity(disp, K_KITTI[0, 0], BASELINE)
        P, valid = lift_keypoints(xl, depth, K_KITTI, mode="nearest")
        np.testing.assert_allclose(P[valid, 2], K_KITTI[0, 0] * BASELINE / d_at[valid], rtol=1e-5)
        proj = P[valid] @ K_KITTI.T
        np.testing.assert_allclose(proj[:, :2] / proj[:, 2:], xl[valid], atol=1e-9)
        z_sift = K_KITTI[0, 0] * BASELINE / (xl[:, 0] - xr[:, 0])
        assert np.median(np.abs(P[valid, 2] / z_sift[valid] - 1)) < 0.05


class TestStereoClosedForms:
    def test_fill_holes_takes_background_neighbour(self):
        d = np.array(
            [
                [np.nan, 5.0, np.nan, np.nan, 9.0, np.nan],
                [np.nan, np.nan, np.nan, np.nan, np.nan, np.nan],
                [3.0, np.nan, 2.0, np.nan, np.nan, 4.0],
            ],
            dtype=np.float32,
        )
        f = fill_disparity_holes(d)
        np.testing.assert_array_equal(f[0], [5, 5, 5, 5, 9, 9])
        assert np.isnan(f[1]).all()
        np.testing.assert_array_equal(f[2], [3, 2, 2, 2, 2, 4])

    def test_depth_from_disparity(self):
        z = depth_from_disparity(np.array([[10.0, 0.0, np.nan, -1.0]]), 700.0, 0.5)
        np.testing.assert_allclose(z[0, 0], 35.0)
        assert np.isnan(z[0, 1:]).all()

    def test_lift_bilinear_exact_on_a_plane(self):
        # A fronto-parallel plane z = 4 + 0.01 u is bilinear in (u, v): interpolation is exact.
        H, W = 40, 60
        vv, uu = np.mgrid[0:H, 0:W].astype(float)
        depth = 4.0 + 0.01 * uu
        depth[0, 0] = np.nan
        K = np.array([[100.0, 0, 30], [0, 100.0, 20], [0, 0, 1]])
        x = np.array([[10.25, 7.5], [59.0, 39.0], [0.5, 0.5], [-1.0, 3.0], [5.0, 0.0], [0.0, 0.0]])
        P, valid = lift_keypoints(x, depth, K)
        assert valid.tolist() == [True, True, False, False, True, False]
        z = 4.0 + 0.01 * x[valid, 0]
        np.testing.assert_allclose(P[valid, 2], z, atol=1e-12)
        np.testing.assert_allclose(P[valid, 0], (x[valid, 0] - 30) / 100 * z, atol=1e-12)
        assert np.isnan(P[~valid]).all()

    def test_input_errors(self):
        with pytest.raises(ConfigError, match="uint8"):
            sgbm_disparity(np.zeros((10, 10), np.float32), np.zeros((10, 10), np.float32))
        with pytest.raises(ConfigError, match=r"x must have shape \(N, 2\)"):
            lift_keypoints(np.zeros((3, 3)), np.ones((4, 4)), np.eye(3))


def _prim_weight(P: np.ndarray) -> float:
    """Brute-force Prim's algorithm on the complete Euclidean graph (test reference)."""
    n = len(P)
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    in_tree = np.zeros(n, bool)
    in_tree[0] = True
    best = D[0].copy()
    total = 0.0
    for _ in range(n - 1):
        cand = np.where(in_tree, np.inf, best)
        j = int(np.argmin(cand))
        total += cand[j]
        in_tree[j] = True
        best = np.minimum(best, D[j])
    return total


class TestGraph:
    def test_mst_spanning_minimal_vs_prim(self):
        rng = np.random.default_rng(0)
        P = rng.normal(size=(60, 3))
        edges, length = mst_edges(P)
        assert edges.shape == (59, 2) and (edges[:, 0] < edges[:, 1]).all()
        A = coo_matrix((np.ones(59), (edges[:, 0], edges[:, 1])), shape=(60, 60))
        assert connected_components(A, directed=False)[0] == 1
        np.testing.assert_allclose(length.sum(), _prim_weight(P), rtol=1e-12)

    def test_duplicate_points_keep_the_tree_spanning(self):
        rng = np.random.default_rng(1)
        P = rng.normal(size=(20, 3))
        P = np.concatenate([P, P[:5], P[:1], P[:1]])  # duplicates, some three times
        edges, is_mst = steiner_graph(P, k=3)
        mst = edges[is_mst]
        assert len(mst) == len(P) - 1
        A = coo_matrix((np.ones(len(mst)), (mst[:, 0], mst[:, 1])), shape=(len(P), len(P)))
        assert connected_components(A, directed=False)[0] == 1
        np.testing.assert_allclose(
            np.linalg.norm(P[mst[:, 0]] - P[mst[:, 1]], axis=1).sum(), _prim_weight(P), rtol=1e-12, atol=1e-12
        )
        deg = np.bincount(edges.ravel(), minlength=len(P))
        assert (deg >= 3).all()

    def test_steiner_is_union_of_mst_and_knn(self):
        rng = np.random.default_rng(2)
        P = rng.uniform(0, 10, size=(80, 3))
        k = 4
        edges, is_mst = steiner_graph(P, k)
        assert edges.dtype == np.int64 and (edges[:, 0] < edges[:, 1]).all()
        keys = edges[:, 0] * 80 + edges[:, 1]
        assert len(np.unique(keys)) == len(keys)
        # Brute-force kNN reference.
        D = np.linalg.norm(P[:, None] - P[None], axis=-1)
        np.fill_diagonal(D, np.inf)
        nn = np.argsort(D, axis=1)[:, :k]
        ref = {(min(i, j), max(i, j)) for i in range(80) for j in nn[i]}
        mst = {tuple(e) for e in mst_edges(P)[0].tolist()}
        assert {tuple(e) for e in edges.tolist()} == ref | mst
        assert {tuple(e) for e in edges[is_mst].tolist()} == mst
        assert {tuple(e) for e in knn_graph(P, k).tolist()} == ref
        assert (np.bincount(edges.ravel(), minlength=80) >= k).all()

    def test_knn_2d_and_small_inputs(self):
        x = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]])
        np.testing.assert_array_equal(knn_graph(x, 1), [[0, 1], [1, 2]])
        assert knn_graph(x, 10).shape == (3, 2)  # k clipped to N - 1: complete graph
        e, m = steiner_graph(np.zeros((1, 3)), 4)
        assert e.shape == (0, 2) and m.shape == (0,)
        with pytest.raises(ConfigError, match="NaN"):
            steiner_graph(np.array([[0.0, 0, 0], [np.nan, 0, 0]]), 1)

    def test_edges_to_mask(self):
        edges = np.array([[0, 2], [3, 1]])
        mask = edges_to_mask(edges, 4)
        assert mask.dtype == torch.bool and mask.shape == (4, 4)
        assert torch.equal(mask, mask.T) and bool(mask.diagonal().all())
        assert mask[0, 2] and mask[2, 0] and mask[1, 3] and not mask[0, 1]
        assert int(mask.sum()) == 4 + 2 * 2
        with pytest.raises(ConfigError, match=r"\[0, 3\)"):
            edges_to_mask(edges, 3)

    def test_near_duplicate_points_below_1e8(self):
        # scipy's dense MST path treats |d| <= 1e-8 as "no edge"; the graph must not.
        rng = np.random.default_rng(3)
        P = rng.normal(size=(15, 3))
        P = np.concatenate([P, P[:4] + 1e-10])
        edges, length = mst_edges(P)
        assert len(edges) == len(P) - 1
        np.testing.assert_allclose(length.sum(), _prim_weight(P), rtol=1e-12)

    def test_delaunay_mst_equals_dense_mst(self):
        rng = np.random.default_rng(4)
        for P in (rng.normal(size=(300, 3)) * [5, 2, 20], rng.uniform(0, 640, size=(200, 2))):
            e_auto, l_auto = mst_edges(P)
            e_dense, l_dense = mst_edges(P, method="dense")
            np.testing.assert_array_equal(e_auto, e_dense)  # general position: the MST is unique
            np.testing.assert_allclose(l_auto.sum(), l_dense.sum(), rtol=1e-12)
        flat = np.c_[rng.normal(size=(40, 2)), np.zeros(40)]  # coplanar: qhull fails, dense fallback
        e_flat, l_flat = mst_edges(flat)
        assert len(e_flat) == 39
        np.testing.assert_allclose(l_flat.sum(), _prim_weight(flat), rtol=1e-12)
