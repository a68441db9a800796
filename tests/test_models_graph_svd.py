"""Stage 3: graph masks, weighted differentiable SVD, GraphDiffSVD training and its estimator.

References: scipy MST / kNN (epidiff.geometry.graph), the closed-form stereo scale of
epidiff.eval.metrics, synthetic two-view scenes with known pose, OpenCV RANSAC and the unweighted
8-point on the same correspondences, and the real TartanAir excerpt (dataset depth, GT poses).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from epidiff.estimators import ESTIMATORS, make_estimator
from epidiff.eval.metrics import rre_deg, stereo_scale
from epidiff.data.tartanair import load_tartanair_trajectory
from epidiff.geometry.epipolar import normalize_with_K, sampson_distance
from epidiff.geometry.graph import edges_to_mask, knn_graph, steiner_graph
from epidiff.geometry.se3 import point_transform
from epidiff.geometry.solvers import recover_pose, weighted_eight_point
from epidiff.models.graph_batch import batch_graph_masks, knn_mask_torch, sample_graph_masks
from epidiff.models.graph_svd import (
    GraphDiffSVD,
    GraphSVDConfig,
    graph_svd_losses,
    metric_scale_torch,
    weighted_svd_hypotheses,
)
from epidiff.train import TrainConfig, load_checkpoint, train
from epidiff.train.tasks.graph_task import GraphTask, collate_graph, corrupt, make_record, synthetic_pair

import epidiff.estimators.learned  # noqa: F401  (registers "GraphDiffSVD")

SMALL = {"d_model": 32, "n_layers": 2, "n_heads": 4}


def _batch(recs):
    return collate_graph(
        [
            {
                k: torch.as_tensor(v)
                for k, v in dict(
                    x0=r.x0,
                    x1=r.x1,
                    P=r.P,
                    valid=r.valid,
                    scores=r.scores,
                    K=r.K,
                    F=r.F,
                    E=r.E,
                    mask3d=r.mask3d,
                    mask2d=r.mask2d,
                ).items()
            }
            for r in recs
        ]
    )


def _record(rng, n=40, sigma=0.0, outliers=0.0, invalid=0.0):
    p = synthetic_pair(rng, n)
    x0, x1, _ = corrupt(p["x0"], p["x1"], (480, 640), sigma, outliers, rng)
    valid = rng.random(n) >= invalid
    return make_record(x0, x1, np.ones(n), p["P"], valid, p["K"], p["R"], p["t"], (480, 640), "t", 6, 6), p


# ----------------------------------------------------------------------------- graphs
def test_graph_masks_match_scipy_reference():
    rng = np.random.default_rng(0)
    x0 = rng.uniform(0, 600, (30, 2))
    P = rng.uniform(-5, 5, (30, 3)) + [0, 0, 20]
    m3, m2, mst = sample_graph_masks(x0, P, np.ones(30, bool), 4, 5)
    e3, is_mst = steiner_graph(P, 4)
    assert torch.equal(torch.as_tensor(m3), edges_to_mask(e3, 30))
    assert torch.equal(torch.as_tensor(m2), edges_to_mask(knn_graph(x0, 5), 30))
    assert mst.sum() == 2 * 29 and (mst <= m3).all()  # the spanning tree, both directions
    # invalid depth: 3-D graph over the valid points only, invalid nodes get their 2-D kNN edges
    valid = np.ones(30, bool)
    valid[[3, 7, 11]] = False
    m3v, m2v, _ = sample_graph_masks(x0, np.where(valid[:, None], P, np.nan), valid, 4, 5)
    idx = np.flatnonzero(valid)
    e3v, _ = steiner_graph(P[idx], 4)
    ref = edges_to_mask(e3v, len(idx)).numpy()
    assert (m3v[np.ix_(idx, idx)] == ref).all()
    assert (m3v[~valid] == m2v[~valid]).all() and (m3v[:, ~valid] == m2v[:, ~valid]).all()
    # batched: padding only has its self loop; torch kNN equals the scipy kNN
    mask = torch.ones(2, 30, dtype=torch.bool)
    mask[1, 20:] = False
    X0 = torch.as_tensor(np.stack([x0, x0]))
    b3, b2 = batch_graph_masks(X0, torch.as_tensor(np.stack([P, P])), torch.ones(2, 30, dtype=torch.bool), mask, 4, 5)
    assert (b3[1, 20:].sum(-1) == 1).all() and b3[1, 25, 25]
    assert torch.equal(b2[1, :20, :20], edges_to_mask(knn_graph(x0[:20], 5), 20))
    assert torch.equal(knn_mask_torch(X0, mask, 5), b2)


# ----------------------------------------------------------------------------- solver
def test_gradcheck_weighted_svd_with_selection():
    rng = np.random.default_rng(1)
    r, _ = _record(rng, n=12, sigma=1.0)
    x0, x1 = torch.as_tensor(r.x0)[None], torch.as_tensor(r.x1)[None]
    K, mask = torch.as_tensor(r.K)[None], torch.ones(1, 12, dtype=torch.bool)
    logits = torch.tensor(rng.normal(0.5, 0.5, (1, 2, 12)), dtype=torch.float64, requires_grad=True)
    Eg = torch.as_tensor(r.E / np.linalg.norm(r.E))[None]

    def f(lg):
        h = weighted_svd_hypotheses(x0, x1, K, torch.sigmoid(lg), mask, 25.0, 0.5)
        d = torch.minimum(
            (h["E"] - Eg[:, None]).flatten(2).norm(dim=2) / 2**0.5,
            (h["E"] + Eg[:, None]).flatten(2).norm(dim=2) / 2**0.5,
        )
        return h["E"], h["prob"], (h["prob"] * d).sum(1)

    # central differences at eps 1e-4 (truncation error ~1e-7): at 1e-6 the float64 round-off of the
    # SVDs, amplified by the temperature 25, reaches 1e-5 on some CPUs
    assert torch.autograd.gradcheck(f, (logits,), eps=1e-4, atol=1e-5, rtol=1e-4)
    E, prob, _ = f(logits)
    assert torch.allclose(prob.sum(1), torch.ones(1, dtype=torch.float64))
    s = torch.linalg.svdvals(E[0])
    assert torch.allclose(s, torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64).expand(2, 3), atol=1e-9)


def test_metric_scale_matches_stereo_scale():
    rng = np.random.default_rng(2)
    p = synthetic_pair(rng, 50)
    t_unit = p["t"] / np.linalg.norm(p["t"])
    ref, _ = stereo_scale(p["P"], p["x1"], p["K"], p["R"], t_unit)
    x1n = normalize_with_K(p["x1"], p["K"])
    T = lambda a: torch.as_tensor(a)[None]  # noqa: E731
    got = metric_scale_torch(T(p["P"]), T(x1n), T(p["R"]), T(t_unit), torch.ones(1, 50, dtype=torch.float64))
    assert got.item() == pytest.approx(np.linalg.norm(p["t"]), rel=1e-6)
    assert got.item() == pytest.approx(ref, rel=1e-6)
    Pg = T(p["P"]).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda P: metric_scale_torch(P, T(x1n), T(p["R"]), T(t_unit), torch.ones(1, 50, dtype=torch.float64)), (Pg,)
    )


def test_degenerate_inputs_are_flagged_without_nan():
    torch.manual_seed(0)
    rng = np.random.default_rng(3)
    recs = [_record(rng, n=40, sigma=0.5)[0] for _ in range(3)]
    recs[1].x1 = recs[1].x0.copy()  # zero motion
    b = _batch(recs)
    b["mask"][2, 6:] = False  # only 6 real correspondences
    model = GraphDiffSVD(GraphSVDConfig(**SMALL)).eval()
    with torch.no_grad():
        out = model(b["x0"], b["x1"], b["K"], b["P"], b["valid"], b["mask"], b["mask3d"], b["mask2d"])
        assert out["fail"][1] == 2 and out["fail"][2] == 1 and not out["ok"][1:].any()
        model.head[-1].bias.fill_(-40.0)  # every weight ~ 4e-18
        out0 = model(b["x0"], b["x1"], b["K"], b["P"], b["valid"], b["mask"], b["mask3d"], b["mask2d"])
    assert (out0["fail"] == 1).all()
    for o in (out, out0):
        assert all(torch.isfinite(o[k]).all() for k in ("E", "R", "t", "weights", "score", "prob"))
    loss = graph_svd_losses(out0, b["x0"], b["x1"], b["mask"], b["F"], b["E"], model.cfg)
    assert all(torch.isfinite(v).all() for v in loss.values())


# ----------------------------------------------------------------------------- training + estimator
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        params = dict(
            data="synthetic",
            model=SMALL,
            synthetic_pairs=160,
            synthetic_points=96,
            sigma_px=1.0,
            outlier_ratio=0.3,
            val_fraction=0.1,
        )
        ckpt = tmp_path_factory.mktemp("graph") / "graph.pt"
        res = train(GraphTask(params), TrainConfig(epochs=6, batch_size=8, lr=2e-3, ckpt_out=str(ckpt)), progress=False)
    finally:
        torch.set_num_threads(n)
    return res


def test_training_beats_8point_and_matches_ransac(trained, one_thread):
    hist = trained.history
    assert hist[-1]["val_total"] < 0.5 * hist[0]["val_total"]
    est = make_estimator("GraphDiffSVD", checkpoint=str(trained.best_path))
    ransac = make_estimator("RANSAC")
    rng = np.random.default_rng(123)  # held out: the training scenes use data_seed 0
    err = {"graph": [], "8pt": [], "ransac": []}
    precision = []
    for _ in range(30):
        p = synthetic_pair(rng, 96)
        x0, x1, outl = corrupt(p["x0"], p["x1"], (480, 640), 1.0, 0.3, rng)
        r = est.estimate(x0, x1, p["K"], depth0=p["depth"])
        assert r.ok, r.status
        err["graph"].append(rre_deg(r.R, p["R"]))
        precision.append(1 - outl[r.inliers].mean())
        E8 = weighted_eight_point(x0, x1, None, p["K"])
        R8, _, _ = recover_pose(E8, normalize_with_K(x0, p["K"]), normalize_with_K(x1, p["K"]))
        err["8pt"].append(rre_deg(R8, p["R"]))
        rr = ransac.estimate(x0, x1, p["K"])
        err["ransac"].append(rre_deg(rr.R, p["R"]) if rr.ok else np.nan)
    m = {k: float(np.nanmean(v)) for k, v in err.items()}
    print(
        "mean RRE deg on 30 held-out pairs (sigma 1 px, 30% outliers):",
        m,
        "median:",
        {k: float(np.nanmedian(v)) for k, v in err.items()},
        "precision:",
        np.mean(precision),
    )
    assert m["graph"] < 0.1 * m["8pt"]
    assert m["graph"] < 1.25 * m["ransac"]  # the aim is to match RANSAC; printed above
    assert np.mean(precision) > 0.95  # weights concentrate on the true inliers


def test_checkpoint_round_trip_through_registry(trained, one_thread):
    assert "GraphDiffSVD" in ESTIMATORS
    est = make_estimator("GraphDiffSVD", checkpoint=str(trained.best_path), device="cpu")
    ck = load_checkpoint(trained.best_path)
    assert ck["task"] == "graph"
    sd = est.model.state_dict()
    assert sd.keys() == ck["model"].keys() and all(torch.equal(sd[k], ck["model"][k]) for k in sd)
    rng = np.random.default_rng(7)
    p = synthetic_pair(rng, 64)
    x0, x1, _ = corrupt(p["x0"], p["x1"], (480, 640), 0.5, 0.2, rng)
    a = est.estimate(x0, x1, p["K"], depth0=p["depth"])
    b = make_estimator("GraphDiffSVD", checkpoint=str(trained.best_path)).estimate(x0, x1, p["K"], depth0=p["depth"])
    assert a.ok and np.allclose(a.E, b.E) and np.array_equal(a.inliers, b.inliers)
    c = est.estimate(x0, x1, p["K"])  # no depth: 2-D graph only, still a finite result
    assert (c.ok and np.isfinite(c.R).all()) or not c.ok
    # degenerate inputs through the estimator: flagged, no exception
    assert not est.estimate(x0[:5], x1[:5], p["K"]).ok
    assert not est.estimate(x0, x0.copy(), p["K"], depth0=p["depth"]).ok
    bad = x1.copy()
    bad[0] = np.nan
    assert not est.estimate(x0, bad, p["K"]).ok
    with pytest.raises(ValueError):
        make_estimator("GraphDiffSVD")  # the checkpoint is required


def test_task_on_real_tartanair_excerpt(tartanair_root, one_thread):
    task = GraphTask(
        dict(
            data="tartanair",
            root=str(tartanair_root),
            env=None,
            difficulty=None,
            traj=None,
            max_baseline=1,
            max_pairs=3,
            val_fraction=0.34,
            model=SMALL,
        )
    )
    recs = task.split()[0] + task.split()[1]
    assert len(recs) == 3
    seq = load_tartanair_trajectory(tartanair_root)
    for r in recs:
        assert r.valid.mean() > 0.9  # TartanAir ships dense depth
        i, j = (int(v) for v in r.name.rsplit("/", 1)[1].split("-"))
        R, t = point_transform(seq.T_i_j(i, j))
        s = sampson_distance(r.x0, r.x1, r.F)
        assert np.median(s) < 1.0  # SIFT matches agree with the GT pose (SPEC 1 convention)
        # lifted points moved by the GT pose land on their matches in image j
        Xj = r.P[r.valid] @ R.T + t
        proj = Xj[:, :2] / Xj[:, 2:] * seq.K[0, 0] + seq.K[:2, 2]
        assert np.median(np.linalg.norm(proj - r.x1[r.valid], axis=1)) < 2.0
    b = task.collate([task.train_dataset()[0], task.val_dataset()[0]])
    model = task.build_model()
    loss = task.loss(model, b)
    assert set(loss) == {"total", "align", "epi", "svd"} and loss["total"].shape == (2,)
    loss["total"].mean().backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
