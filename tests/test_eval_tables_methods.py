"""Row names, table files and the evaluation on the real KITTI excerpt (SPEC 4 reference)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import papermill as pm
import pytest

from epidiff.errors import ConfigError
from epidiff.eval.methods import TABLE_I_ROWS, TABLE_II_ROWS, parse_method, slugify
from epidiff.eval.tables import read_paper_table, write_table
from epidiff.resources import PAPER_TABLES_CSV

ROOT = Path(__file__).resolve().parents[1]


def test_rows_are_the_papers_labels():
    paper_i = read_paper_table(PAPER_TABLES_CSV, "I")
    paper_ii = read_paper_table(PAPER_TABLES_CSV, "II")
    assert list(paper_i) == list(TABLE_I_ROWS)
    assert list(paper_ii) == list(TABLE_II_ROWS)


def test_parse_method_parts():
    s = parse_method("Sparse Epi Matcher + DDPM + MAGSAC++")
    assert (s.matcher, s.refiner, s.estimator) == ("Sparse Epi Matcher", "DDPM", "MAGSAC++")
    assert parse_method("Deep Fundamental Matrix").estimator == "DFM"
    assert parse_method("SIFT + RANSAC").refiner is None
    assert slugify("Sparse Epi Matcher + DDPM + MAGSAC++") == "sparse_epi_matcher__ddpm__magsacpp"
    assert len({slugify(r) for r in TABLE_I_ROWS}) == len(TABLE_I_ROWS)
    with pytest.raises(ConfigError, match="cannot parse"):
        parse_method("SIFT")


def test_write_table_has_ours_paper_and_difference(tmp_path):
    paper = read_paper_table(PAPER_TABLES_CSV, "I")
    row = {
        "method": "Sparse Epi Matcher + RANSAC",
        "RRE_deg": 1.0,
        "RTE_m": 0.1,
        "Sampson_px2": 2.0,
        "Sampson_gt_px2": 3.0,
        "ATE_m": 4.0,
        "APE_m": 5.0,
        "APE_R_deg": 6.0,
        "pairs": 9,
        "failures": 0,
    }
    ref = dict(row, method="SIFT + RANSAC")
    paths = write_table([row, ref], paper, tmp_path / "t", "caption")
    recs = list(csv.DictReader(paths[".csv"].open()))
    assert float(recs[0]["paper_RRE_deg"]) == pytest.approx(16.2001)
    assert float(recs[0]["diff_RRE_deg"]) == pytest.approx(1.0 - 16.2001)
    assert recs[1]["paper_RRE_deg"] == ""  # reference row: not in the paper
    md = paths[".md"].read_text()
    assert "Sparse Epi Matcher + RANSAC" in md and "16.2001" in md
    assert "\\begin{tabular}" in paths[".tex"].read_text()


def test_eval_kitti_on_real_excerpt_meets_spec_reference(kitti_root, tmp_path):
    """SPEC 4: SIFT + MAGSAC++ on KITTI 06 frames 0-50, GT scale: RRE <= 0.06 deg, ATE <= 0.03 m."""
    out = tmp_path / "05"
    pm.execute_notebook(
        str(ROOT / "notebooks" / "05_eval_kitti.ipynb"),
        str(tmp_path / "05.ipynb"),
        cwd=str(ROOT),
        parameters=dict(
            out_dir=str(out),
            kitti_root=str(kitti_root),
            seq=6,
            n_frames=51,
            scale="oracle",
            methods="SIFT + RANSAC;SIFT + MAGSAC++",
            table_out=str(out / "table1"),
            depth_cache=str(tmp_path / "cache"),
            repeats=1,
        ),
        progress_bar=False,
        kernel_name="python3",
    )
    m = json.loads((out / "metrics.json").read_text())
    rows = {r["method"]: r for r in m["table"]}
    ref = rows["SIFT + MAGSAC++"]
    assert ref["pairs"] == 50 and ref["failures"] == 0
    assert ref["RRE_deg"] <= 0.06
    assert ref["ATE_m"] <= 0.03
    assert ref["Sampson_gt_px2"] < 1.0
    # two estimators on the same matches give two different results (pymagsac's MAGSAC and its
    # repeated draws: the ci profile's run, tests/test_notebooks_run.py)
    assert set(rows) == {"SIFT + RANSAC", "SIFT + MAGSAC++"}
    assert rows["SIFT + RANSAC"]["RRE_deg"] != ref["RRE_deg"]


def test_sampson_columns_paper_definition_inliers_and_gt_f():
    """Sampson (px^2) is the mean over every correspondence handed to the estimator under the F it
    returns (the paper's column); "Sampson inliers" the same over its inliers; GT-F under the true F.
    Checked against OpenCV's cv2.sampsonDistance."""
    import cv2
    import numpy as np

    from epidiff.estimators.base import EstimatorResult
    from epidiff.eval.pipeline import EvalConfig, _estimate_pair
    from epidiff.geometry.epipolar import essential_from_Rt, fundamental_from_essential
    from epidiff.geometry.se3 import invert_T, make_T

    rng = np.random.default_rng(0)
    K = np.array([[700.0, 0, 600], [0, 700, 180], [0, 0, 1]])
    ang = 0.02
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    t = np.array([0.05, 0.0, -1.0])
    X = np.c_[rng.uniform(-10, 10, 80), rng.uniform(-2, 2, 80), rng.uniform(5, 40, 80)]
    x0 = (X @ K.T)[:, :2] / X[:, 2:]
    Xj = X @ R.T + t
    x1 = (Xj @ K.T)[:, :2] / Xj[:, 2:]
    x1[:20] += rng.normal(0, 30, (20, 2))  # 20 outliers
    inl = np.ones(80, bool)
    inl[:20] = False
    # an estimate slightly off the truth
    ang2 = ang + 0.002
    R2 = np.array([[np.cos(ang2), 0, np.sin(ang2)], [0, 1, 0], [-np.sin(ang2), 0, np.cos(ang2)]])
    t2 = np.array([0.06, 0.0, -1.0]) / np.linalg.norm([0.06, 0.0, -1.0])
    E2 = essential_from_Rt(R2, t2)

    class _Fixed:
        def estimate(self, a, b, K, **kw):
            return EstimatorResult(E2, R2, t2, inl.copy(), True, "ok")

    from epidiff.matchers.base import Correspondences

    T_i_j = invert_T(make_T(R, t))  # camera j in camera i
    F_est = fundamental_from_essential(E2, K)
    F_gt = fundamental_from_essential(essential_from_Rt(R, t), K)
    rec = _estimate_pair(
        _Fixed(),
        Correspondences(x0=x0, x1=x1, scores=np.ones(80)),
        K,
        0,
        1,
        T_i_j,
        F_gt,
        None,
        EvalConfig(scale="oracle"),
    )

    def cv(F, a, b):
        h = lambda p: np.c_[p, np.ones(len(p))].astype(np.float64)  # noqa: E731
        return np.array([cv2.sampsonDistance(h(a)[k : k + 1].T, h(b)[k : k + 1].T, F) for k in range(len(a))])

    assert rec.ok and rec.n_corr == 80 and rec.n_used == 60
    np.testing.assert_allclose(rec.sampson_px2, cv(F_est, x0, x1).mean(), rtol=1e-9)
    np.testing.assert_allclose(rec.sampson_inliers_px2, cv(F_est, x0[inl], x1[inl]).mean(), rtol=1e-9)
    np.testing.assert_allclose(rec.sampson_gt_px2, cv(F_gt, x0[inl], x1[inl]).mean(), rtol=1e-9, atol=1e-18)
    assert rec.sampson_gt_px2 < 1e-18  # exact inliers under the true F
    assert rec.sampson_px2 > 10 * rec.sampson_inliers_px2  # the outliers count in the paper's column
