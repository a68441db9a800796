"""DSAC and Deep Fundamental Matrix baselines: models, tasks, estimators (fast, CPU).

References: closed forms (the log-probability of uniform draws without replacement, the sign /
scale invariance of the essential distance), a synthetic two-view scene with known pose (noise
and 35% outliers), the unweighted 8-point and OpenCV RANSAC on the same correspondences.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from epidiff.errors import CheckpointError, ConfigError
from epidiff.estimators import ESTIMATORS, make_estimator, recover_pose_cv2
from epidiff.estimators.learned import dfm_estimator, dsac_estimator  # noqa: F401  (register DSAC, DFM)
from epidiff.eval.metrics import rre_deg
from epidiff.geometry.epipolar import essential_from_Rt
from epidiff.geometry.solvers import weighted_eight_point, weighted_eight_point_torch
from epidiff.models.dfm import DeepFundamentalMatrix, DFMConfig, essential_distance, pixel_sampson
from epidiff.models.dsac import DSAC, DSACConfig, sample_minimal_sets
from epidiff.train import TrainConfig, train
from epidiff.train.tasks.baselines_task import DFMTask, DSACTask, synthetic_pairs

DATA = dict(
    data="synthetic",
    synthetic_pairs=64,
    synthetic_points=128,
    max_corr=128,
    sigma_px=0.5,
    outlier_fraction=0.35,
    val_fraction=0.25,
)


def _batch(B: int = 2, N: int = 40, seed: int = 0) -> tuple[torch.Tensor, ...]:
    pairs = synthetic_pairs(B, N, seed)
    x0 = torch.from_numpy(np.stack([p.x0 for p in pairs]))
    x1 = torch.from_numpy(np.stack([p.x1 for p in pairs]))
    K = torch.from_numpy(np.stack([p.K for p in pairs]))
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[1, 30:] = False
    return x0, x1, K, mask


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Both models trained briefly on the synthetic scenes; best checkpoints and the tasks."""
    torch.set_num_threads(1)
    d = tmp_path_factory.mktemp("baselines")
    out = {}
    for name, cls, model, epochs in (("dsac", DSACTask, {"hypotheses": 32}, 3), ("dfm", DFMTask, {}, 8)):
        task = cls({**DATA, "model": model})
        res = train(
            task,
            TrainConfig(epochs=epochs, batch_size=8, lr=1e-3, seed=0, ckpt_out=str(d / f"{name}.pt")),
            progress=False,
        )
        out[name] = (task, res)
    return out


def test_shapes() -> None:
    x0, x1, K, mask = _batch()
    torch.manual_seed(0)
    o = DSAC(DSACConfig(hypotheses=16, hidden=16, blocks=1))(x0, x1, K, mask)
    assert o["E"].shape == (2, 3, 3) and o["E_h"].shape == (2, 16, 3, 3) and o["idx"].shape == (2, 16, 8)
    assert o["p"].shape == o["scores"].shape == o["log_q"].shape == (2, 16)
    assert torch.allclose(o["p"].sum(-1), torch.ones(2, dtype=torch.float64))
    assert (o["idx"][1] < 30).all(), "padded correspondences must never be sampled"
    assert o["w"][1, 30:].abs().max() == 0 and o["soft_inliers"][1, 30:].abs().max() == 0
    o = DeepFundamentalMatrix(DFMConfig(iterations=3, hidden=16, blocks=1))(x0, x1, K, mask)
    assert o["E"].shape == (3, 2, 3, 3) and o["w"].shape == o["residual"].shape == (3, 2, 40)
    assert (o["w"] > 0).all(dim=-1)[:, 0].all() and (o["w"] < 1).all() and o["w"][:, 1, 30:].abs().max() == 0
    assert torch.isfinite(o["E"]).all()
    with pytest.raises(ConfigError, match=">= 8 valid"):
        DeepFundamentalMatrix()(x0[:, :7], x1[:, :7], K, mask[:, :7])


def test_sampling_log_prob_closed_form_and_determinism() -> None:
    N, H = 20, 50
    q = torch.full((1, N), 1.0 / N, dtype=torch.float64)
    idx, log_q = sample_minimal_sets(q, H, 8, torch.Generator().manual_seed(3))
    ref = -sum(math.log(N - m) for m in range(8))  # uniform ordered draw without replacement
    assert torch.allclose(log_q, torch.full_like(log_q, ref))
    assert all(len(set(r.tolist())) == 8 for r in idx[0])
    idx2, _ = sample_minimal_sets(q, H, 8, torch.Generator().manual_seed(3))
    assert torch.equal(idx, idx2)
    # DSAC forward: same generator seed -> same hypotheses and estimate; eval mode is seeded itself
    x0, x1, K, mask = _batch()
    torch.manual_seed(0)
    m = DSAC(DSACConfig(hypotheses=16, hidden=16, blocks=1)).eval()
    a, b = m(x0, x1, K, mask), m(x0, x1, K, mask)
    assert torch.equal(a["idx"], b["idx"]) and torch.equal(a["E"], b["E"])


