"""Refiner effect (eval.compare): rows with and without a refiner on the same pairs; evo cross-check."""

import numpy as np
import pytest

from epidiff.eval.compare import refiner_effect, refiner_effect_markdown, trajectory_relative_errors
from epidiff.eval.methods import parse_method
from epidiff.eval.metrics import accumulate_trajectory, rre_deg, rte_m
from epidiff.eval.pipeline import PairRecord, RowResult, _relative_poses
from epidiff.geometry.se3 import invert_T, make_T


def _rot(axis, deg):
    import cv2

    return cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * np.deg2rad(deg))[0]


def _gt(n=9, seed=0):
    rng = np.random.default_rng(seed)
    rel = [make_T(_rot(rng.normal(size=3), rng.uniform(0.5, 3)), rng.normal(size=3) + [0, 0, 1]) for _ in range(n - 1)]
    return accumulate_trajectory(np.stack(rel)) @ make_T(_rot([1, 2, 3], 20), [5, -1, 2])  # any origin


def _row(name, T_gt, ok, seed):
    """A row whose successful pairs are the true motion perturbed by a seeded error."""
    rng = np.random.default_rng(seed)
    T_gt = invert_T(T_gt[0]) @ T_gt
    pairs = []
    for k, good in enumerate(ok):
        T_true = invert_T(T_gt[k]) @ T_gt[k + 1]
        if not good:
            pairs.append(PairRecord(k, k + 1, False, "failed", 30, 0))
            continue
        T_est = T_true @ make_T(_rot(rng.normal(size=3), rng.uniform(0.1, 2)), 0.2 * rng.normal(size=3))
        P_est, P_true = invert_T(T_est), invert_T(T_true)
        pairs.append(
            PairRecord(
                k,
                k + 1,
                True,
                "ok",
                30,
                25,
                rre_deg=float(rre_deg(P_est[:3, :3], P_true[:3, :3])),
                rte_m=float(rte_m(P_est[:3, 3], P_true[:3, 3])),
                T_i_j=T_est,
            )
        )
    r = RowResult(parse_method(name), pairs)
    r.T_w_c = accumulate_trajectory(_relative_poses(pairs))
    r.row = {"ATE_m": 1.0 + seed}
    return r


def test_trajectory_errors_match_the_per_pair_records_and_evo_rpe():
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PosePath3D

    T_gt = _gt()
    ok = [True, False, True, True, False, False, True, True]
    row = _row("Sparse Epi Matcher + MAGSAC++", T_gt, ok, seed=3)
    rre, rte = trajectory_relative_errors(invert_T(T_gt[0]) @ T_gt, row.T_w_c)
    good = np.array(ok)
    np.testing.assert_allclose(rre[good], [p.rre_deg for p in row.pairs if p.ok], atol=1e-9)
    np.testing.assert_allclose(rte[good], [p.rte_m for p in row.pairs if p.ok], atol=1e-9)
    # independent reference: evo's RPE rotation angle over consecutive frames (every pair)
    rpe = evo_metrics.RPE(evo_metrics.PoseRelation.rotation_angle_deg, delta=1)
    rpe.process_data((PosePath3D(poses_se3=list(T_gt)), PosePath3D(poses_se3=list(row.T_w_c))))
    np.testing.assert_allclose(rre, rpe.error, atol=1e-6)
    # a failed pair repeats the previous estimated motion (identity at the start)
    T_true_1 = invert_T(T_gt[1]) @ T_gt[2]
    prev = row.pairs[0].T_i_j
    assert rre[1] == pytest.approx(float(rre_deg(invert_T(prev)[:3, :3], invert_T(T_true_1)[:3, :3])), abs=1e-9)


