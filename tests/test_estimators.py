"""Robust estimators (RANSAC, MAGSAC, MAGSAC++) on synthetic two-view scenes and real KITTI 06."""

from __future__ import annotations


import numpy as np
import pytest

from epidiff.errors import ConfigError
from epidiff.estimators import (
    ESTIMATORS,
    EstimatorResult,
    MagsacConfig,
    MagsacEstimator,
    MagsacPPEstimator,
    RansacEstimator,
    make_estimator,
    recover_pose_cv2,
)
from epidiff.geometry.epipolar import essential_from_Rt, fundamental_from_essential, sampson_distance
from epidiff.geometry.se3 import so3_exp

NAMES = ["RANSAC", "MAGSAC", "MAGSAC++"]
K_SYN = np.array([[700.0, 0.0, 610.0], [0.0, 700.0, 185.0], [0.0, 0.0, 1.0]])
W_SYN, H_SYN = 1226, 370


def angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Independent closed form: arccos((tr(R_a^T R_b) - 1) / 2) in degrees."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def two_view_scene(seed: int, n_in: int = 400, n_out: int = 130, noise_px: float = 0.3):
    """Points in front of both cameras, X_1 = R X_0 + t; outliers are uniform in image 1."""
    rng = np.random.default_rng(seed)
    R = so3_exp(np.deg2rad([0.8, 2.5, -0.5]))
    t = np.array([0.08, -0.03, 1.0])
    t /= np.linalg.norm(t)
    X0 = np.c_[rng.uniform(-12, 12, n_in), rng.uniform(-3, 3, n_in), rng.uniform(6, 40, n_in)]
    X1 = X0 @ R.T + t

    def proj(X):
        x = X @ K_SYN.T
        return x[:, :2] / x[:, 2:]

    x0 = proj(X0) + rng.normal(0, noise_px, (n_in, 2))
    x1 = proj(X1) + rng.normal(0, noise_px, (n_in, 2))
    o0 = rng.uniform([0, 0], [W_SYN, H_SYN], (n_out, 2))
    o1 = rng.uniform([0, 0], [W_SYN, H_SYN], (n_out, 2))
    perm = rng.permutation(n_in + n_out)
    is_in = np.r_[np.ones(n_in, bool), np.zeros(n_out, bool)][perm]
    return np.r_[x0, o0][perm], np.r_[x1, o1][perm], R, t, is_in


@pytest.fixture(scope="module")
def scene():
    return two_view_scene(seed=1)


@pytest.mark.parametrize("name", NAMES)
def test_recovers_pose_and_inliers(scene, name):
    x0, x1, R, t, is_in = scene
    res = make_estimator(name).estimate(x0, x1, K_SYN, image_size_hw=(H_SYN, W_SYN))
    assert res.ok, res.status
    assert res.status == "ok"
    assert angle_deg(res.R, R) < 0.5
    assert np.degrees(np.arccos(np.clip(res.t @ t, -1, 1))) < 3.0  # same sign: X_1 = R X_0 + t
    assert abs(np.linalg.norm(res.t) - 1.0) < 1e-12
    recall = np.count_nonzero(res.inliers & is_in) / is_in.sum()
    precision = np.count_nonzero(res.inliers & is_in) / max(res.n_inliers, 1)
    assert recall > 0.9 and precision > 0.9, (recall, precision)
    assert res.n_in_front >= 0.9 * is_in.sum()
    # E follows the SPEC convention x1_n^T E x0_n = 0 and equals [t]x R of the returned pose.
    E_pose = essential_from_Rt(res.R, res.t)
    En = res.E / np.linalg.norm(res.E)
    Ep = E_pose / np.linalg.norm(E_pose)
    assert min(np.abs(En - Ep).max(), np.abs(En + Ep).max()) < 1e-6
    d = sampson_distance(x0[is_in], x1[is_in], fundamental_from_essential(res.E, K_SYN))
    assert np.median(d) < 1.0


def test_pymagsac_point_order_convention(scene):
    """pymagsac: correspondences [x0 | x1] give E with x1^T E x0 = 0 (not the transpose)."""
    import pymagsac

    x0, x1, R, t, is_in = scene
    E, mask = pymagsac.findEssentialMatrix(
        np.ascontiguousarray(np.c_[x0, x1]), K_SYN, K_SYN, W_SYN, H_SYN, W_SYN, H_SYN,
        np.zeros(0), sampler=0, use_magsac_plus_plus=False, sigma_th=1.0,
    )  # fmt: skip
    F = fundamental_from_essential(E, K_SYN)
    good = np.median(sampson_distance(x0[is_in], x1[is_in], F))
    swapped = np.median(sampson_distance(x1[is_in], x0[is_in], F))
    assert good < 1.0 < 100 * good < swapped


