"""Metrics of the tables (SPEC 4): closed forms, evo cross-checks, synthetic scale scenes."""

from __future__ import annotations

import numpy as np
import pytest

from epidiff.eval.metrics import (
    T_rel_from_Rt,
    absolute_metrics,
    accumulate_trajectory,
    fundamental_from_Rt,
    oracle_scale,
    rre_deg,
    rte_m,
    sampson_mean,
    scale_translation,
    stereo_scale,
)
from epidiff.geometry.se3 import invert_T, make_T, point_transform, relative_pose, so3_exp

K = np.array([[707.0912, 0.0, 601.8873], [0.0, 707.0912, 183.1104], [0.0, 0.0, 1.0]])


def trajectory(seed: int, n: int = 40) -> np.ndarray:
    """A smooth random camera-to-world trajectory with T_w_c[0] = I (car-like, z forward)."""
    rng = np.random.default_rng(seed)
    T = [np.eye(4)]
    for _ in range(n - 1):
        forward = np.array([0.05, 0.02, 1.0]) + rng.normal(0, 0.05, 3)
        step = make_T(so3_exp(rng.normal(0, 0.02, 3)), forward)
        T.append(T[-1] @ step)
    return np.array(T)


def perturb(T_w_c: np.ndarray, seed: int, rot: float = 0.003, trans: float = 0.02) -> np.ndarray:
    """Chain the GT relative poses with small errors: a drifting estimate starting at I."""
    rng = np.random.default_rng(seed)
    T_rel = relative_pose(T_w_c[:-1], T_w_c[1:])
    noise = make_T(so3_exp(rng.normal(0, rot, (len(T_rel), 3))), rng.normal(0, trans, (len(T_rel), 3)))
    return accumulate_trajectory(T_rel @ noise)