def test_refiner_effect_on_own_common_and_all_pairs():
    T_gt = _gt()
    ok_b = [True, False, False, True, True, False, True, False]
    ok_r = [True, True, False, True, False, True, True, True]
    base = _row("Sparse Epi Matcher + RANSAC", T_gt, ok_b, seed=1)
    ref = _row("Sparse Epi Matcher + DDPM + RANSAC", T_gt, ok_r, seed=2)
    other = _row("SIFT + RANSAC", T_gt, [True] * 8, seed=4)  # no DDPM counterpart: not reported
    (rec,) = refiner_effect([base, other, ref], T_gt, "DDPM")
    assert rec["base"] == base.spec.name and rec["refined"] == ref.spec.name and rec["estimator"] == "RANSAC"
    assert rec["failures"] == [4, 2] and rec["pairs"] == 8
    both = np.array(ok_b) & np.array(ok_r)
    assert rec["common_pairs"] == int(both.sum()) == 3
    for key, attr in (("RRE", "rre_deg"), ("RTE", "rte_m")):
        unit = "deg" if key == "RRE" else "m"
        vb = np.array([getattr(p, attr) for p in base.pairs])
        vr = np.array([getattr(p, attr) for p in ref.pairs])
        assert rec[f"{key}_{unit}"] == pytest.approx([vb[np.array(ok_b)].mean(), vr[np.array(ok_r)].mean()])
        assert rec[f"{key}_common_{unit}"] == pytest.approx([vb[both].mean(), vr[both].mean()])
    gt0 = invert_T(T_gt[0]) @ T_gt
    assert rec["RRE_all_deg"] == pytest.approx(
        [trajectory_relative_errors(gt0, r.T_w_c)[0].mean() for r in (base, ref)]
    )
    assert rec["ATE_m"] == [2.0, 3.0]
    md = refiner_effect_markdown([rec])
    assert "| RANSAC | 4 -> 2 |" in md and "3 / 8" in md
    assert refiner_effect([base, ref], T_gt, "Consensus") == []
    ref.row = {"ATE_m": float("nan")}  # every pair failed: evo cannot align, metrics.json gets null
    assert refiner_effect([base, ref], T_gt)[0]["ATE_m"] == [2.0, None]


def test_refiner_effect_rejects_rows_over_different_pairs():
    T_gt = _gt()
    base = _row("Sparse Epi Matcher + MAGSAC", T_gt, [True] * 8, seed=1)
    ref = _row("Sparse Epi Matcher + DDPM + MAGSAC", T_gt, [True] * 8, seed=2)
    ref.pairs = ref.pairs[:-1]
    with pytest.raises(ValueError, match="different pairs"):
        refiner_effect([base, ref], T_gt)


def test_repeated_runs_average_the_effect_of_each_run():
    """repeated_runs == the per-run refiner_effect records (computed here from rows built by hand)
    averaged over the runs; rows without reruns (RANSAC) stay out."""
    from epidiff.eval.compare import repeated_runs, repeats_markdown
    from epidiff.eval.pipeline import n_runs, rerun_results

    T_gt = _gt(n=12, seed=1)
    okb = [[True] * 11, [True, False] * 5 + [True], [False] + [True] * 10]
    okr = [[True] * 11, [True] * 11, [True] * 10 + [False]]
    runs_b = [_row("Sparse Epi Matcher + MAGSAC", T_gt, okb[k], seed=10 + k) for k in range(3)]
    runs_r = [_row("Sparse Epi Matcher + DDPM + MAGSAC", T_gt, okr[k], seed=20 + k) for k in range(3)]
    ransac = _row("Sparse Epi Matcher + RANSAC", T_gt, okb[0], seed=5)
    ransac_r = _row("Sparse Epi Matcher + DDPM + RANSAC", T_gt, okr[0], seed=6)
    for rows in (runs_b, runs_r):
        for r in rows:
            r.row = r.summarise(invert_T(T_gt[0]) @ T_gt)
    base, ref = runs_b[0], runs_r[0]
    base.reruns = [r.pairs for r in runs_b[1:]]
    ref.reruns = [r.pairs for r in runs_r[1:]]
    results = [ransac, base, ransac_r, ref]
    assert n_runs(results) == 3 and n_runs([ransac]) == 1
    assert rerun_results(results, 2, T_gt)[0] is ransac
    np.testing.assert_allclose(rerun_results(results, 2, T_gt)[1].T_w_c, runs_b[2].T_w_c)

    rep = repeated_runs(results, T_gt)
    assert rep["runs"] == 3 and set(rep["rows"]) == {base.spec.name, ref.spec.name}
    assert rep["rows"][base.spec.name]["failures"] == [0, 5, 1]
    (rec,) = rep["refiner_effect"]["DDPM"]  # the RANSAC pair has no repeated row
    per_run = [refiner_effect([b, r], T_gt, "DDPM")[0] for b, r in zip(runs_b, runs_r)]
    for key in ("RRE_deg", "RRE_common_deg", "RRE_all_deg", "RTE_all_m", "failures"):
        np.testing.assert_allclose(rec[key], np.mean([p[key] for p in per_run], axis=0), atol=1e-12)
    assert rec["refined_lower"]["RRE_all_deg"] == sum(p["RRE_all_deg"][1] < p["RRE_all_deg"][0] for p in per_run)
    assert rec["runs"] == 3
    md = repeats_markdown(rep)
    assert "over 3 runs" in md and base.spec.name in md and "| 2.0 -> 0.3 |" in md  # mean failures
    assert repeated_runs([ransac, ransac_r], T_gt) is None and repeats_markdown(None) == ""
    with pytest.raises(ValueError, match="run 3"):
        rerun_results(results, 3, T_gt)


