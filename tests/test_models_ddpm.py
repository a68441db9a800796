"""Stage 2 DDPM keypoint realignment: model maths, sampling, training signal, task and refiner."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import sampson_distance
from epidiff.models.ddpm import DDPMConfig, KeypointDiffusion, beta_schedule, offset_targets
from epidiff.train import TrainConfig, make_task, registered_tasks, seed_everything, train
from epidiff.train.tasks.ddpm_task import DDPMTask, collate_pairs, evaluate_refinement, synthetic_records

SMALL = {"d_model": 32, "n_layers": 2, "n_heads": 4, "num_steps": 20, "ddim_steps": 5, "descriptor": "none"}


def _model(**kw) -> KeypointDiffusion:
    torch.manual_seed(0)
    m = KeypointDiffusion(DDPMConfig(**{**SMALL, **kw})).eval()
    with torch.no_grad():  # the output layer starts at zero; make eps_hat non-trivial
        m.out[1].weight.normal_(0, 0.3)
        m.out[1].bias.normal_(0, 0.1)
    return m


def test_padding_does_not_change_real_outputs():
    m = _model()
    g = torch.Generator().manual_seed(1)
    C = m.cfg.cond_dim
    k, cond = torch.randn(1, 10, 4, generator=g), torch.randn(1, 10, C, generator=g)
    t = torch.tensor([7])
    ref = m(k, t, cond, torch.ones(1, 10, dtype=torch.bool))
    kp = torch.cat([k, 100 * torch.randn(1, 6, 4, generator=g)], 1)
    cp = torch.cat([cond, 100 * torch.randn(1, 6, C, generator=g)], 1)
    mask = torch.arange(16)[None] < 10
    out = m(kp, t, cp, mask)
    assert out.shape == (1, 16, 4)
    torch.testing.assert_close(out[:, :10], ref, atol=1e-5, rtol=1e-5)
    assert torch.all(out[:, 10:] == 0)
    with pytest.raises(ValueError, match="cond"):
        m(k, t, cond[..., :-1], torch.ones(1, 10, dtype=torch.bool))


@pytest.mark.parametrize("schedule", ["linear", "cosine"])
def test_forward_process_closed_form(schedule):
    cfg = DDPMConfig(**{**SMALL, "schedule": schedule, "beta_end": 0.2})
    m = KeypointDiffusion(cfg)
    betas = beta_schedule(cfg)
    if schedule == "cosine":  # Nichol & Dhariwal eq. 17: abar_t = f(t) / f(0)
        f = lambda u: np.cos((u / cfg.num_steps + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
        T = cfg.num_steps  # the last beta is clipped to 0.999 (abar_T = f(T) / f(0) would be ~0)
        np.testing.assert_allclose(m.abar.numpy()[:-1], f(np.arange(1, T)) / f(0), rtol=1e-4)
        assert abs(float(betas[-1]) - 0.999) < 1e-12
    else:
        np.testing.assert_allclose(betas.numpy(), np.linspace(1e-4, 0.2, cfg.num_steps), rtol=1e-12)
    torch.manual_seed(0)
    k0 = torch.full((20000, 1, 4), 0.7)
    t = torch.full((20000,), 9)
    kt = m.q_sample(k0, t, torch.randn_like(k0))
    a = float(torch.prod(1 - betas[:10]))
    assert abs(kt.mean().item() - np.sqrt(a) * 0.7) < 0.02
    assert abs(kt.var().item() - (1 - a)) < 0.02


def test_ddim_all_steps_eta1_equals_ddpm_and_steps_respected():
    m = _model(prior="zero")  # the samplers' maths; the prior's shift is tested on its own below
    cond = torch.randn(2, 12, m.cfg.cond_dim, generator=torch.Generator().manual_seed(3))
    mask = torch.ones(2, 12, dtype=torch.bool)
    mask[1, 8:] = False
    a = m.sample(cond, mask, "ddpm", generator=torch.Generator().manual_seed(5))
    b = m.sample(cond, mask, "ddim", steps=m.cfg.num_steps, eta=1.0, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    calls = []
    h = m.register_forward_hook(lambda *_: calls.append(1))
    m.sample(cond, mask, "ddim", steps=4, eta=0.0, generator=torch.Generator().manual_seed(5))
    h.remove()
    assert len(calls) == 4


def test_offset_targets_closed_forms():
    r = synthetic_records(1, 200, seed=4, desc_dim=0)[0]
    rng = np.random.default_rng(0)
    x0, x1 = r.x0 + rng.normal(0, 1.5, r.x0.shape), r.x1 + rng.normal(0, 1.5, r.x1.shape)
    d_init = sampson_distance(x0, x1, r.F)
    d = offset_targets(x0, x1, r.F, "x1")  # the paper's x1_gt with x0 unmoved: exactly on l1 = F x0
    assert np.all(d[:, :2] == 0)
    assert sampson_distance(x0 + d[:, :2], x1 + d[:, 2:], r.F).max() < 1e-12 * max(1.0, d_init.max())
    s = offset_targets(x0, x1, r.F, "sampson")  # H&Z: the first-order correction has |delta|^2 = d_S
    np.testing.assert_allclose((s**2).sum(1), d_init, rtol=1e-6, atol=1e-12)
    for target in ("half", "sampson"):  # consistent to first order: residual drops by orders of magnitude
        dd = offset_targets(x0, x1, r.F, target)
        assert sampson_distance(x0 + dd[:, :2], x1 + dd[:, 2:], r.F).mean() < 1e-3 * d_init.mean()


@pytest.mark.parametrize("consensus_model", ["E", "F"])
def test_training_lowers_gt_sampson_on_synthetic_scene(consensus_model):
    """A short training on noisy synthetic two-view pairs; refinement (DDIM, 10 steps) must lower
    the mean ground-truth-F Sampson distance of held-out pairs. With the looser F consensus the
    draws spread and their mean must beat one draw; with E (measured: 2.29 -> 0.32 px^2, one draw
    the same to 3 digits) the residual left to the network is small."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small tensors: one thread is fastest on a shared machine
    seed_everything(0)
    task = DDPMTask(
        {
            "data": "synthetic",
            "synthetic_pairs": 40,
            "synthetic_points": 48,
            "sigma_px": 1.5,
            "model": {**SMALL, "d_model": 64, "num_steps": 50, "ddim_steps": 10, "consensus_model": consensus_model},
        }
    )
    m = task.build_model()
    tr, va = task.train_dataset(), task.val_dataset()
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    for _ in range(300):
        batch = collate_pairs([tr[i] for i in torch.randint(0, len(tr), (4,)).tolist()])
        loss = task.loss(m, batch)["total"].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    rows = evaluate_refinement(m.eval(), va)  # the refiner's default: mean of refine_samples draws
    single = evaluate_refinement(m, va, n_samples=1)
    torch.set_num_threads(threads)
    before = np.mean([r["initial_sampson_px2"] for r in rows])
    after = np.mean([r["refined_sampson_px2"] for r in rows])
    after1 = np.mean([r["refined_sampson_px2"] for r in single])
    print(
        f"synthetic held-out GT-F Sampson: {before:.3f} -> {after:.3f} px^2 ({100 * (1 - after / before):.1f} % "
        f"lower); one draw {after1:.3f}"
    )
    assert after < (0.3 if consensus_model == "E" else 0.85) * before
    if consensus_model == "F":
        assert after < after1  # the posterior mean has less error than one draw