def test_estimators_differ_on_noisy_data():
    """They are different algorithms: on noisy data their E matrices and inlier sets differ."""
    x0, x1, R, t, _ = two_view_scene(seed=5, noise_px=1.5)
    results = {n: make_estimator(n).estimate(x0, x1, K_SYN) for n in NAMES}
    assert all(r.ok for r in results.values()), {n: r.status for n, r in results.items()}
    Es = {}
    for n, r in results.items():  # unit Frobenius norm, sign fixed by the largest entry
        Es[n] = r.E / np.linalg.norm(r.E) * np.sign(r.E.ravel()[np.argmax(np.abs(r.E))])
    for a in NAMES:
        for b in NAMES:
            if a < b:
                assert np.abs(Es[a] - Es[b]).max() > 1e-6, (a, b)
                assert (results[a].inliers != results[b].inliers).any() or angle_deg(results[a].R, results[b].R) > 1e-6
    assert all(angle_deg(r.R, R) < 1.0 for r in results.values())


@pytest.mark.parametrize("cls", [RansacEstimator, MagsacPPEstimator, MagsacEstimator])
def test_non_contiguous_K(scene, cls):
    """SPEC 3.8: a P[:, :3] view as K must work through the interface (made contiguous)."""
    x0, x1, R, _, _ = scene
    P = np.hstack([K_SYN, np.array([[-379.8], [0.0], [0.0]])])
    K_view = P[:, :3]
    assert not K_view.flags["C_CONTIGUOUS"]
    res = cls().estimate(x0[::-1][::-1], x1, K_view)  # also a (contiguous) reversed view
    assert res.ok, res.status
    assert angle_deg(res.R, R) < 0.5
    res_f32 = cls().estimate(x0.astype(np.float32), x1.astype(np.float32), K_view.astype(np.float32))
    assert res_f32.ok, res_f32.status


@pytest.mark.parametrize("name", NAMES)
def test_failures_are_flagged_not_raised(scene, name):
    x0, x1, *_ = scene
    est = make_estimator(name)
    few = est.estimate(x0[:4], x1[:4], K_SYN)
    assert not few.ok and "too few" in few.status and few.R is None and few.t is None
    assert few.inliers.shape == (4,) and not few.inliers.any()
    none = est.estimate(np.zeros((0, 2)), np.zeros((0, 2)), K_SYN)
    assert not none.ok and none.inliers.shape == (0,)
    still = est.estimate(x0, x0.copy(), K_SYN)  # zero motion: translation undefined
    assert not still.ok and "degenerate" in still.status and still.E is None
    bad = x1.copy()
    bad[3] = np.nan
    nan = est.estimate(x0, bad, K_SYN)
    assert not nan.ok and "non-finite" in nan.status
    with pytest.raises(ValueError, match="x1 must have the shape"):
        est.estimate(x0, x1[:-1], K_SYN)
    with pytest.raises(ValueError, match="K must be"):
        est.estimate(x0, x1, np.eye(4))


def test_stacked_essential_matrices_pick_the_consistent_one(scene):
    """OpenCV may return k stacked solutions (3k x 3): the one with most inliers / chirality wins."""
    x0, x1, R, t, is_in = scene
    E_true = essential_from_Rt(R, t)
    E_bad1 = essential_from_Rt(so3_exp(np.array([0.0, 0.3, 0.0])) @ R, t)
    E_bad2 = essential_from_Rt(R, np.array([1.0, 0.0, 0.0]))
    everyone = np.ones(len(x0), bool)
    res = recover_pose_cv2(np.vstack([E_bad1, E_true, E_bad2]), x0, x1, K_SYN, everyone, 1.0)
    assert res.ok, res.status
    assert np.allclose(res.E, E_true)
    assert angle_deg(res.R, R) < 1e-6
    assert np.count_nonzero(res.inliers & ~is_in) < 0.1 * is_in.sum()
    assert recover_pose_cv2(np.zeros((6, 3)), x0, x1, K_SYN, everyone, 1.0).ok is False
    assert "shape" in recover_pose_cv2(np.zeros((4, 3)), x0, x1, K_SYN, everyone, 1.0).status
    # A minimal 5-point input through OpenCV (which may stack solutions) does not raise.
    five = RansacEstimator().estimate(x0[is_in][:5], x1[is_in][:5], K_SYN)
    assert isinstance(five, EstimatorResult)


