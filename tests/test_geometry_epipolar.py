"""epidiff.geometry.epipolar against kornia, closed forms, synthetic scenes and real KITTI matches."""

from __future__ import annotations

import cv2
import kornia.geometry.epipolar as KE
import numpy as np
import pytest
import torch

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import (
    epipolar_line_projection,
    essential_from_Rt,
    fundamental_from_essential,
    normalize_with_K,
    sampson_distance,
    skew,
    to_homogeneous,
)
from epidiff.geometry.se3 import point_transform, relative_pose, so3_exp

K_SYN = np.array([[520.0, 0.0, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]])
K_KITTI = np.array([[707.0912, 0.0, 601.8873], [0.0, 707.0912, 183.1104], [0.0, 0.0, 1.0]])


def two_view_scene(n: int, seed: int, K: np.ndarray = K_SYN):
    """Random points in front of both cameras; returns R, t (X_j = R X_i + t), pixels x0, x1."""
    rng = np.random.default_rng(seed)
    R = so3_exp(rng.normal(size=3) * 0.15)
    t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    X0 = np.c_[rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 12, n)]
    X1 = X0 @ R.T + t
    assert (X1[:, 2] > 0).all()
    x0 = (X0 / X0[:, 2:]) @ K.T
    x1 = (X1 / X1[:, 2:]) @ K.T
    return R, t, x0[:, :2], x1[:, :2]