def _noisy_outlier_batch():
    """8 synthetic pairs of 200 matches: short forward motions, 1 px noise, 20 % uniform outliers."""
    rng = np.random.default_rng(0)
    pairs = [p for seed in (0, 4) for p in synthetic_pairs(4, 200, seed)]
    x0 = torch.from_numpy(np.stack([p.x0 for p in pairs]))
    x1 = np.stack([p.x1 for p in pairs]) + rng.normal(0.0, 1.0, (8, 200, 2))
    x1[:, :40] = rng.uniform([0, 0], [640, 480], (8, 40, 2))
    x1, K = torch.from_numpy(x1), torch.from_numpy(np.stack([p.K for p in pairs]))
    return x0, x1, K, torch.ones(8, 200, dtype=torch.bool)


def test_dsac_refinement_never_scores_below_the_selected_hypothesis() -> None:
    # an untrained network, short forward motions, 1 px noise and 20 % uniform outliers (where an
    # unguarded least-squares refinement lost a quarter of the score): the final E's weighted soft
    # inlier score (step 3) is at least the arg-max hypothesis' one, and is that hypothesis when
    # refinement is off
    x0, x1, K, mask = _noisy_outlier_batch()
    for steps in (0, 2):
        torch.manual_seed(0)
        m = DSAC(DSACConfig(hypotheses=32, hidden=16, blocks=1, refine_steps=steps)).eval()
        with torch.no_grad():
            o = m(x0, x1, K, mask)
        final = (o["soft_inliers"] * o["w"]).sum(-1) / o["w"].sum(-1)
        selected = o["scores"].gather(1, o["best"][:, None])[:, 0]
        assert (final >= selected - 1e-12).all()
        if steps == 0:
            assert torch.equal(o["E"], o["E_h"][torch.arange(8), o["best"]])


def test_essential_distance_sign_and_scale() -> None:
    E = torch.randn(4, 3, 3, dtype=torch.float64)
    assert torch.allclose(essential_distance(-3.0 * E, E), torch.zeros(4, dtype=torch.float64), atol=1e-12)
    G = torch.randn(4, 3, 3, dtype=torch.float64)
    u = lambda M: M / M.flatten(-2).norm(dim=-1)[..., None, None]  # noqa: E731
    ref = torch.minimum((u(E) - u(G)).flatten(-2).norm(dim=-1), (u(E) + u(G)).flatten(-2).norm(dim=-1))
    assert torch.allclose(essential_distance(2.0 * E, G), ref)


