"""The reweighted 8-point polish of GraphDiffSVD's selected hypothesis (``pose_irls_steps``)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import essential_from_Rt, fundamental_from_essential, sampson_distance
from epidiff.geometry.se3 import rotation_angle_deg
from epidiff.geometry.solvers import decompose_essential, weighted_eight_point
from epidiff.models.graph_svd import GraphSVDConfig
from epidiff.models.graph_svd.solver import reweighted_essential
from helpers import noisy_box_pair


def _pair(seed: int, outliers: float = 0.2, sigma_px: float = 0.7):
    v, x0, x1, bad = noisy_box_pair(seed, outliers, sigma_px)
    w = np.where(bad, 0.1, 0.9)  # imperfect weights, as a network gives: outliers not at zero
    return v, x0, x1, w


def _near_start(v, seed: int) -> np.ndarray:
    """The essential matrix of the true motion turned by about 1 deg (a network's near solve)."""
    rng = np.random.default_rng(100 + seed)
    axis = rng.normal(size=3)
    dR = cv2.Rodrigues(np.radians(1.0) * axis / np.linalg.norm(axis))[0]
    t = v.t / np.linalg.norm(v.t) + rng.normal(0, 0.05, 3)
    return essential_from_Rt(dR @ v.R, t / np.linalg.norm(t))


def _rot_err(E: np.ndarray, R_gt: np.ndarray) -> float:
    Rs, _ = decompose_essential(E)
    return float(min(rotation_angle_deg(R.T @ R_gt) for R in Rs))


def _polish(E, x0, x1, K, w, steps):
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)[None]  # noqa: E731
    out = reweighted_essential(
        t(E), t(x0), t(x1), t(K), t(w), torch.ones(1, len(x0), dtype=torch.bool), steps, 1.0, 25.0
    )
    return out[0].numpy()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_polish_approaches_the_robust_reference(seed):
    v, x0, x1, w = _pair(seed)
    E0 = _near_start(v, seed)
    E5 = _polish(E0, x0, x1, v.K, w, 5)
    # independent reference: OpenCV's USAC MAGSAC++ on the same correspondences
    E_cv, _ = cv2.findEssentialMat(x0, x1, v.K, cv2.USAC_MAGSAC, 0.999, 1.0)
    e0, e5, ecv = _rot_err(E0, v.R), _rot_err(E5, v.R), _rot_err(E_cv[:3], v.R)

    def score(E: np.ndarray) -> float:
        s = sampson_distance(x0, x1, fundamental_from_essential(E, v.K, v.K))
        return float((w * np.minimum(s, 25.0)).sum() / w.sum())

    assert score(E5) <= score(E0)
    # from 1 deg to within a few tenths of OpenCV's (~0.06 deg here): the linear solve projected onto
    # the essential manifold is not the constrained optimum that MAGSAC++'s final polish reaches
    assert e5 < 0.4 * e0, (e0, e5)
    assert e5 < max(5 * ecv, 0.3), (e5, ecv)


def test_zero_steps_is_the_single_solve():
    v, x0, x1, w = _pair(3)
    E0 = weighted_eight_point(x0, x1, w, v.K, v.K)
    np.testing.assert_array_equal(_polish(E0, x0, x1, v.K, w, 0), E0)


def test_config_checks_and_default():
    assert GraphSVDConfig().pose_irls_steps == 0  # the paper's single solve; checkpoints without the field
    with pytest.raises(ConfigError, match="pose_irls_steps"):
        GraphSVDConfig(pose_irls_steps=-1)
    with pytest.raises(ConfigError, match="pose_irls_sigma_px"):
        GraphSVDConfig(pose_irls_sigma_px=0.0)
