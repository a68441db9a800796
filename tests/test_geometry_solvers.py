"""epidiff.geometry.solvers against OpenCV, torch autograd, synthetic scenes and real KITTI."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import essential_from_Rt, normalize_with_K, sampson_distance
from epidiff.geometry.se3 import rotation_angle_deg
from epidiff.geometry.solvers import (
    decompose_essential,
    hartley_normalization,
    project_to_essential,
    project_to_essential_torch,
    recover_pose,
    safe_svd,
    triangulate,
    weighted_eight_point,
    weighted_eight_point_torch,
)
from test_geometry_epipolar import K_KITTI, K_SYN, kitti_gt_pose, kitti_sift_matches, two_view_scene


def _same_up_to_scale(A: np.ndarray, B: np.ndarray) -> float:
    a, b = A / np.linalg.norm(A), B / np.linalg.norm(B)
    return min(np.abs(a - b).max(), np.abs(a + b).max())


class TestHartley:
    def test_weighted_centroid_and_mean_distance(self):
        rng = np.random.default_rng(0)
        x, w = rng.normal(size=(3, 40, 2)) * 100 + 300, rng.uniform(0, 2, size=(3, 40))
        xn, T = hartley_normalization(x, w)
        np.testing.assert_allclose((w[..., None] * xn).sum(1) / w.sum(1)[:, None], 0, atol=1e-12)
        mean_d = (w * np.linalg.norm(xn, axis=-1)).sum(1) / w.sum(1)
        np.testing.assert_allclose(mean_d, np.sqrt(2), rtol=1e-12)
        xh = np.concatenate([x, np.ones((3, 40, 1))], -1) @ np.swapaxes(T, -1, -2)
        np.testing.assert_allclose(xh[..., :2], xn, atol=1e-10)


class TestEightPoint:
    def test_exact_scene_recovers_E_and_F(self):
        R, t, x0, x1 = two_view_scene(60, seed=1)
        E_gt = essential_from_Rt(R, t)
        E = weighted_eight_point(x0, x1, K0=K_SYN)
        assert _same_up_to_scale(E, E_gt) < 1e-9
        np.testing.assert_allclose(np.linalg.svd(E, compute_uv=False), [1, 1, 0], atol=1e-12)
        F = weighted_eight_point(x0, x1)
        assert np.linalg.matrix_rank(F, tol=1e-10) == 2
        assert sampson_distance(x0, x1, F).max() < 1e-16

    def test_agrees_with_opencv_findEssentialMat_and_recoverPose(self):
        rng = np.random.default_rng(2)
        R, t, x0, x1 = two_view_scene(200, seed=2)
        x0 = x0 + rng.normal(size=x0.shape) * 0.3
        x1 = x1 + rng.normal(size=x1.shape) * 0.3
        E = weighted_eight_point(x0, x1, K0=K_SYN)
        R_est, t_est, n = recover_pose(E, normalize_with_K(x0, K_SYN), normalize_with_K(x1, K_SYN))
        assert rotation_angle_deg(R_est.T @ R) < 0.1
        assert np.degrees(np.arccos(np.clip(t_est @ t, -1, 1))) < 1.0
        cv2.setRNGSeed(0)
        E_cv, _ = cv2.findEssentialMat(x0, x1, K_SYN, method=cv2.LMEDS)
        n_cv, R_cv, t_cv, _ = cv2.recoverPose(E_cv, x0, x1, K_SYN)
        # OpenCV's 5-point LMedS pose (an independent estimator) agrees with ours and the truth.
        assert rotation_angle_deg(R_cv.T @ R) < 0.5 and rotation_angle_deg(R_est.T @ R_cv) < 0.5
        assert np.degrees(np.arccos(np.clip(t_est @ t_cv.ravel(), -1, 1))) < 2.0
        # Same E as OpenCV's: our chirality count equals recoverPose's (which uses depth < 50).
        R2, t2, n2 = recover_pose(E_cv, normalize_with_K(x0, K_SYN), normalize_with_K(x1, K_SYN), max_depth=50.0)
        np.testing.assert_allclose(R2, R_cv, atol=1e-9)
        np.testing.assert_allclose(t2, t_cv.ravel(), atol=1e-9)
        assert n2 == n_cv == n == 200

    def test_noise_free_equals_opencv_essential(self):
        _, _, x0, x1 = two_view_scene(40, seed=12)
        cv2.setRNGSeed(0)
        E_cv, _ = cv2.findEssentialMat(x0, x1, K_SYN, method=cv2.RANSAC, prob=0.999, threshold=1e-3)
        assert _same_up_to_scale(weighted_eight_point(x0, x1, K0=K_SYN), E_cv) < 1e-6

    def test_zero_weights_ignore_outliers_binary_weights_equal_subset(self):
        rng = np.random.default_rng(3)
        R, t, x0, x1 = two_view_scene(80, seed=3)
        x1 = x1 + rng.normal(size=x1.shape) * 0.2
        bad = rng.random(80) < 0.3
        x1_out = np.where(bad[:, None], rng.uniform(0, 640, size=x1.shape), x1)
        w = (~bad).astype(float)
        E_w = weighted_eight_point(x0, x1_out, w, K0=K_SYN)
        E_sub = weighted_eight_point(x0[~bad], x1_out[~bad], K0=K_SYN)
        assert _same_up_to_scale(E_w, E_sub) < 1e-10
        R_est, _, _ = recover_pose(E_w, normalize_with_K(x0, K_SYN)[~bad], normalize_with_K(x1_out, K_SYN)[~bad])
        assert rotation_angle_deg(R_est.T @ R) < 0.2
        E_unw = weighted_eight_point(x0, x1_out, K0=K_SYN)
        assert _same_up_to_scale(E_unw, essential_from_Rt(R, t)) > 10 * _same_up_to_scale(E_w, essential_from_Rt(R, t))

    def test_batched_equals_looped_and_torch_equals_numpy(self):
        rng = np.random.default_rng(4)
        scenes = [two_view_scene(30, seed=s) for s in range(3)]
        x0 = np.stack([s[2] for s in scenes]) + rng.normal(size=(3, 30, 2))
        x1 = np.stack([s[3] for s in scenes]) + rng.normal(size=(3, 30, 2))
        w = rng.uniform(0.1, 1, size=(3, 30))
        batched = weighted_eight_point(x0, x1, w, K0=K_SYN)
        looped = np.stack([weighted_eight_point(x0[b], x1[b], w[b], K0=K_SYN) for b in range(3)])
        np.testing.assert_allclose(batched, looped, atol=1e-12)
        tor = weighted_eight_point_torch(torch.tensor(x0), torch.tensor(x1), torch.tensor(w), torch.tensor(K_SYN))
        np.testing.assert_allclose(tor.numpy(), batched, atol=1e-10)
        F_np = weighted_eight_point(x0, x1, w)
        F_t = weighted_eight_point_torch(
            torch.tensor(x0, dtype=torch.float32),
            torch.tensor(x1, dtype=torch.float32),
            torch.tensor(w, dtype=torch.float32),
        )
        assert F_t.dtype == torch.float32  # solved in float64, cast back
        np.testing.assert_allclose(F_t.numpy(), F_np, atol=1e-5)

    def test_input_errors(self):
        with pytest.raises(ConfigError, match="N >= 8"):
            weighted_eight_point(np.zeros((7, 2)), np.zeros((7, 2)))
        with pytest.raises(ConfigError, match=r"w must have shape \(\*, N\)"):
            weighted_eight_point(np.zeros((9, 2)), np.zeros((9, 2)), np.ones(8))
        with pytest.raises(ConfigError, match=r"\(B, N, 2\) tensor"):
            weighted_eight_point_torch(np.zeros((1, 9, 2)), np.zeros((1, 9, 2)))


class TestDifferentiable:
    def test_gradcheck_eight_point_and_projection(self):
        g = torch.Generator().manual_seed(0)
        x0 = torch.randn(2, 12, 2, generator=g, dtype=torch.float64).requires_grad_()
        x1 = (x0.detach() + 0.3 * torch.randn(2, 12, 2, generator=g, dtype=torch.float64)).requires_grad_()
        w = (0.5 + torch.rand(2, 12, generator=g, dtype=torch.float64)).requires_grad_()

        def fn(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
            return project_to_essential_torch(weighted_eight_point_torch(a, b, c))

        assert torch.autograd.gradcheck(fn, (x0, x1, w), eps=1e-6, atol=1e-5, rtol=1e-4)
        assert torch.autograd.gradcheck(weighted_eight_point_torch, (x0, x1, w), eps=1e-6, atol=1e-5, rtol=1e-4)

    def test_safe_svd_matches_torch_autograd_when_separated(self):
        g = torch.Generator().manual_seed(1)
        A = torch.randn(4, 5, 5, generator=g, dtype=torch.float64, requires_grad=True)
        G = torch.randn(4, 5, 5, generator=g, dtype=torch.float64)
        U, S, V = safe_svd(A)
        (ours,) = torch.autograd.grad(((U * S.sqrt()[..., None, :]) @ V.mT * G).sum() + S.sum(), A)
        U2, S2, Vh2 = torch.linalg.svd(A)
        (ref,) = torch.autograd.grad(((U2 * S2.sqrt()[..., None, :]) @ Vh2 * G).sum() + S2.sum(), A)
        torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-10)

    def test_safe_svd_finite_for_repeated_singular_values(self):
        Q = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2)))[0]
        A = (Q @ torch.diag(torch.tensor([2.0, 2.0, 1.0], dtype=torch.float64))).requires_grad_()
        U, S, V = safe_svd(A)
        (grad,) = torch.autograd.grad((U[:, 0] * V[:, 1]).sum(), A)
        assert torch.isfinite(grad).all()

    def test_projection_gradient_exact_at_an_essential_matrix(self):
        # s0 == s1: the generic SVD backward is 0/0 there; the closed form stays exact.
        R, t, _, _ = two_view_scene(8, seed=5)
        E = torch.tensor(3.0 * essential_from_Rt(R, t), requires_grad=True)
        assert torch.autograd.gradcheck(project_to_essential_torch, (E,), eps=1e-6, atol=1e-6)
        np.testing.assert_allclose(
            project_to_essential(E.detach().numpy()), project_to_essential_torch(E).detach().numpy(), atol=1e-12
        )


class TestPoseAndTriangulation:
    def test_decompose_contains_truth_and_proper_rotations(self):
        R, t, _, _ = two_view_scene(8, seed=6)
        Rs, ts = decompose_essential(essential_from_Rt(R, t))
        assert Rs.shape == (4, 3, 3) and ts.shape == (4, 3)
        np.testing.assert_allclose(np.linalg.det(Rs), 1.0, atol=1e-12)
        np.testing.assert_allclose(Rs @ np.swapaxes(Rs, -1, -2), np.broadcast_to(np.eye(3), Rs.shape), atol=1e-12)
        errs = [rotation_angle_deg(Rk.T @ R) + np.linalg.norm(tk - t) for Rk, tk in zip(Rs, ts)]
        assert min(errs) < 1e-9
        # Same set as OpenCV's decomposeEssentialMat.
        R1, R2, t_cv = cv2.decomposeEssentialMat(essential_from_Rt(R, t))
        for Rc in (R1, R2):
            assert min(rotation_angle_deg(Rk.T @ Rc) for Rk in Rs) < 1e-9
        assert min(np.abs(tk - t_cv.ravel()).max() for tk in ts) < 1e-9

    def test_triangulate_matches_opencv_and_truth(self):
        rng = np.random.default_rng(7)
        R, t, x0, x1 = two_view_scene(30, seed=7)
        P0 = K_SYN @ np.eye(3, 4)
        P1 = K_SYN @ np.c_[R, t]
        X = triangulate(P0, P1, x0, x1)
        for P, x in ((P0, x0), (P1, x1)):  # exact data: reprojects onto both images
            xh = X @ P[:, :3].T + P[:, 3]
            np.testing.assert_allclose(xh[:, :2] / xh[:, 2:], x, atol=1e-8)
        assert (X[:, 2] > 3.9).all()  # the scene's depths are 4..12
        xn0, xn1 = x0 + rng.normal(size=x0.shape), x1 + rng.normal(size=x1.shape)
        Xh_cv = cv2.triangulatePoints(P0, P1, xn0.T, xn1.T)
        np.testing.assert_allclose(triangulate(P0, P1, xn0, xn1), (Xh_cv[:3] / Xh_cv[3]).T, rtol=1e-6, atol=1e-8)

    def test_recover_pose_batched_numpy_and_torch(self):
        scenes = [two_view_scene(20, seed=s) for s in (8, 9)]
        E = np.stack([essential_from_Rt(s[0], s[1]) for s in scenes])
        x0n = np.stack([normalize_with_K(s[2], K_SYN) for s in scenes])
        x1n = np.stack([normalize_with_K(s[3], K_SYN) for s in scenes])
        R, t, n = recover_pose(E, x0n, x1n)
        assert R.shape == (2, 3, 3) and t.shape == (2, 3) and n.tolist() == [20, 20]
        for b, s in enumerate(scenes):
            assert rotation_angle_deg(R[b].T @ s[0]) < 1e-8
            np.testing.assert_allclose(t[b], s[1], atol=1e-9)
        Rt, tt, nt = recover_pose(torch.tensor(E), torch.tensor(x0n), torch.tensor(x1n))
        np.testing.assert_allclose(Rt.numpy(), R, atol=1e-10)
        assert nt.tolist() == [20, 20]


class TestKittiReal:
    def test_eight_point_on_magsac_inliers(self, kitti_root):
        x0, x1 = kitti_sift_matches(kitti_root)
        R_gt, t_gt = kitti_gt_pose(kitti_root)
        cv2.setRNGSeed(0)
        E_cv, mask = cv2.findEssentialMat(x0, x1, K_KITTI, method=cv2.USAC_MAGSAC, prob=0.9999, threshold=1.0)
        inl = mask.ravel() > 0
        assert inl.sum() > 500
        E = weighted_eight_point(x0[inl], x1[inl], K0=K_KITTI)
        R, t, n = recover_pose(E, normalize_with_K(x0[inl], K_KITTI), normalize_with_K(x1[inl], K_KITTI))
        _, R_cv, t_cv, _ = cv2.recoverPose(E_cv, x0[inl], x1[inl], K_KITTI)
        # Measured 0.136 deg; OpenCV's own MAGSAC++ pose is off by the same 0.138 deg on this
        # pair (a yaw offset of ~0.13 deg w.r.t. the KITTI ground truth that every estimator
        # shares), so the bound is 0.2 deg and agreement with OpenCV is checked tightly.
        assert rotation_angle_deg(R.T @ R_gt) < 0.2
        assert rotation_angle_deg(R.T @ R_cv) < 0.03
        assert np.degrees(np.arccos(np.clip(t @ t_gt / np.linalg.norm(t_gt), -1, 1))) < 2.0
        assert n > 0.95 * inl.sum()