def kitti_sift_matches(kitti_root, i: int = 0, j: int = 1):
    seq = kitti_root / "sequences" / "06" / "image_0"
    img0 = cv2.imread(str(seq / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE)
    img1 = cv2.imread(str(seq / f"{j:06d}.png"), cv2.IMREAD_GRAYSCALE)
    sift = cv2.SIFT_create()
    k0, d0 = sift.detectAndCompute(img0, None)
    k1, d1 = sift.detectAndCompute(img1, None)
    pairs = cv2.BFMatcher().knnMatch(d0, d1, k=2)
    good = [a for a, b in pairs if a.distance < 0.8 * b.distance]
    x0 = np.array([k0[m.queryIdx].pt for m in good], dtype=np.float64)
    x1 = np.array([k1[m.trainIdx].pt for m in good], dtype=np.float64)
    return x0, x1


def kitti_gt_pose(kitti_root, i: int = 0, j: int = 1):
    rows = np.loadtxt(kitti_root / "poses" / "06.txt")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = rows.reshape(-1, 3, 4)
    return point_transform(relative_pose(T[i], T[j]))


class TestClosedForms:
    def test_skew_is_cross_product_batched(self):
        rng = np.random.default_rng(0)
        a, b = rng.normal(size=(4, 5, 3)), rng.normal(size=(4, 5, 3))
        np.testing.assert_allclose((skew(a) @ b[..., None])[..., 0], np.cross(a, b), atol=1e-12)
        np.testing.assert_allclose(skew(a), -np.swapaxes(skew(a), -1, -2))

    def test_homogeneous_and_normalize_with_K(self):
        x = np.array([[320.0, 240.0], [840.0, 750.0]])
        np.testing.assert_allclose(to_homogeneous(x), [[320, 240, 1], [840, 750, 1]])
        np.testing.assert_allclose(normalize_with_K(x, K_SYN), [[0, 0], [1, 1]], atol=1e-12)

    def test_epipolar_constraint_on_exact_scene(self):
        R, t, x0, x1 = two_view_scene(50, seed=1)
        E = essential_from_Rt(R, t)
        x0n, x1n = normalize_with_K(x0, K_SYN), normalize_with_K(x1, K_SYN)
        res_E = np.einsum("ni,ij,nj->n", to_homogeneous(x1n), E, to_homogeneous(x0n))
        np.testing.assert_allclose(res_E, 0, atol=1e-12)
        F = fundamental_from_essential(E, K_SYN)
        np.testing.assert_allclose(F, np.linalg.inv(K_SYN).T @ E @ np.linalg.inv(K_SYN), atol=1e-15)
        np.testing.assert_allclose(sampson_distance(x0, x1, F), 0, atol=1e-16)

    def test_fundamental_with_two_intrinsics(self):
        K1 = K_SYN * [[0.5], [0.5], [1.0]]  # image j at half resolution
        R, t, x0, x1 = two_view_scene(20, seed=2)
        x1_half = x1 * 0.5
        F = fundamental_from_essential(essential_from_Rt(R, t), K_SYN, K1)
        np.testing.assert_allclose(sampson_distance(x0, x1_half, F), 0, atol=1e-16)


class TestSampson:
    def test_matches_kornia(self):
        # kornia's sampson_epipolar_distance(pts1, pts2, Fm) uses x2^T F x1 = 0 with pts1 in the
        # first image: pts1 = our x0 (image i), pts2 = our x1 (image j). Same convention.
        rng = np.random.default_rng(3)
        R, t, x0, x1 = two_view_scene(200, seed=3)
        x0 = x0 + rng.normal(size=x0.shape) * 2.0
        x1 = x1 + rng.normal(size=x1.shape) * 2.0
        F = fundamental_from_essential(essential_from_Rt(R, t), K_SYN)
        ref = KE.sampson_epipolar_distance(torch.from_numpy(x0), torch.from_numpy(x1), torch.from_numpy(F)).numpy()
        ours = sampson_distance(x0, x1, F)
        np.testing.assert_allclose(ours, ref, rtol=1e-9)
        swapped = sampson_distance(x1, x0, F)  # wrong order is a different number
        assert np.median(np.abs(swapped - ref) / ref) > 0.1

    def test_scale_invariant_batched_equals_looped_numpy_equals_torch(self):
        rng = np.random.default_rng(4)
        x0, x1 = rng.normal(size=(3, 2, 7, 2)) * 100, rng.normal(size=(3, 2, 7, 2)) * 100
        F = rng.normal(size=(3, 2, 3, 3))
        batched = sampson_distance(x0, x1, F)
        assert batched.shape == (3, 2, 7)
        looped = np.array([[sampson_distance(x0[a, b], x1[a, b], F[a, b]) for b in range(2)] for a in range(3)])
        np.testing.assert_allclose(batched, looped, rtol=1e-12)
        np.testing.assert_allclose(sampson_distance(x0, x1, 1e-6 * F), batched, rtol=1e-9)
        tor = sampson_distance(torch.from_numpy(x0), torch.from_numpy(x1), torch.from_numpy(F))
        assert isinstance(tor, torch.Tensor) and tor.dtype == torch.float64
        np.testing.assert_allclose(tor.numpy(), batched, rtol=1e-12)
        # One F broadcast over a batch of point sets.
        one_F = [[sampson_distance(x0[a, b], x1[a, b], F[0, 0]) for b in range(2)] for a in range(3)]
        np.testing.assert_allclose(sampson_distance(x0, x1, F[0, 0]), one_F, rtol=1e-12)

    def test_gradcheck_float64(self):
        rng = np.random.default_rng(5)
        x0 = torch.tensor(rng.normal(size=(2, 6, 2)), requires_grad=True)
        x1 = torch.tensor(rng.normal(size=(2, 6, 2)), requires_grad=True)
        F = torch.tensor(rng.normal(size=(2, 3, 3)), requires_grad=True)
        assert torch.autograd.gradcheck(sampson_distance, (x0, x1, F))

    def test_float32_torch_with_numpy_F(self):
        R, t, x0, x1 = two_view_scene(10, seed=6)
        F = fundamental_from_essential(essential_from_Rt(R, t), K_SYN)
        d = sampson_distance(torch.tensor(x0 + 1.0, dtype=torch.float32), torch.tensor(x1, dtype=torch.float32), F)
        assert d.dtype == torch.float32
        np.testing.assert_allclose(d.numpy(), sampson_distance(x0 + 1.0, x1, F), rtol=1e-3)

    def test_shape_errors(self):
        with pytest.raises(ConfigError, match=r"sampson_distance: x0 must have shape \(\*, N, 2\), got \(5, 3\)"):
            sampson_distance(np.zeros((5, 3)), np.zeros((5, 2)), np.eye(3))
        with pytest.raises(ConfigError, match="same number of points"):
            sampson_distance(np.zeros((5, 2)), np.zeros((4, 2)), np.eye(3))
        with pytest.raises(ConfigError, match="Fm must have shape"):
            sampson_distance(np.zeros((5, 2)), np.zeros((5, 2)), np.eye(4))


class TestLineProjection:
    def test_points_land_on_the_lines_they_were_projected_on(self):
        rng = np.random.default_rng(8)
        R, t, x0, x1 = two_view_scene(100, seed=8)
        x0n, x1n = x0 + rng.normal(size=x0.shape) * 3, x1 + rng.normal(size=x1.shape) * 3
        F = fundamental_from_essential(essential_from_Rt(R, t), K_SYN)
        x0_gt, x1_gt = epipolar_line_projection(x0n, x1n, F)
        l1 = to_homogeneous(x0n) @ F.T  # F x0: line in image j
        l0 = to_homogeneous(x1n) @ F  # F^T x1: line in image i
        dist1 = np.abs((to_homogeneous(x1_gt) * l1).sum(-1)) / np.linalg.norm(l1[:, :2], axis=1)
        dist0 = np.abs((to_homogeneous(x0_gt) * l0).sum(-1)) / np.linalg.norm(l0[:, :2], axis=1)
        assert dist1.max() < 1e-9 and dist0.max() < 1e-9
        # The move is the orthogonal distance of the point to the line (paper Sec. III-E).
        before1 = np.abs((to_homogeneous(x1n) * l1).sum(-1)) / np.linalg.norm(l1[:, :2], axis=1)
        np.testing.assert_allclose(np.linalg.norm(x1_gt - x1n, axis=1), before1, rtol=1e-9)
        # Each corrected point is consistent with the other's ORIGINAL point ...
        assert sampson_distance(x0n, x1_gt, F).max() < 1e-18 and sampson_distance(x0_gt, x1n, F).max() < 1e-18
        # ... while moving both at once flips the algebraic residual to first order: r' ~ -r.
        r = np.einsum("ni,ij,nj->n", to_homogeneous(x1n), F, to_homogeneous(x0n))
        r_gt = np.einsum("ni,ij,nj->n", to_homogeneous(x1_gt), F, to_homogeneous(x0_gt))
        np.testing.assert_allclose(r_gt, -r, rtol=0.05, atol=1e-3 * np.abs(r).max())

    def test_torch_equals_numpy_and_is_differentiable(self):
        rng = np.random.default_rng(9)
        x0, x1, F = rng.normal(size=(2, 5, 2)) * 50, rng.normal(size=(2, 5, 2)) * 50, rng.normal(size=(2, 3, 3))
        ref0, ref1 = epipolar_line_projection(x0, x1, F)
        t0 = torch.tensor(x0, requires_grad=True)
        t1 = torch.tensor(x1, requires_grad=True)
        out0, out1 = epipolar_line_projection(t0, t1, torch.tensor(F))
        np.testing.assert_allclose(out0.detach().numpy(), ref0, rtol=1e-12)
        np.testing.assert_allclose(out1.detach().numpy(), ref1, rtol=1e-12)
        assert torch.autograd.gradcheck(
            lambda a, b: epipolar_line_projection(a, b, torch.tensor(F)), (t0 / 50, t1 / 50)
        )


class TestKittiReal:
    def test_gt_sampson_of_sift_matches(self, kitti_root):
        x0, x1 = kitti_sift_matches(kitti_root)
        R, t = kitti_gt_pose(kitti_root)
        F = fundamental_from_essential(essential_from_Rt(R, t), K_KITTI)
        d = sampson_distance(x0, x1, F)
        ref = KE.sampson_epipolar_distance(torch.from_numpy(x0), torch.from_numpy(x1), torch.from_numpy(F)).numpy()
        np.testing.assert_allclose(d, ref, rtol=1e-7)
        assert len(x0) > 500
        assert np.median(d) < 1.0  # data README: about 0.2 px^2 for good matches
        # Reversed frame order: the F of the pair (1, 0) scores the swapped matches identically.
        R10, t10 = kitti_gt_pose(kitti_root, 1, 0)
        F10 = fundamental_from_essential(essential_from_Rt(R10, t10), K_KITTI)
        # (KITTI's rotations are stored to ~7 digits, so inverses agree to about 1e-5 only.)
        np.testing.assert_allclose(np.median(sampson_distance(x1, x0, F10)), np.median(d), rtol=1e-3)


def test_fundamental_from_motion_holds_for_projected_points():
    # closed form: points seen from two posed cameras satisfy x_j^T F x_i = 0
    from epidiff.geometry.epipolar import fundamental_from_motion
    from epidiff.geometry.se3 import make_T

    rng = np.random.default_rng(0)
    K0 = np.array([[700.0, 0.0, 600.0], [0.0, 700.0, 180.0], [0.0, 0.0, 1.0]])
    K1 = np.array([[650.0, 0.0, 610.0], [0.0, 660.0, 170.0], [0.0, 0.0, 1.0]])
    R_wc = cv2.Rodrigues(np.array([0.02, -0.05, 0.01]))[0]
    T_i_j = make_T(R_wc, np.array([0.3, -0.05, 1.2]))  # camera j in the frame of camera i
    X_i = np.c_[rng.uniform(-5, 5, 50), rng.uniform(-2, 2, 50), rng.uniform(5, 40, 50)]
    X_j = (X_i - T_i_j[:3, 3]) @ T_i_j[:3, :3]  # X_j = R_wc^T (X_i - t)
    x_i = (X_i @ K0.T)[:, :2] / X_i[:, 2:]
    x_j = (X_j @ K1.T)[:, :2] / X_j[:, 2:]
    F = fundamental_from_motion(T_i_j, K0, K1)
    h_i, h_j = np.c_[x_i, np.ones(50)], np.c_[x_j, np.ones(50)]
    res = np.abs(np.einsum("ni,ij,nj->n", h_j, F / np.linalg.norm(F), h_i))
    assert res.max() < 1e-9
