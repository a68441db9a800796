"""The robust fit of an essential matrix on its manifold (``epidiff.geometry.refine``)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import essential_from_Rt, fundamental_from_essential, sampson_distance
from epidiff.geometry.refine import refine_essential, robust_sampson_cost
from epidiff.geometry.se3 import rotation_angle_deg
from epidiff.geometry.solvers import decompose_essential
from epidiff.train.tasks.synthetic import BoxScene, two_view
from helpers import noisy_box_pair


def _pair(seed: int, outliers: float = 0.2, sigma_px: float = 0.7):
    v, x0, x1, _ = noisy_box_pair(seed, outliers, sigma_px)
    return v, x0, x1


def _turned(v, seed: int, deg: float) -> np.ndarray:
    """The essential matrix of the true motion, rotation turned by ``deg`` and t tilted."""
    rng = np.random.default_rng(100 + seed)
    axis = rng.normal(size=3)
    dR = cv2.Rodrigues(np.radians(deg) * axis / np.linalg.norm(axis))[0]
    t = v.t / np.linalg.norm(v.t) + rng.normal(0, 0.05, 3)
    return essential_from_Rt(dR @ v.R, t / np.linalg.norm(t))


def _rot_err(E: np.ndarray, R_gt: np.ndarray) -> float:
    Rs, _ = decompose_essential(E)
    return float(min(rotation_angle_deg(R.T @ R_gt) for R in Rs))


def _e_dist(E: np.ndarray, E_gt: np.ndarray) -> float:
    a, b = E / np.linalg.norm(E), E_gt / np.linalg.norm(E_gt)
    return float(min(np.linalg.norm(a - b), np.linalg.norm(a + b)))


@pytest.mark.parametrize("seed", [0, 1])
def test_noiseless_recovers_the_true_essential_matrix(seed):
    v = two_view(np.random.default_rng(seed), 200, BoxScene(y_half=5.0), rot_sigma=0.05, t_sigma=0.3)
    E = refine_essential(_turned(v, seed, 2.0), v.x0, v.x1, v.K, max_evals=50)
    assert _e_dist(E, essential_from_Rt(v.R, v.t)) < 1e-6
    assert float(sampson_distance(v.x0, v.x1, fundamental_from_essential(E, v.K)).max()) < 1e-10
    np.testing.assert_allclose(np.linalg.svd(E, compute_uv=False), [1.0, 1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_with_outliers_reaches_the_robust_optimum(seed):
    v, x0, x1 = _pair(seed)
    E0 = _turned(v, seed, 1.0)  # a network's near solve (the fit is local: it needs a start in the basin)
    E = refine_essential(E0, x0, x1, v.K, max_evals=50)
    E_gt = essential_from_Rt(v.R, v.t)
    # a minimum of the robust cost: no higher than the start or than the true motion's cost
    assert robust_sampson_cost(E, x0, x1, v.K) <= robust_sampson_cost(E0, x0, x1, v.K)
    assert robust_sampson_cost(E, x0, x1, v.K) <= robust_sampson_cost(E_gt, x0, x1, v.K)
    # independent reference: OpenCV's USAC MAGSAC++ (local optimisation and a final polish)
    E_cv, _ = cv2.findEssentialMat(x0, x1, v.K, cv2.USAC_MAGSAC, 0.999, 1.0)
    assert robust_sampson_cost(E, x0, x1, v.K) <= robust_sampson_cost(E_cv[:3], x0, x1, v.K)
    e0, e, ecv = _rot_err(E0, v.R), _rot_err(E, v.R), _rot_err(E_cv[:3], v.R)
    assert e < 0.5 * e0, (e0, e)
    # same accuracy class as OpenCV's (0.05-0.08 deg here); noise moves the optimum ~0.1 deg
    assert e < max(4 * ecv, 0.25), (e, ecv)


def test_two_cameras():
    # image j seen by another camera (focal 600, shifted centre): exact recovery with K1
    v = two_view(np.random.default_rng(7), 200, BoxScene(y_half=5.0), rot_sigma=0.05, t_sigma=0.3)
    K1 = np.array([[600.0, 0.0, 300.0], [0.0, 600.0, 250.0], [0.0, 0.0, 1.0]])
    x1 = (np.hstack([v.x1, np.ones((len(v.x1), 1))]) @ np.linalg.inv(v.K).T @ K1.T)[:, :2]
    E = refine_essential(_turned(v, 7, 2.0), v.x0, x1, v.K, max_evals=50, K1=K1)
    assert _e_dist(E, essential_from_Rt(v.R, v.t)) < 1e-6
    assert robust_sampson_cost(E, v.x0, x1, v.K, K1=K1) < 1e-12


def test_weights_zero_leave_correspondences_out():
    v, x0, x1 = _pair(4, outliers=0.0, sigma_px=0.3)
    x1_bad = x1.copy()
    x1_bad[:40] += 25.0  # gross errors on the first 40
    w = np.ones(len(x0))
    w[:40] = 0.0
    start = _turned(v, 4, 1.0)
    E_w = refine_essential(start, x0, x1_bad, v.K, w, max_evals=50)
    E_clean = refine_essential(start, x0[40:], x1[40:], v.K, max_evals=50)
    assert _e_dist(E_w, E_clean) < 1e-5


def test_never_raises_the_cost():
    v, x0, x1 = _pair(5)
    E1 = refine_essential(_turned(v, 5, 1.0), x0, x1, v.K, max_evals=50)
    E2 = refine_essential(E1, x0, x1, v.K, max_evals=1)  # already at the minimum
    # E1 re-projected (up to sign): the same cost up to rounding
    assert robust_sampson_cost(E2, x0, x1, v.K) <= robust_sampson_cost(E1, x0, x1, v.K) * (1 + 1e-12)
    E3 = refine_essential(E1, x0, x1, v.K, max_evals=20)  # no step can lower it: E1 itself
    assert robust_sampson_cost(E3, x0, x1, v.K) <= robust_sampson_cost(E1, x0, x1, v.K) * (1 + 1e-12)


def test_bad_input_names_the_problem():
    v, x0, x1 = _pair(6)
    E = essential_from_Rt(v.R, v.t)
    with pytest.raises(ConfigError, match="x0, x1 must be"):
        refine_essential(E, x0, x1[:10], v.K)
    with pytest.raises(ConfigError, match="w must be"):
        refine_essential(E, x0, x1, v.K, w=-np.ones(len(x0)))
    with pytest.raises(ConfigError, match="sigma_px"):
        refine_essential(E, x0, x1, v.K, sigma_px=0.0)
    with pytest.raises(ConfigError, match="max_evals"):
        refine_essential(E, x0, x1, v.K, max_evals=0)
    with pytest.raises(ConfigError, match="at least 6"):
        refine_essential(E, x0[:5], x1[:5], v.K)


def test_residuals_are_the_sampson_distance():
    # each residual squared is the Sampson distance (sampson_distance, an independent
    # implementation), batched over poses or not
    from epidiff.geometry.refine import _inputs, _residuals
    from epidiff.geometry.se3 import so3_exp

    v, x0, x1 = _pair(3)
    E, h0, h1, Ki, sw = _inputs(_turned(v, 3, 1.0), x0, x1, v.K, None)
    rng = np.random.default_rng(0)
    U = so3_exp(rng.normal(0, 0.5, (7, 3)))
    V = so3_exp(rng.normal(0, 0.5, (7, 3)))
    batch = _residuals(U, V, h0, h1, Ki, sw)
    assert batch.shape == (7, len(x0))
    for k in range(7):
        assert np.allclose(batch[k], _residuals(U[k], V[k], h0, h1, Ki, sw), rtol=1e-12, atol=1e-12)
        F = fundamental_from_essential(U[k] @ np.diag([1.0, 1.0, 0.0]) @ V[k].T, v.K, v.K)
        assert np.allclose(batch[k] ** 2, sampson_distance(x0, x1, F), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_analytic_jacobian_is_the_finite_difference_one(seed):
    from epidiff.geometry.refine import _inputs, _jacobian, _residuals
    from epidiff.geometry.se3 import so3_exp

    v, x0, x1 = _pair(seed)
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.0, 1.0, len(x0))
    K1 = v.K * np.array([[1.1], [0.9], [1.0]])  # another camera for image j
    E, h0, h1, Ki, sw = _inputs(_turned(v, seed, 3.0), x0, x1, v.K, w, K1)
    U, V = so3_exp(rng.normal(0, 1, 3)), so3_exp(rng.normal(0, 1, 3))
    J = _jacobian(U, V, h0.T, h1.T, Ki, sw)
    eps = 1e-6  # central differences in the local parameters U exp([a]x), V exp([b]x)
    cols = []
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        plus = _residuals(U @ so3_exp(d[:3]), V @ so3_exp(d[3:]), h0, h1, Ki, sw)
        minus = _residuals(U @ so3_exp(-d[:3]), V @ so3_exp(-d[3:]), h0, h1, Ki, sw)
        cols.append((plus - minus) / (2 * eps))
    np.testing.assert_allclose(J, np.stack(cols, 1), rtol=1e-5, atol=1e-6 * np.abs(J).max())


@pytest.mark.parametrize("seed", [0, 1, 2, 4])
def test_reaches_the_minimum_scipy_least_squares_reaches(seed):
    # independent reference: scipy's trust-region reflective solver on the same cost and
    # parametrisation (Cauchy loss of the residuals, U0 exp([a]x), V0 exp([b]x))
    from scipy.optimize import least_squares

    from epidiff.geometry.refine import _SIGMA, _inputs, _residuals
    from epidiff.geometry.se3 import so3_exp

    v, x0, x1 = _pair(seed)
    E0 = _turned(v, seed, 1.0)
    _, h0, h1, Ki, sw = _inputs(E0, x0, x1, v.K, None)
    U0, _, V0t = np.linalg.svd(E0)
    U0, V0 = U0 * np.sign(np.linalg.det(U0)), V0t.T * np.sign(np.linalg.det(V0t))

    def fun(p):
        return _residuals(U0 @ so3_exp(p[:3]), V0 @ so3_exp(p[3:]), h0, h1, Ki, sw)

    sol = least_squares(fun, np.zeros(6), loss="cauchy", f_scale=1.0, max_nfev=200)
    E_ref = (U0 @ so3_exp(sol.x[:3])) @ _SIGMA @ (V0 @ so3_exp(sol.x[3:])).T
    E = refine_essential(E0, x0, x1, v.K, max_evals=200)
    c, c_ref = robust_sampson_cost(E, x0, x1, v.K), robust_sampson_cost(E_ref, x0, x1, v.K)
    assert abs(c - c_ref) <= 1e-6 * c_ref, (c, c_ref)
    assert _e_dist(E, E_ref) < 1e-3