def test_dfm_gradient_finite() -> None:
    x0, x1, K, mask = _batch()
    torch.manual_seed(0)
    m = DeepFundamentalMatrix(DFMConfig(iterations=2, hidden=16, blocks=1))
    pairs = synthetic_pairs(2, 40, 0)
    E_gt = torch.from_numpy(np.stack([essential_from_Rt(p.R, p.t) for p in pairs]))
    loss = m.loss(m(x0, x1, K, mask), {"x0": x0, "x1": x1, "K": K, "mask": mask, "E_gt": E_gt})
    loss["total"].sum().backward()
    grads = [p.grad for p in m.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert loss["virt"].max() < 0.05, "noise-free data: ground-truth-consistent 8-point is near exact"


def _rre_table(task, est) -> dict[str, float]:
    val, ran = task.val_dataset(), make_estimator("RANSAC")
    r: dict[str, list[float]] = {"model": [], "8pt": [], "RANSAC": []}
    for k in range(len(val)):
        it = val[k]
        m = it["mask"].numpy()
        x0, x1, K, Rg = it["x0"].numpy()[m], it["x1"].numpy()[m], it["K"].numpy(), it["R_gt"].numpy()
        E8 = weighted_eight_point(x0, x1, None, K0=K)
        for key, o in (
            ("model", est.estimate(x0, x1, K)),
            ("RANSAC", ran.estimate(x0, x1, K)),
            ("8pt", recover_pose_cv2(E8, x0, x1, K, np.ones(len(x0), bool), 2.0)),
        ):
            r[key].append(float(rre_deg(o.R, Rg)) if o.ok else 180.0)
    return {k: float(np.mean(v)) for k, v in r.items()}


@pytest.mark.parametrize("name", ["DSAC", "DFM"])
def test_trained_beats_unweighted_eight_point(trained: dict, name: str) -> None:
    task, res = trained[name.lower()]
    assert np.isfinite(res.best_val)
    est = make_estimator(name, checkpoint=str(res.best_path))
    rre = _rre_table(task, est)
    print(f"{name} held-out mean RRE (deg): {rre}")
    assert rre["model"] < 0.5 * rre["8pt"], rre


@pytest.mark.parametrize("name", ["DSAC", "DFM"])
def test_checkpoint_round_trip(trained: dict, name: str) -> None:
    task, res = trained[name.lower()]
    assert name in ESTIMATORS
    est = make_estimator(name, checkpoint=str(res.best_path))
    saved = torch.load(res.best_path, map_location="cpu", weights_only=True)["model"]
    got = est.model.state_dict()
    assert set(saved) == set(got) and all(torch.equal(saved[k], got[k]) for k in saved)
    it = task.val_dataset()[0]
    m = it["mask"].numpy()
    a = est.estimate(it["x0"].numpy()[m], it["x1"].numpy()[m], it["K"].numpy())
    b = make_estimator(name, checkpoint=str(res.best_path)).estimate(
        it["x0"].numpy()[m], it["x1"].numpy()[m], it["K"].numpy()
    )
    assert a.ok and b.ok and np.array_equal(a.E, b.E) and np.array_equal(a.R, b.R)
    other = trained["dfm" if name == "DSAC" else "dsac"][1].best_path
    with pytest.raises(CheckpointError, match="expected"):
        make_estimator(name, checkpoint=str(other))
    with pytest.raises(ConfigError, match="checkpoint"):
        make_estimator(name)


@pytest.mark.parametrize("name", ["DSAC", "DFM"])
def test_degenerate_inputs_flagged(trained: dict, name: str) -> None:
    est = make_estimator(name, checkpoint=str(trained[name.lower()][1].best_path))
    p = synthetic_pairs(1, 64, 5)[0]
    cases = {
        "few": (p.x0[:7], p.x1[:7]),
        "zero motion": (p.x0, p.x0.copy()),
        "nan": (np.where(np.arange(64)[:, None] == 3, np.nan, p.x0), p.x1),
    }
    for label, (a, b) in cases.items():
        r = est.estimate(a, b, p.K)
        assert not r.ok and r.status != "ok" and r.E is None and r.inliers.shape == (len(a),), label
    # all learned weights ~0: flagged, no NaN, no exception
    with torch.no_grad():
        for net in [est.model.net] if name == "DSAC" else est.model.nets:
            net.out.bias.fill_(-1e4)
    r = est.estimate(p.x0, p.x1, p.K)
    assert not r.ok and "degenerate" in r.status and r.E is None, r.status


def _true_then_wrong_iterations(inlier_px: float):
    """A synthetic pair and DFM outputs of three iterations: iteration 0 the true E with every
    residual inside ``inlier_px``, iterations 1 and 2 a wrong E with 10 residuals inside."""
    p = synthetic_pairs(1, 64, 6)[0]
    E_gt = torch.from_numpy(essential_from_Rt(p.R, p.t))
    E_bad = torch.from_numpy(essential_from_Rt(p.R, np.cross(p.t, [0.0, 1.0, 0.0])))
    inl_px2 = inlier_px**2
    residual = torch.full((3, 1, 64), 10.0 * inl_px2, dtype=torch.float64)
    residual[0, 0] = 0.1 * inl_px2
    residual[1:, 0, :10] = 0.1 * inl_px2
    E = torch.stack([E_gt, E_bad, E_bad])[:, None]
    return p, {"E": E, "w": torch.full((3, 1, 64), 0.5), "residual": residual}


def test_dfm_estimate_is_the_iteration_with_most_inliers(trained: dict) -> None:
    est = make_estimator("DFM", checkpoint=str(trained["dfm"][1].best_path))
    p, out = _true_then_wrong_iterations(est.model.cfg.inlier_px)
    got = est.judge(out, p.x0, p.x1, p.K)
    assert got.ok and rre_deg(got.R, p.R) < 1e-6 and got.inliers.all()
    # the paper's rule, the last iteration, would give the wrong E with 10 inliers
    last = est.judge({k: v[-1:] for k, v in out.items()}, p.x0, p.x1, p.K)
    assert last.inliers.sum() <= 10


def test_task_on_real_kitti_excerpt(kitti_root) -> None:
    """SIFT matches of real KITTI pairs with the ground-truth E of the poses: most matches are
    consistent with it (GT Sampson median well below a pixel^2), padded and masked to max_corr."""
    from epidiff.geometry.epipolar import fundamental_from_essential, sampson_distance

    task = DFMTask(
        {
            "data": "kitti",
            "root": str(kitti_root),
            "max_pairs": 3,
            "max_baseline": 1,
            "max_corr": 256,
            "val_fraction": 0.3,
        }
    )
    tr, va = task.split()
    assert len(tr) == 2 and len(va) == 1
    it = task.train_dataset()[0]
    m = it["mask"].numpy()
    assert it["x0"].shape == (256, 2) and 16 <= m.sum() <= 256 and not it["is_outlier"].any()
    F = fundamental_from_essential(it["E_gt"].numpy(), it["K"].numpy())
    d = sampson_distance(it["x0"].numpy()[m], it["x1"].numpy()[m], F)
    assert np.median(d) < 1.0, np.median(d)
    assert task.describe_data()["matcher"] == "SIFT"


def test_dfm_inlier_loss_closed_form() -> None:
    # labels from the ground-truth Sampson distance; weights at the labels give ~0, the
    # complementary weights log(1e6) per correspondence; bce_weight 0 leaves the paper's loss
    from epidiff.models.dfm import inlier_bce, pixel_sampson

    x0, x1, K, mask = _batch()
    pairs = synthetic_pairs(2, 40, 0)
    E_gt = torch.from_numpy(np.stack([essential_from_Rt(p.R, p.t) for p in pairs]))
    x1 = x1.clone()
    x1[:, :10] += 8.0  # gross errors: outside 4 px^2
    batch = {"x0": x0, "x1": x1, "K": K, "mask": mask, "E_gt": E_gt}
    y = (pixel_sampson(x0, x1, E_gt, K) < 4.0).double()
    assert y[:, :10].mean() < 0.5 and y[:, 10:30].all()  # a shift along its epipolar line stays an inlier
    w = y.clamp(1e-9, 1 - 1e-9)[None].repeat(2, 1, 1)  # (D, B, N)
    assert inlier_bce(w, batch, 4.0).max() < 1e-5
    assert torch.allclose(inlier_bce(1 - w, batch, 4.0), torch.full((2,), math.log(1e6), dtype=torch.float64))
    torch.manual_seed(0)
    for bce in (0.0, 0.5):
        m = DeepFundamentalMatrix(DFMConfig(iterations=2, hidden=16, blocks=1, bce_weight=bce))
        out = m(x0, x1, K, mask)
        loss = m.loss(out, batch)
        paper = loss["e_dist"] + 0.5 * loss["virt"]
        extra = bce * inlier_bce(out["w"], batch, 4.0) if bce else 0.0
        assert torch.allclose(loss["total"], paper + extra) and ("bce" in loss) == (bce > 0)
    with pytest.raises(ConfigError, match="bce_weight"):
        DFMConfig(bce_weight=-1.0)


def test_dfm_polish_lowers_the_robust_cost_and_the_error(trained: dict) -> None:
    # 1 px noise, 20 % uniform outliers, a briefly trained checkpoint (no inlier loss): the polished
    # E has a robust Sampson cost no higher than the selected iteration's and a lower mean
    # rotation error, approaching OpenCV's USAC MAGSAC++ on the same pairs; polish 0 / 0 is the
    # checkpoint's own setting (trained without polish fields)
    import cv2

    from epidiff.geometry.refine import robust_sampson_cost

    path = str(trained["dfm"][1].best_path)
    plain = make_estimator("DFM", checkpoint=path, polish_irls_steps=0, polish_lm_evals=0)
    polished = make_estimator("DFM", checkpoint=path, polish_irls_steps=10, polish_lm_evals=20)
    rng = np.random.default_rng(1)
    errs = []
    for p in synthetic_pairs(6, 200, 11):
        x1 = p.x1 + rng.normal(0.0, 1.0, p.x1.shape)
        x1[:40] = rng.uniform([0, 0], [640, 480], (40, 2))
        a, b = plain.estimate(p.x0, x1, p.K), polished.estimate(p.x0, x1, p.K)
        assert a.ok and b.ok
        assert robust_sampson_cost(b.E, p.x0, x1, p.K) <= robust_sampson_cost(a.E, p.x0, x1, p.K)
        E_cv, _ = cv2.findEssentialMat(p.x0, x1, p.K, cv2.USAC_MAGSAC, 0.999, 1.0)
        _, R_cv, _, _ = cv2.recoverPose(E_cv[:3], p.x0, x1, p.K)
        errs.append((rre_deg(a.R, p.R), rre_deg(b.R, p.R), rre_deg(R_cv, p.R)))
    e_a, e_b, e_cv = np.mean(errs, axis=0)
    med_b = float(np.median(np.asarray(errs)[:, 1]))
    print(
        "DFM mean RRE (deg): unpolished %.3f, polished %.3f (median %.3f), OpenCV MAGSAC++ %.3f"
        % (e_a, e_b, med_b, e_cv)
    )
    # the brief training differs between CPUs (float reduction order), and with its weights as
    # priors one or two of the six pairs can stay in a local minimum near the start (1.6 -> 1.4 deg
    # seen): the mean must fall by 30 %, the median reach MAGSAC++'s class
    assert e_b < 0.7 * e_a and med_b < max(5 * e_cv, 0.5), (e_a, e_b, med_b, e_cv)
    assert np.array_equal(
        plain.estimate(p.x0, x1, p.K).E, make_estimator("DFM", checkpoint=path).estimate(p.x0, x1, p.K).E
    )
    with pytest.raises(ConfigError, match="polish_lm_evals"):
        make_estimator("DFM", checkpoint=path, polish_lm_evals=-1)
    # a non-finite solve is not polished: finish() flags it
    n = len(p.x0)
    bad = {"E": torch.full((1, 1, 3, 3), float("nan"), dtype=torch.float64), "w": torch.full((1, 1, n), 0.5)}
    r = polished.judge({**bad, "residual": torch.zeros(1, 1, n, dtype=torch.float64)}, p.x0, x1, p.K)
    assert not r.ok and "non-finite" in r.status, r.status


def test_dsac_unguarded_refinement_takes_every_step() -> None:
    # the scene of the guarded test above: with refine_guard off (DSAC as published) the refined E
    # is the last weighted 8-point solve, whatever its score, and falls below the selected
    # hypothesis' score on some pair, which the guard prevents
    x0, x1, K, mask = _noisy_outlier_batch()
    torch.manual_seed(0)
    m = DSAC(DSACConfig(hypotheses=32, hidden=16, blocks=1, refine_steps=1, refine_guard=False)).eval()
    with torch.no_grad():
        o = m(x0, x1, K, mask)
        E_sel = o["E_h"][torch.arange(8), o["best"]]
        soft = m._soft(pixel_sampson(x0, x1, E_sel, K))
        E_ref = weighted_eight_point_torch(x0, x1, o["w"] * soft + 1e-9, K0=K)
    np.testing.assert_allclose(o["E"].numpy(), E_ref.numpy(), atol=1e-9)
    final = (o["soft_inliers"] * o["w"]).sum(-1) / o["w"].sum(-1)
    selected = o["scores"].gather(1, o["best"][:, None])[:, 0]
    assert (final < selected - 1e-6).any()
    with pytest.raises(ConfigError, match="refine_guard"):
        DSACConfig(refine_guard=1)


def test_dfm_softmax_weights_and_the_last_iteration(trained: dict) -> None:
    x0, x1, K, mask = _batch()
    torch.manual_seed(0)
    with torch.no_grad():
        out = DeepFundamentalMatrix(DFMConfig(weights="softmax", hidden=16, blocks=1))(x0, x1, K, mask)
    # a softmax over the real points times their number: mean weight 1, zero on padding
    np.testing.assert_allclose(out["w"].sum(-1).numpy(), mask.sum(-1).double().expand(3, 2).numpy(), rtol=1e-9)
    assert (out["w"][:, 1, 30:] == 0).all() and (out["w"][:, 0] > 0).all()
    with pytest.raises(ConfigError, match="bce_weight"):
        DFMConfig(weights="softmax", bce_weight=0.3)
    with pytest.raises(ConfigError, match="weights"):
        DFMConfig(weights="relu")
    with pytest.raises(ConfigError, match="select_iteration"):
        DFMConfig(select_iteration="best")
    # select_iteration "last": the last iteration's E, though an earlier one has more inliers
    est = make_estimator("DFM", checkpoint=str(trained["dfm"][1].best_path))
    est.model.cfg = dataclasses.replace(est.model.cfg, select_iteration="last")
    p, o = _true_then_wrong_iterations(est.model.cfg.inlier_px)
    got = est.judge(o, p.x0, p.x1, p.K)
    assert got.inliers.sum() <= 10 and not (got.ok and rre_deg(got.R, p.R) < 1e-6 and got.inliers.all())