def umeyama_rigid(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form SE(3) Umeyama (1991) aligning points B onto A: argmin sum |A - (R B + t)|^2."""
    mu_a, mu_b = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - mu_a).T @ (B - mu_b) / len(A))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ S @ Vt
    return R, mu_a - R @ mu_b


def arccos_angle_deg(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


class TestRelativeErrors:
    def test_rre_closed_form_and_batched(self):
        rng = np.random.default_rng(0)
        w = rng.normal(size=(5, 3))
        w *= (np.deg2rad(np.array([0.01, 0.5, 3.0, 45.0, 170.0])) / np.linalg.norm(w, axis=1))[:, None]
        R_est = so3_exp(rng.normal(size=(5, 3)))
        R_gt = R_est @ so3_exp(w)  # R_est^T R_gt = exp(w): angle |w|
        got = rre_deg(R_est, R_gt)
        assert got.shape == (5,)
        assert np.allclose(got, [0.01, 0.5, 3.0, 45.0, 170.0], atol=1e-9)
        assert np.allclose(got, [rre_deg(a, b) for a, b in zip(R_est, R_gt)])
        assert np.allclose(rre_deg(R_gt, R_est), got)  # symmetric
        with pytest.raises(ValueError, match=r"\(\*, 3, 3\)"):
            rre_deg(np.eye(4), np.eye(3))

    def test_rte(self):
        t = np.array([[1.0, 2.0, 2.0], [0.0, 0.0, 0.0]])
        assert np.allclose(rte_m(t, np.zeros(3)), [3.0, 0.0])
        with pytest.raises(ValueError, match=r"\(\*, 3\)"):
            rte_m(np.zeros(2), np.zeros(3))


class TestTrajectory:
    def test_T_rel_from_Rt_inverts_point_transform(self):
        T_w_c = trajectory(1, 5)
        T_i_j = relative_pose(T_w_c[1], T_w_c[3])
        R, t = point_transform(T_i_j)
        assert np.allclose(T_rel_from_Rt(R, t), T_i_j, atol=1e-12)
        X_i = np.array([0.3, -0.2, 7.0])  # X_j = R X_i + t: the same point in camera j
        X_w = T_w_c[1] @ np.r_[X_i, 1.0]
        assert np.allclose(invert_T(T_w_c[3]) @ X_w, np.r_[R @ X_i + t, 1.0])

    def test_accumulate_recovers_ground_truth(self):
        T_w_c = trajectory(2)
        R, t = point_transform(relative_pose(T_w_c[:-1], T_w_c[1:]))
        T_abs = accumulate_trajectory(T_rel_from_Rt(R, t))
        assert T_abs.shape == T_w_c.shape and np.array_equal(T_abs[0], np.eye(4))
        assert np.allclose(T_abs, T_w_c, atol=1e-9)
        shifted = make_T(so3_exp(np.array([0.1, 0.2, 0.3])), np.array([5.0, 1.0, 2.0])) @ T_w_c
        T_abs2 = accumulate_trajectory(relative_pose(shifted[:-1], shifted[1:]))
        assert np.allclose(T_abs2, invert_T(shifted[0]) @ shifted, atol=1e-9)  # starts at I
        assert accumulate_trajectory(np.zeros((0, 4, 4))).shape == (1, 4, 4)
        with pytest.raises(ValueError, match=r"\(N-1, 4, 4\)"):
            accumulate_trajectory(np.eye(4))


class TestAbsoluteMetrics:
    def test_against_closed_forms(self):
        T_gt = trajectory(3)
        T_est = perturb(T_gt, 4)
        m = absolute_metrics(T_gt, T_est)
        A, B = T_gt[:, :3, 3], T_est[:, :3, 3]
        R, t = umeyama_rigid(A, B)
        ate = np.sqrt(np.mean(np.sum((A - (B @ R.T + t)) ** 2, axis=1)))
        ape = np.sqrt(np.mean(np.sum((A - B) ** 2, axis=1)))
        ape_r = np.mean(arccos_angle_deg(np.swapaxes(T_gt[:, :3, :3], 1, 2) @ T_est[:, :3, :3]))
        assert abs(m["ATE_m"] - ate) < 1e-9
        assert abs(m["APE_m"] - ape) < 1e-9
        assert abs(m["APE_R_deg"] - ape_r) < 1e-6
        assert 0 < m["ATE_m"] < m["APE_m"] and m["APE_R_deg"] > 0.05

    def test_perfect_and_rigidly_moved_estimate(self):
        T_gt = trajectory(5)
        assert all(v < 1e-9 for v in absolute_metrics(T_gt, T_gt).values())
        G = make_T(so3_exp(np.array([0.0, 0.4, 0.0])), np.array([1.0, 0.0, 3.0]))
        m = absolute_metrics(T_gt, G @ T_gt)  # a rigid motion of the whole path: ATE 0, APE not
        assert m["ATE_m"] < 1e-9 and m["APE_m"] > 1.0
        with pytest.raises(ValueError, match="trajectories"):
            absolute_metrics(T_gt, T_gt[:-1])


def stereo_scene(seed: int, scale: float = 0.8, n: int = 300, n_out: int = 60, noise_px: float = 0.3):
    rng = np.random.default_rng(seed)
    R = so3_exp(np.deg2rad([0.5, -1.5, 0.2]))
    t_unit = np.array([0.05, 0.01, 1.0]) / np.linalg.norm([0.05, 0.01, 1.0])
    P_i = np.c_[rng.uniform(-10, 10, n), rng.uniform(-2, 2, n), rng.uniform(4, 40, n)]
    X_j = P_i @ R.T + scale * t_unit
    x = X_j @ K.T
    x_j = x[:, :2] / x[:, 2:] + rng.normal(0, noise_px, (n, 2))
    x_j[:n_out] = rng.uniform([0, 0], [1226, 370], (n_out, 2))  # wrong matches / bad depth
    return P_i, x_j, R, t_unit


class TestScale:
    def test_stereo_scale_recovers_metric_translation(self):
        P_i, x_j, R, t_unit = stereo_scene(0)
        s, inl = stereo_scale(P_i, x_j, K, R, t_unit)
        assert abs(s - 0.8) < 0.008
        assert inl.shape == (len(P_i),) and inl[:60].sum() < 6 and inl[60:].mean() > 0.9
        s2, _ = stereo_scale(P_i, x_j, K, R, 3.0 * t_unit)  # the norm of t_unit is divided out
        assert abs(s2 - s) < 1e-9
        s_neg, _ = stereo_scale(P_i, x_j, K, R, -t_unit)
        assert abs(s_neg + s) < 1e-6  # the points put the camera behind -t
        t = scale_translation(t_unit, s)
        assert abs(np.linalg.norm(t) - s) < 1e-12 and abs(oracle_scale(0.8 * t_unit) - 0.8) < 1e-12

    def test_stereo_scale_exact_without_noise(self):
        P_i, x_j, R, t_unit = stereo_scene(1, scale=1.7, n_out=0, noise_px=0.0)
        s, inl = stereo_scale(P_i, x_j, K, R, t_unit)
        assert abs(s - 1.7) < 1e-9 and inl.all()

    def test_stereo_scale_ignores_static_matches_and_near_depth_errors(self):
        # 150 true matches; 90 that do not move (x_j = x_i: epipolar inliers of a forward motion,
        # all agreeing on s = 0) and 30 near points whose depth is 3x too small. A weighted median
        # of the per-point solutions follows the near and static points; the consensus does not.
        P_i, x_j, R, t_unit = stereo_scene(3, scale=1.2, n=270, n_out=0, noise_px=0.2)
        P_i[:90] *= (6.0 / P_i[:90, 2]).clip(max=1.0)[:, None]  # near, so they weigh most in a median
        x_i = P_i[:90] @ K.T
        x_j[:90] = x_i[:, :2] / x_i[:, 2:]
        P_i[90:120] /= 3.0
        s, inl = stereo_scale(P_i, x_j, K, R, t_unit)
        assert abs(s - 1.2) < 0.012
        assert inl[:120].sum() < 12 and inl[120:].mean() > 0.9

    def test_stereo_scale_undetermined(self):
        P_i, x_j, R, t_unit = stereo_scene(2)
        bad = P_i.copy()
        bad[:, 2] = -1.0  # all behind the camera: invalid lifts
        assert np.isnan(stereo_scale(bad, x_j, K, R, t_unit)[0])
        assert np.isnan(stereo_scale(P_i[:2], x_j[:2], K, R, t_unit)[0])
        assert np.isnan(stereo_scale(P_i, x_j, K, R, np.zeros(3))[0])
        with pytest.raises(ValueError, match="P_i"):
            stereo_scale(P_i[:, :2], x_j, K, R, t_unit)
        with pytest.raises(ValueError, match="max_candidates"):
            stereo_scale(P_i, x_j, K, R, t_unit, max_candidates=0)
        # fewer candidates than points: evenly spaced quantiles of the per-point scales, same answer here
        assert (
            abs(stereo_scale(P_i, x_j, K, R, t_unit, max_candidates=16)[0] - stereo_scale(P_i, x_j, K, R, t_unit)[0])
            < 1e-3
        )
        with pytest.raises(ValueError, match="non-zero"):
            scale_translation(np.zeros(3), 1.0)


class TestSampson:
    def test_against_kornia_and_zero_on_exact_matches(self):
        kornia_epi = pytest.importorskip("kornia.geometry.epipolar")
        import torch

        P_i, x_j, R, t_unit = stereo_scene(3, n_out=0, noise_px=0.0)
        x = P_i @ K.T
        x_i = x[:, :2] / x[:, 2:]
        F = fundamental_from_Rt(R, 0.8 * t_unit, K)
        assert sampson_mean(x_i, x_j, F) < 1e-12
        noisy = x_j + np.random.default_rng(0).normal(0, 1.0, x_j.shape)
        ref = kornia_epi.sampson_epipolar_distance(*(torch.from_numpy(a)[None] for a in (x_i, noisy, F)), squared=True)
        got = sampson_mean(x_i, noisy, F)
        assert abs(got - float(ref.mean())) < 1e-9 * max(1.0, got)
        assert 0.3 < got < 3.0  # ~ sigma^2 of the noise component across the lines
        assert np.isnan(sampson_mean(np.zeros((0, 2)), np.zeros((0, 2)), F))


def test_ate_is_nan_not_an_exception_for_a_degenerate_estimate():
    """A row whose every pair failed stays at the identity: evo cannot align it (ATE NaN), the
    unaligned APE is still defined."""
    from epidiff.eval.metrics import absolute_metrics

    T_gt = np.tile(np.eye(4), (5, 1, 1))
    T_gt[:, 0, 3] = np.arange(5.0)
    T_gt[:, 2, 3] = np.arange(5.0) ** 2
    m = absolute_metrics(T_gt, np.tile(np.eye(4), (5, 1, 1)))
    assert np.isnan(m["ATE_m"]) and m["APE_m"] > 0