def test_pipeline_redraws_only_the_estimators_that_cannot_be_seeded():
    """evaluate_sequence with repeats=3: a deterministic=False estimator is called 3 times per
    pair on the same correspondences (run 0 in the table), a seeded one once."""
    from epidiff.errors import ConfigError
    from epidiff.estimators import EstimatorResult
    from epidiff.eval.pipeline import EvalConfig, evaluate_sequence
    from epidiff.matchers.base import Correspondences

    T_gt = _gt(n=5, seed=2)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    seq = type(
        "Seq",
        (),
        {
            "T_w_c": T_gt,
            "K": K,
            "name": "fake",
            "root": "fake",
            "__len__": lambda s: 5,
            "load_left": lambda s, k: np.zeros((8, 8), np.uint8),
            "T_i_j": lambda s, i, j: invert_T(T_gt[i]) @ T_gt[j],
        },
    )()
    rng = np.random.default_rng(0)
    x = rng.uniform(50, 400, (20, 2))

    class Matcher:
        def match(self, a, b):
            return Correspondences(x0=x, x1=x + 3.0, scores=np.ones(len(x)))

    class Est:
        def __init__(self, deterministic):
            self.deterministic, self.calls, self.seen = deterministic, 0, []

        def estimate(self, x0, x1, K):
            self.calls += 1
            self.seen.append(x0.copy())
            return EstimatorResult(
                E=np.eye(3),
                R=_rot([0, 1, 0], self.calls),
                t=np.array([0, 0, 1.0]),
                inliers=np.ones(len(x0), bool),
                ok=True,
                status="ok",
            )

    ests = {"MAGSAC": Est(False), "RANSAC": Est(True)}
    rows = ["SIFT + MAGSAC", "SIFT + RANSAC"]
    res = evaluate_sequence(
        seq,
        rows,
        lambda n: Matcher(),
        lambda n: None,
        ests.__getitem__,
        None,
        EvalConfig(scale="oracle", repeats=3, progress=False),
    )
    assert ests["MAGSAC"].calls == 3 * 4 and ests["RANSAC"].calls == 4
    assert all(np.array_equal(s, x) for s in ests["MAGSAC"].seen)
    assert len(res[0].reruns) == 2 and all(len(r) == 4 for r in res[0].reruns) and res[1].reruns == []
    # each draw differs (the fake rotates by its call count), run 0 is the table's
    assert res[0].pairs[0].rre_deg != res[0].reruns[0][0].rre_deg
    assert res[0].row["RRE_deg"] == np.mean([p.rre_deg for p in res[0].pairs])
    with pytest.raises(ConfigError, match="repeats"):
        EvalConfig(repeats=0)