def test_registry_and_configs():
    assert set(NAMES) <= set(ESTIMATORS)
    assert isinstance(make_estimator("MAGSAC++", threshold_px=0.5), MagsacPPEstimator)
    assert make_estimator("RANSAC", prob=0.99).cfg.prob == 0.99
    with pytest.raises(ConfigError, match="known estimators.*MAGSAC"):
        make_estimator("LMEDS")
    with pytest.raises(ConfigError, match="threshold"):
        make_estimator("RANSAC", threshold=1.0)
    with pytest.raises(ConfigError, match="sampler"):
        MagsacConfig(sampler=4)
    with pytest.raises(ConfigError, match="prob"):
        make_estimator("MAGSAC", prob=1.0)


def test_eight_point_reference_is_exact_without_outliers_and_breaks_with_them():
    """The unweighted 8-point: exact on clean correspondences, far off with outliers (which is why
    the paper weights them), through the same interface as the robust estimators."""
    from epidiff.estimators import make_estimator
    from epidiff.eval.metrics import rre_deg

    rng = np.random.default_rng(3)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    P = np.c_[rng.uniform(-4, 4, 200), rng.uniform(-3, 3, 200), rng.uniform(5, 20, 200)]
    ang = np.radians(3.0)
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    t = np.array([0.3, 0.0, 1.0])
    Pj = P @ R.T + t
    x0 = (P @ K.T)[:, :2] / P[:, 2:]
    x1 = (Pj @ K.T)[:, :2] / Pj[:, 2:]
    est = make_estimator("8-point")
    clean = est.estimate(x0, x1, K)
    assert clean.ok and rre_deg(clean.R, R) < 1e-6
    assert np.allclose(clean.t / np.linalg.norm(clean.t), t / np.linalg.norm(t), atol=1e-6)
    bad = x1.copy()
    bad[:60] = rng.uniform([0, 0], [640, 480], (60, 2))
    noisy = est.estimate(x0, bad, K)
    ransac = make_estimator("MAGSAC++").estimate(x0, bad, K)
    assert ransac.ok and rre_deg(ransac.R, R) < 0.1
    assert not noisy.ok or rre_deg(noisy.R, R) > 10 * rre_deg(ransac.R, R)
    assert not est.estimate(x0[:7], x1[:7], K).ok


def test_magsac_no_model_is_a_named_failure():
    """pymagsac answers "no model" with E = 0 and no inlier; that is a failure saying so, not a
    chirality test run on a zero matrix."""
    x0, x1, *_ = two_view_scene(0)

    class NoModel:
        @staticmethod
        def findEssentialMatrix(corr, *args, **kwargs):
            return np.zeros((3, 3)), np.zeros(len(corr), bool), 0

    est = MagsacEstimator()
    est._pymagsac = NoModel()
    out = est.estimate(x0, x1, K_SYN)
    assert not out.ok and "pymagsac: no model" in out.status


def test_lo_ransac_row_takes_its_threshold_from_notebook_05(scene):
    """The estimator "LO-RANSAC" (OpenCV USAC_DEFAULT) recovers the pose, and its threshold set in notebook 05's
    ``part_options`` reaches the estimator the row "SIFT + LO-RANSAC" is evaluated with."""
    from epidiff.config import merge_parameters
    from epidiff.eval.methods import TABLE_I_ROWS, TABLE_II_ROWS
    from epidiff.eval.params import check_methods
    from epidiff.eval.parts import Parts, PartsConfig

    x0, x1, R, t, is_in = scene
    res = make_estimator("LO-RANSAC").estimate(x0, x1, K_SYN)
    assert res.ok, res.status
    assert angle_deg(res.R, R) < 0.5 and np.degrees(np.arccos(np.clip(res.t @ t, -1, 1))) < 3.0
    assert np.count_nonzero(res.inliers & is_in) > 0.9 * is_in.sum()
    assert np.count_nonzero(res.inliers & ~is_in) < 0.1 * is_in.sum()
    # the notebook's parameter, merged as papermill's -y 'part_options: {LO-RANSAC: {threshold_px: 3}}'
    row = "SIFT + LO-RANSAC"
    assert check_methods(row, "I") == [row] and row not in TABLE_I_ROWS + TABLE_II_ROWS
    noisy = two_view_scene(seed=5, noise_px=1.5)
    inliers = {}
    for thr in (0.5, 3.0):
        params = merge_parameters({"part_options": {"LO-RANSAC": {"threshold_px": thr}}}, "05_eval_kitti")
        est = Parts(PartsConfig(options=params["part_options"])).estimator("LO-RANSAC")
        assert est.cfg.threshold_px == thr
        out = est.estimate(noisy[0], noisy[1], K_SYN)
        assert out.ok, out.status
        inliers[thr] = out.n_inliers
    assert inliers[0.5] < inliers[3.0]  # the threshold is the one used
    with pytest.raises(ConfigError, match="threshold_px"):
        Parts(PartsConfig(options={"LO-RANSAC": {"threshold_px": 0.0}})).estimator("LO-RANSAC")