def test_sample_mean_is_the_mean_of_the_batched_draws():
    m = _model()
    cond = torch.randn(2, 7, m.cfg.cond_dim, generator=torch.Generator().manual_seed(1))
    mask = torch.ones(2, 7, dtype=torch.bool)
    one = m.sample_mean(cond, mask, 1, steps=3, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(one, m.sample(cond, mask, steps=3, generator=torch.Generator().manual_seed(4)))
    draws = m.sample(cond.repeat(3, 1, 1), mask.repeat(3, 1), steps=3, generator=torch.Generator().manual_seed(4))
    mean3 = m.sample_mean(cond, mask, 3, steps=3, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(mean3, draws.view(3, 2, 7, 4).mean(0))
    assert m.cfg.refine_samples == 8
    with pytest.raises(ConfigError, match="n_samples"):
        m.sample_mean(cond, mask, 0)


def test_task_registered_and_checkpoint_round_trip_through_refiner(tmp_path):
    import epidiff.refiners  # noqa: F401  (registers REFINERS["DDPM"])
    from epidiff.eval.parts import REFINERS
    from epidiff.matchers.base import Correspondences

    assert "ddpm" in registered_tasks()
    params = {
        "data": "synthetic",
        "synthetic_pairs": 6,
        "synthetic_points": 32,
        "sigma_px": 1.0,
        "model": {**SMALL, "descriptor": "patch", "desc_patch": 3},
    }
    task = make_task("ddpm", params)
    res = train(task, TrainConfig(epochs=1, batch_size=2, lr=1e-3, ckpt_out=str(tmp_path / "ddpm.pt")), progress=False)
    refiner = REFINERS["DDPM"](checkpoint=str(res.best_path), device="cpu")
    r = synthetic_records(1, 40, seed=9, desc_dim=0)[0]
    img = np.random.default_rng(0).integers(0, 255, (480, 640), dtype=np.uint8)
    corr = Correspondences(x0=r.x0, x1=r.x1 + 0.5, scores=np.linspace(1, 0, 40))
    a, b = refiner.refine(img, img, corr, r.K0), refiner.refine(img, img, corr, r.K0)
    np.testing.assert_array_equal(a.x0, b.x0)  # same seed, same refined keypoints
    np.testing.assert_array_equal(a.x1, b.x1)
    np.testing.assert_array_equal(a.scores, corr.scores)
    assert not np.allclose(a.x1, corr.x1)
    other = REFINERS["DDPM"](checkpoint=str(res.best_path), device="cpu", seed=1).refine(img, img, corr, r.K0)
    assert not np.array_equal(other.x1, a.x1)
    # every model field is stored, so the checkpoint keeps its meaning if a default changes
    from epidiff.train import load_checkpoint

    ck = load_checkpoint(res.best_path)
    assert ck["task_params"]["model"]["prior"] == "consensus" and ck["task_params"]["model"]["num_steps"] == 20
    assert ck["model_config"]["prior"] == "consensus" and ck["model_config"]["consensus_model"] == "E"
    assert refiner.model.cfg.prior == "consensus"


def test_consensus_features_are_zero_for_a_degenerate_match_set():
    """OpenCV's USAC asserts on degenerate input (identical points); the features then say 'no
    estimate' (zeros), as documented, instead of stopping the dataset build."""
    from epidiff.models.ddpm import DDPMConfig, consensus_features

    x = np.tile(np.array([[100.0, 50.0]]), (20, 1))
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    for model in ("E", "F"):
        assert not consensus_features(x, x.copy(), DDPMConfig(consensus_model=model), K, K).any()


def test_validation_loss_uses_the_same_draws_every_epoch():
    task = DDPMTask({"data": "synthetic", "synthetic_pairs": 6, "synthetic_points": 24, "val_draws": 3, "model": SMALL})
    m = task.build_model()
    batch = collate_pairs([task.val_dataset()[i] for i in range(len(task.val_dataset()))])
    m.eval()
    a, b = task.loss(m, batch), task.loss(m, batch)
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    m.train()
    torch.manual_seed(0)
    c = task.loss(m, batch)
    torch.manual_seed(1)
    d = task.loss(m, batch)
    assert not torch.equal(c["ddpm"], d["ddpm"])  # training keeps fresh draws
    with pytest.raises(ConfigError, match="val_draws"):
        DDPMTask({"data": "synthetic", "val_draws": 0})


def test_consensus_prior_shifts_the_chain_end_by_the_clamped_consensus_offsets():
    """The chain runs on the residual k0 - mu: with the same weights and noise, the consensus-prior
    sample is the zero-prior sample plus mu = clamp(consensus offsets of the tokens)."""
    zero = _model(prior="zero")
    cons = KeypointDiffusion(DDPMConfig(**{**SMALL, "prior": "consensus"})).eval()
    cons.load_state_dict(zero.state_dict())
    cond = 2 * torch.randn(2, 9, cons.cfg.cond_dim, generator=torch.Generator().manual_seed(2))
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[1, 6:] = False
    mu = cond[..., 4:8].clamp(-1, 1)  # pair_condition: [K0^-1 x0, K1^-1 x1, consensus offsets, log1p d]
    for sampler in ("ddim", "ddpm"):
        a = zero.sample(cond, mask, sampler, generator=torch.Generator().manual_seed(5))
        b = cons.sample(cond, mask, sampler, generator=torch.Generator().manual_seed(5))
        torch.testing.assert_close(b, (a + mu) * mask[..., None])
    # the loss: the network sees the forward process of k0 - mu, so the eps and rec terms of the
    # consensus prior on k0 equal those of the zero prior on k0 - mu
    k0 = 0.3 * torch.randn(2, 9, 4, generator=torch.Generator().manual_seed(6))
    x = torch.rand(2, 9, 2, dtype=torch.float64) * 400
    batch = {
        "cond": cond,
        "mask": mask,
        "x0": x,
        "x1": x + 3,
        "F": torch.eye(3, dtype=torch.float64)[None].repeat(2, 1, 1),
    }
    la = cons.loss({**batch, "k0": k0}, generator=torch.Generator().manual_seed(8))
    lb = zero.loss({**batch, "k0": k0 - mu}, generator=torch.Generator().manual_seed(8))
    torch.testing.assert_close(la["ddpm"], lb["ddpm"])
    torch.testing.assert_close(la["rec"], lb["rec"])
    with pytest.raises(ConfigError, match="prior"):
        DDPMConfig(prior="consensus", geo_features=False)
    with pytest.raises(ConfigError, match="prior"):
        DDPMConfig(prior="gaussian")


@pytest.mark.parametrize("model", ["E", "F"])
def test_consensus_refiner_against_opencv_and_the_ground_truth(model):
    """The DDPM's prior alone: on 200 exact two-view projections with 1 px noise, the step towards
    OpenCV's MAGSAC estimate (E with K, the default, or F) puts the matches on that model (first
    order) and removes most of the ground-truth Sampson distance."""
    import cv2

    import epidiff.refiners  # noqa: F401
    from epidiff.eval.parts import REFINERS
    from epidiff.matchers.base import Correspondences

    r = synthetic_records(1, 200, seed=3, desc_dim=0)[0]
    np.testing.assert_array_equal(r.K0, r.K1)
    rng = np.random.default_rng(1)
    corr = Correspondences(
        x0=r.x0 + rng.normal(0, 1, r.x0.shape), x1=r.x1 + rng.normal(0, 1, r.x1.shape), scores=np.ones(200)
    )
    ref = REFINERS["Consensus"](clip_px=50.0, model=model).refine(None, None, corr, r.K0)
    if model == "F":
        F_cv, _ = cv2.findFundamentalMat(corr.x0, corr.x1, cv2.USAC_MAGSAC, 2.0, 0.999, 1000)
    else:  # OpenCV's own pixel + K path (the library normalises by K itself)
        E_cv, _ = cv2.findEssentialMat(corr.x0, corr.x1, r.K0, cv2.USAC_MAGSAC, 0.999, 2.0)
        Ki = np.linalg.inv(r.K0)
        F_cv = Ki.T @ E_cv[:3] @ Ki
    before = sampson_distance(corr.x0, corr.x1, F_cv)
    # F: the same OpenCV call; E: OpenCV's own K path, agreeing to within 3 % of the input residual
    # (the consensus E is polished on the pixels, so it is not OpenCV's estimate itself)
    assert sampson_distance(ref.x0, ref.x1, F_cv).mean() < (1e-3 if model == "F" else 3e-2) * before.mean()
    gt_before, gt_after = sampson_distance(corr.x0, corr.x1, r.F).mean(), sampson_distance(ref.x0, ref.x1, r.F).mean()
    assert gt_after < 0.3 * gt_before, (gt_before, gt_after)
    clipped = REFINERS["Consensus"](model=model).refine(None, None, corr, r.K0)  # default bound: the prior's 2 px
    assert np.abs(np.concatenate([clipped.x0 - corr.x0, clipped.x1 - corr.x1], 1)).max() <= 2.0 + 1e-12
    few = corr.subset(np.arange(7))
    assert REFINERS["Consensus"](model=model).refine(None, None, few, r.K0) is few  # no estimate: unmoved
    with pytest.raises(ConfigError, match="takes no checkpoint"):
        REFINERS.build({"name": "Consensus", "checkpoint": "x.pt"})
    with pytest.raises(ConfigError, match="clip_px"):
        REFINERS["Consensus"](clip_px=0)
    with pytest.raises(ConfigError, match="model"):
        REFINERS["Consensus"](model="H")


def test_calibrated_consensus_is_closer_to_the_truth_than_the_fundamental_one():
    """With K known, the 5-DOF essential matrix of 60 noisy matches is a tighter estimate than the
    7-DOF F: over 20 seeded scenes the step towards E leaves less ground-truth Sampson distance
    (the reason ``consensus_model="E"`` is the default)."""
    from epidiff.models.ddpm import consensus_offsets

    after = {"E": [], "F": []}
    for seed in range(20):
        r = synthetic_records(1, 60, seed=100 + seed, desc_dim=0)[0]
        rng = np.random.default_rng(seed)
        x0, x1 = r.x0 + rng.normal(0, 1.5, r.x0.shape), r.x1 + rng.normal(0, 1.5, r.x1.shape)
        for model in after:
            d, _ = consensus_offsets(x0, x1, 2.0, "half", r.K0, r.K1, model)
            after[model].append(sampson_distance(x0 + d[:, :2], x1 + d[:, 2:], r.F).mean())
    assert np.mean(after["E"]) < np.mean(after["F"]), after
    with pytest.raises(ConfigError, match="intrinsics"):
        consensus_offsets(x0, x1, 2.0, "half", None, None, "E")


def test_pos_shift_moves_the_whole_set_in_training_only():
    """The augmentation shifts K^-1 x of every correspondence of a pair (both images) by one
    random vector; the geometry features, the targets and the validation items are untouched."""
    params = {"data": "synthetic", "synthetic_pairs": 6, "synthetic_points": 24, "sigma_px": 0.0, "model": SMALL}
    plain, shifted = DDPMTask({**params, "pos_shift": 0.0}), DDPMTask({**params, "pos_shift": 0.5})
    torch.manual_seed(3)
    a = plain.train_dataset()[0]
    torch.manual_seed(3)
    b = shifted.train_dataset()[0]
    d = (b["cond"] - a["cond"])[:, :4]
    assert d.abs().max() > 0.01 and d.abs().max() <= 0.5
    torch.testing.assert_close(d, d[:1].expand_as(d))  # one shift for the whole set ...
    torch.testing.assert_close(d[:, :2], d[:, 2:])  # ... and the same in both images
    torch.testing.assert_close(b["cond"][:, 4:], a["cond"][:, 4:])
    torch.testing.assert_close(b["k0"], a["k0"])
    torch.testing.assert_close(shifted.val_dataset()[0]["cond"], plain.val_dataset()[0]["cond"])
    with pytest.raises(ConfigError, match="pos_shift"):
        DDPMTask({**params, "pos_shift": -1.0})


def test_consensus_polish_switch():
    """``consensus_polish_evals`` reaches every use of the consensus: 0 keeps the USAC estimate
    (a different F from the polished one on noisy matches), in the features and the refiner."""
    import epidiff.refiners  # noqa: F401
    from epidiff.eval.parts import REFINERS
    from epidiff.matchers.base import Correspondences
    from epidiff.models.ddpm import DDPMConfig, consensus_features, consensus_fundamental, consensus_offsets

    r = synthetic_records(1, 120, seed=5, desc_dim=0)[0]
    rng = np.random.default_rng(2)
    x0, x1 = r.x0 + rng.normal(0, 1.0, r.x0.shape), r.x1 + rng.normal(0, 1.0, r.x1.shape)
    F0 = consensus_fundamental(x0, x1, r.K0, r.K1, 2.0, "E", polish_evals=0)
    F20 = consensus_fundamental(x0, x1, r.K0, r.K1, 2.0, "E")
    assert DDPMConfig().consensus_polish_evals == 20
    assert not np.allclose(F0 / np.linalg.norm(F0), F20 / np.linalg.norm(F20), atol=1e-9)
    d0, _ = consensus_offsets(x0, x1, 2.0, "half", r.K0, r.K1, "E", 0)
    feats = consensus_features(x0, x1, DDPMConfig(consensus_polish_evals=0), r.K0, r.K1)
    np.testing.assert_allclose(feats[:, :4], (d0 / DDPMConfig().patch_size).astype(np.float32), atol=1e-6)
    corr = Correspondences(x0=x0, x1=x1, scores=np.ones(len(x0)))
    moved = REFINERS["Consensus"](clip_px=50.0, polish_evals=0).refine(None, None, corr, r.K0)
    np.testing.assert_allclose(moved.x0 - x0, d0[:, :2], atol=1e-12)
    with pytest.raises(ConfigError, match="consensus_polish_evals"):
        DDPMConfig(consensus_polish_evals=-1)
    with pytest.raises(ConfigError, match="polish_evals"):
        REFINERS["Consensus"](polish_evals=1.5)
