"""Sparse Epipolar Matcher: shapes, Sinkhorn, mutual matches, patch projection, loss, wrapper."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from epidiff.config import to_dict
from epidiff.errors import CheckpointError, ConfigError
from epidiff.geometry.epipolar import sampson_distance
from epidiff.models.matcher import (
    SparseEpiMatcher,
    SparseEpiMatcherConfig,
    log_sinkhorn,
    mutual_matches,
    sinkhorn,
    sample_points,
    sinusoidal_pe_2d,
    token_centers,
)
from epidiff.models.matcher_loss import (
    SparseEpiMatcherLoss,
    SparseEpiMatcherLossConfig,
    gt_geometry,
    huber_sampson,
    project_with_depth,
)

SMALL = dict(image_hw=(96, 128), feature_dim=32, fine_dim=16, patch_size=6)


pytestmark = pytest.mark.usefixtures("two_threads")


def _model(seed: int = 0, **kw) -> SparseEpiMatcher:
    torch.manual_seed(seed)
    return SparseEpiMatcher({**SMALL, **kw})


# ------------------------------------------------------------------------------ config / shapes
class TestConfig:
    def test_defaults_give_20x20_tokens(self):
        assert SparseEpiMatcherConfig().grid_hw == (20, 20)

    def test_lists_become_tuples(self):
        assert SparseEpiMatcherConfig(image_hw=[96, 128]).image_hw == (96, 128)

    @pytest.mark.parametrize(
        "kw,name",
        [
            (dict(image_hw=(100, 128)), "image_hw"),
            (dict(fine_stride=2), "fine_stride"),
            (dict(tau=1.5), "tau"),
            (dict(temperature=0.0), "temperature"),
            (dict(token_cell_hw=(20, 32)), "token_cell_hw"),
        ],
    )
    def test_bad_values(self, kw, name):
        with pytest.raises(ConfigError, match=name):
            SparseEpiMatcherConfig(**kw)

    def test_unknown_key(self):
        with pytest.raises(ConfigError, match="bogus"):
            SparseEpiMatcher({"bogus": 1})


def test_shapes_at_480x640():
    torch.manual_seed(0)
    m = SparseEpiMatcher({"dustbin": True}).eval()
    x = torch.rand(1, 1, 480, 640)
    with torch.inference_mode():
        out = m({"image0": x, "image1": torch.rand(1, 3, 480, 640)[:, :1]})
    M, K = 400, 400
    assert out["scores_matrix"].shape == (1, M, M)
    assert out["log_assignment"].shape == (1, M + 1, M + 1)
    assert out["assignment"].shape == (1, M, M)
    for k in ("matches0", "matching_scores0", "soft_mass0", "partner0", "fine_confidence0", "patch_similarity0"):
        assert out[k].shape == (1, M), k
    for k in ("soft_keypoints1", "fine_keypoints1", "coarse_keypoints0"):
        assert out[k].shape == (1, M, 2), k
    assert out["keypoints0"].shape == out["keypoints1"].shape == (1, K, 2)
    assert out["scores"].shape == out["match_mask"].shape == (1, K)
    assert out["descriptors0"].shape == (1, K, 64)
    # image-0 keypoints are token centres of 24 x 32 cells
    c = out["coarse_keypoints0"][0]
    assert torch.equal(c[0], torch.tensor([15.5, 11.5])) and torch.equal(c[21], torch.tensor([47.5, 35.5]))


def test_rejects_wrong_resolution():
    with pytest.raises(ValueError, match="96 x 128"):
        _model().extract(torch.rand(1, 1, 90, 128))


# ------------------------------------------------------------------------------ pure functions
class TestPositionalEncoding:
    def test_closed_form_entry(self):
        pe = sinusoidal_pe_2d((3, 5), 16, torch.zeros((), dtype=torch.float64))
        r, c, k = 2, 4, 1  # token (2, 4), frequency k
        w = 10000.0 ** (-4 * k / 16)
        np.testing.assert_allclose(
            pe[r * 5 + c, 4 * k : 4 * k + 4].numpy(),
            [np.sin(w * c), np.cos(w * c), np.sin(w * r), np.cos(w * r)],
            atol=1e-12,
        )

    def test_dot_product_depends_on_displacement_only(self):
        pe = sinusoidal_pe_2d((6, 6), 32, torch.zeros((), dtype=torch.float64))
        g = lambda r, c: pe[r * 6 + c]  # noqa: E731
        assert torch.allclose(g(0, 0) @ g(2, 3), g(3, 1) @ g(5, 4))


class TestSinkhorn:
    def test_marginals_and_scaling_form_no_dustbin(self):
        S = torch.randn(2, 7, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 3
        logP = log_sinkhorn(S, 500)
        P = logP.exp()
        np.testing.assert_allclose(P.sum(2).numpy(), 1.0, atol=1e-9)
        np.testing.assert_allclose(P.sum(1).numpy(), 1.0, atol=1e-12)
        # Sinkhorn's theorem: P = diag(a) exp(S) diag(b), i.e. log P - S = u 1^T + 1 v^T
        D = logP - S
        Dc = D - D.mean(2, keepdim=True) - D.mean(1, keepdim=True) + D.mean((1, 2), keepdim=True)
        assert Dc.abs().max().item() < 1e-10

    def test_marginals_with_dustbin(self):
        M, N = 5, 8
        S = torch.randn(1, M, N, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        logZ = log_sinkhorn(S, 1000, torch.tensor(0.5, dtype=torch.float64))
        assert logZ.shape == (1, M + 1, N + 1)
        Z = logZ.exp()[0]
        np.testing.assert_allclose(Z.sum(1).numpy(), [1.0] * M + [N], rtol=1e-9)
        np.testing.assert_allclose(Z.sum(0).numpy(), [1.0] * N + [M], rtol=1e-12)

    def test_rectangular_without_dustbin(self):
        P = log_sinkhorn(torch.randn(1, 4, 6, dtype=torch.float64), 300).exp()[0]
        np.testing.assert_allclose(P.sum(1).numpy(), 1.0, atol=1e-9)
        np.testing.assert_allclose(P.sum(0).numpy(), 4 / 6, atol=1e-12)


class TestSinkhornToTolerance:
    def _sharp(self, seed: int = 0, n: int = 30, scale: float = 40.0) -> torch.Tensor:
        return torch.randn(2, n, n, generator=torch.Generator().manual_seed(seed)) * scale

    def test_stops_when_every_marginal_is_within_tol(self):
        S = self._sharp()
        out = sinkhorn(S, 5000, tol=1e-3)
        assert out.converged and out.iterations < 5000
        P = out.log_assignment.exp()
        assert (P.sum(2) - 1).abs().max() <= 1e-3 and (P.sum(1) - 1).abs().max() <= 1e-3
        np.testing.assert_allclose(
            out.marginal_error.numpy(),
            [max((P[b].sum(1) - 1).abs().max().item(), (P[b].sum(0) - 1).abs().max().item()) for b in range(2)],
            atol=1e-6,
        )
        # the same fixed point as many fixed iterations (float64 reference)
        ref = log_sinkhorn(S.double(), 20000).exp()
        assert (P.double() - ref).abs().max() < 5e-3  # entries within a few times the marginal tolerance

    def test_with_dustbin_meets_the_dustbin_marginals(self):
        S = self._sharp(seed=1, n=12, scale=10.0)
        out = sinkhorn(S, 5000, torch.tensor(1.0), tol=1e-4)
        Z = out.log_assignment.exp()[0]
        np.testing.assert_allclose(Z.sum(1).numpy(), [1.0] * 12 + [12], rtol=1e-4)
        np.testing.assert_allclose(Z.sum(0).numpy(), [1.0] * 12 + [12], rtol=1e-4)

    def test_cap_is_reported(self):
        S = self._sharp(scale=200.0)
        with pytest.warns(RuntimeWarning, match="cap of 30 iterations"):
            out = sinkhorn(S, 30, tol=1e-6)
        assert not out.converged and out.iterations == 30 and (out.marginal_error > 1e-6).any()

    def test_fixed_count_without_tol_is_log_sinkhorn(self):
        S = self._sharp(scale=3.0)
        out = sinkhorn(S, 37, tol=None)
        assert out.iterations == 37
        assert torch.equal(out.log_assignment, log_sinkhorn(S, 37))

    def test_gradient_is_that_of_the_converged_plan(self):
        # the differentiated tail from converged potentials against backpropagation through
        # every iteration of a fully converged float64 run
        g = torch.Generator().manual_seed(2)
        S = torch.randn(1, 10, 10, dtype=torch.float64, generator=g) * 3
        w = torch.randn(1, 10, 10, dtype=torch.float64, generator=g)
        S1 = S.clone().requires_grad_(True)
        (sinkhorn(S1, 3000, tol=1e-10, grad_iters=30).log_assignment.exp() * w).sum().backward()
        S2 = S.clone().requires_grad_(True)
        (log_sinkhorn(S2, 400).exp() * w).sum().backward()
        # 30 differentiated iterations: within 1e-4 of the exact gradient (its entries reach 0.2)
        np.testing.assert_allclose(S1.grad.numpy(), S2.grad.numpy(), atol=1e-4)

    def test_no_gradient_mode_runs_no_tail(self):
        S = self._sharp(scale=5.0).requires_grad_(True)
        with torch.no_grad():
            n_eval = sinkhorn(S, 5000, tol=1e-3, grad_iters=20).iterations
        n_train = sinkhorn(S, 5000, tol=1e-3, grad_iters=20).iterations
        assert n_train == n_eval + 20

    def test_each_pair_of_a_batch_ends_where_it_would_alone(self):
        S = torch.cat([self._sharp(seed=3, scale=5.0)[:1], self._sharp(seed=4, scale=40.0)[:1]])
        both = sinkhorn(S, 5000, tol=1e-3)
        for b in range(2):
            alone = sinkhorn(S[b : b + 1], 5000, tol=1e-3)
            torch.testing.assert_close(both.log_assignment[b : b + 1], alone.log_assignment, rtol=0, atol=1e-5)
        assert sinkhorn(S[:1], 5000, tol=1e-3).iterations < both.iterations  # the soft one stops first


class TestMutualMatches:
    def test_equals_bruteforce(self):
        g = torch.Generator().manual_seed(3)
        P = torch.softmax(torch.randn(3, 12, 12, generator=g) * 4, dim=2)
        m0, m1, s0 = mutual_matches(P, tau=0.3)
        for b in range(3):
            ref = {
                (i, j)
                for i in range(12)
                for j in range(12)
                if P[b, i].argmax() == j and P[b, :, j].argmax() == i and P[b, i, j] > 0.3
            }
            got = {(i, int(m0[b, i])) for i in range(12) if m0[b, i] >= 0}
            assert got == ref
            assert {(int(m1[b, j]), j) for j in range(12) if m1[b, j] >= 0} == ref
            for i, j in ref:
                assert s0[b, i] == P[b, i, j] > 0.3

    def test_subset_of_model_assignment(self):
        m = _model(tau=0.2).eval()
        with torch.inference_mode():
            out = m({"image0": torch.rand(1, 3, 96, 128), "image1": torch.rand(1, 3, 96, 128)})
        P, m0 = out["assignment"][0], out["matches0"][0]
        for i in torch.nonzero(m0 >= 0)[:, 0].tolist():
            j = int(m0[i])
            assert P[i].argmax() == j and P[:, j].argmax() == i and P[i, j] > 0.2
        kept = out["match_indices"][0][out["match_mask"][0]]
        assert set(kept.tolist()) == set(torch.nonzero(m0 >= 0)[:, 0].tolist())


def test_token_centers_and_sampling_at_lattice():
    c = token_centers((2, 3), (24, 32), torch.zeros(()))
    assert torch.equal(c[4], torch.tensor([47.5, 35.5]))
    # feature k of a stride-4 map sits at pixel 4 k + 1.5 (pixel-centre convention)
    fmap = torch.randn(1, 5, 6, 8, dtype=torch.float64)
    ij = torch.tensor([[0, 0], [3, 2], [7, 5]])
    xy = (4 * ij.double() + 1.5)[None]
    got = sample_points(fmap, xy, (24, 32))
    ref = torch.stack([fmap[0, :, y, x] for x, y in ij.tolist()])[None]
    assert torch.allclose(got, ref, atol=1e-12)


# ------------------------------------------------------------------------------ patch projection
def test_patch_projection_recovers_known_shift():
    """Fine features of image 1 are those of image 0 moved by (+8, -4) px; coarse tokens are
    orthogonal so P is the identity. The soft-argmax must land at centre + (8, -4) and the
    flattened patches must agree exactly (cosine 1) for tokens whose windows stay inside."""
    m = _model(feature_dim=64, fine_dim=64, patch_size=10, fine_temperature=0.02, pos_enc_weight=0.0, tau=0.5)
    g = torch.Generator().manual_seed(0)
    base = torch.randn(64, 15, 19, generator=g)  # a field of 2x2 blocks at stride-4 resolution
    ys, xs = torch.meshgrid(torch.arange(24), torch.arange(32), indexing="ij")
    # blocks pair the fine pixels around each token centre (x: 8c+3, 8c+4; y: 6r+2, 6r+3)
    fine0 = base[:, ys // 2 + 1, (xs + 1) // 2 + 1][None]
    fine1 = base[:, (ys + 1) // 2 + 1, (xs - 1) // 2 + 1][None]  # fine1(y, x) = fine0(y + 1, x - 2)
    coarse = 10.0 * torch.eye(64)[:16][None]
    with torch.no_grad():
        out = m.match_features({"coarse": coarse, "fine": fine0}, {"coarse": coarse, "fine": fine1})
    assert torch.equal(out["partner0"][0], torch.arange(16))
    assert torch.equal(out["matches0"][0], torch.arange(16))
    interior = [5, 6, 9, 10]
    c = out["coarse_keypoints0"][0, interior]
    expected = (c + torch.tensor([8.0, -4.0])).numpy()
    np.testing.assert_allclose(out["fine_keypoints1"][0, interior].numpy(), expected, atol=1e-4)
    np.testing.assert_allclose(out["patch_similarity0"][0, interior].numpy(), 1.0, atol=1e-5)
    # top-K ranks by patch similarity: the interior tokens come first
    assert set(out["match_indices"][0, :4].tolist()) == set(interior)


# ------------------------------------------------------------------------------ loss
def _scene(B: int = 1, H: int = 96, W: int = 128):
    """A fronto-parallel plane at 6 m seen by a camera moving (0.4, -0.1, 0.8) m with a yaw."""
    K = torch.tensor([[110.0, 0, 63.5], [0, 110.0, 47.5], [0, 0, 1]], dtype=torch.float64)
    a = np.deg2rad(2.0)
    T = torch.eye(4, dtype=torch.float64)  # T_0_1: camera 1 in camera 0
    T[:3, :3] = torch.tensor([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T[:3, 3] = torch.tensor([0.4, -0.1, 0.8])
    return {
        "K0": K.expand(B, 3, 3),
        "K1": K.expand(B, 3, 3),
        "T_0_1": T.expand(B, 4, 4),
        "depth0": torch.full((B, H, W), 6.0, dtype=torch.float64),
    }


def test_gt_geometry_and_projection_against_opencv():
    batch = _scene()
    R, t, Fm = gt_geometry(batch)
    x0 = token_centers((4, 4), (24, 32), torch.zeros((), dtype=torch.float64))[None]
    x1, ok = project_with_depth(x0, batch["depth0"], batch["K0"], batch["K1"], R, t, (96, 128))
    X0 = 6.0 * np.c_[x0[0].numpy(), np.ones(16)] @ np.linalg.inv(batch["K0"][0].numpy()).T
    rvec, _ = cv2.Rodrigues(R[0].numpy())
    ref, _ = cv2.projectPoints(X0, rvec, t[0].numpy(), batch["K1"][0].numpy(), None)
    inside = (ref[:, 0, 0] >= -0.5) & (ref[:, 0, 0] <= 127.5) & (ref[:, 0, 1] >= -0.5) & (ref[:, 0, 1] <= 95.5)
    assert torch.equal(ok[0], torch.from_numpy(inside)) and inside.sum() >= 8
    np.testing.assert_allclose(x1[0][ok[0]].numpy(), ref[inside, 0], atol=1e-9)
    assert sampson_distance(x0[0][ok[0]], x1[0][ok[0]], Fm[0]).max() < 1e-16


def test_huber_closed_form():
    d = torch.tensor([0.0, 4.0, 16.0, 100.0], dtype=torch.float64, requires_grad=True)
    r = huber_sampson(d, 4.0)
    np.testing.assert_allclose(r.detach().numpy(), [0.0, 2.0, 8.0, 4 * 10 - 8], atol=1e-12)
    r.sum().backward()
    assert torch.isfinite(d.grad).all()


def _hand_output(batch, shift_px: float = 0.0):
    """Model-like output whose soft and fine matches are the true projections (+ a shift)."""
    R, t, _ = gt_geometry(batch)
    x0 = token_centers((4, 4), (24, 32), torch.zeros((), dtype=torch.float64))[None]
    x1, ok = project_with_depth(x0, batch["depth0"], batch["K0"], batch["K1"], R, t, (96, 128))
    x1 = torch.where(ok[..., None], x1, x0) + shift_px
    M = 16
    return {
        "coarse_keypoints0": x0,
        "soft_keypoints1": x1.clone(),
        "fine_keypoints1": x1.clone(),
        "soft_mass0": torch.ones(1, M, dtype=torch.float64),
        "partner_prob0": torch.ones(1, M, dtype=torch.float64),
        "partner0": torch.zeros(1, M, dtype=torch.long),
        "log_assignment": torch.full((1, M, M), np.log(1 / M), dtype=torch.float64),
    }, ok


def test_loss_zero_on_true_matches_and_closed_form_nll():
    batch = _scene()
    out, ok = _hand_output(batch)
    L = SparseEpiMatcherLoss({"supervised_weight": 1.0}, SparseEpiMatcherConfig(**SMALL))(out, batch)
    assert L["sampson_coarse"].item() < 1e-12 and L["sampson_fine"].item() < 1e-12
    assert L["supervised_nll"].item() == pytest.approx(np.log(16))  # uniform P, no dustbin
    assert L["mask_fraction"].item() == pytest.approx(ok.double().mean().item())
    assert set(L) >= {"total", "sampson_coarse", "sampson_fine", "supervised_nll", "supervised_fine"}


def test_radius_mask_drops_far_matches_and_sampson_mask_without_depth():
    batch = _scene()
    out, _ = _hand_output(batch, shift_px=60.0)
    L = SparseEpiMatcherLoss({"mask_radius_px": 48.0})(out, batch)
    assert L["mask_fraction"].item() == 0.0 and L["total"].item() == 0.0
    nodepth = {k: v for k, v in batch.items() if k != "depth0"}
    L2 = SparseEpiMatcherLoss({"mask_sampson_px2": 1e9})(out, nodepth)  # "auto" -> sampson mask
    assert L2["mask_fraction"].item() == 1.0 and L2["total"].item() > 0
    with pytest.raises(KeyError, match="depth0"):
        SparseEpiMatcherLoss({"mask_mode": "radius"})(out, nodepth)
    L3 = SparseEpiMatcherLoss({"supervised_weight": 1.0, "mask_sampson_px2": 1e9})(out, nodepth)
    assert L3["supervised_nll"].item() == 0.0 and torch.equal(L3["total"], L2["total"])


def test_gradients_reach_resnet_weights():
    m = _model(dustbin=True).train()
    batch = {k: v.float() for k, v in _scene(B=2).items()}
    g = torch.Generator().manual_seed(0)
    batch.update(image0=torch.rand(2, 3, 96, 128, generator=g), image1=torch.rand(2, 3, 96, 128, generator=g))
    out = m(batch)
    L = SparseEpiMatcherLoss({"supervised_weight": 1.0, "mask_mode": "none"}, m.cfg)(out, batch)
    assert L["total"].shape == (2,)
    L["total"].mean().backward()
    for name in ("backbone.conv1.weight", "backbone.layer3.5.conv2.weight", "fine_head.1.weight", "bin_score"):
        grad = dict(m.named_parameters())[name].grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name


def test_deterministic_under_seed():
    x = torch.rand(1, 3, 96, 128, generator=torch.Generator().manual_seed(5))
    outs = []
    for _ in range(2):
        m = _model(seed=7).eval()
        with torch.inference_mode():
            outs.append(m({"image0": x, "image1": x.flip(-1)}))
    for k in ("log_assignment", "fine_keypoints1", "scores"):
        assert torch.equal(outs[0][k], outs[1][k]), k


# ------------------------------------------------------------------------------ matcher wrapper
def test_wrapper_returns_original_pixels_for_kitti_sized_input(tmp_path):
    from epidiff.data.resize import keypoints_to_original
    from epidiff.matchers import make_matcher
    from epidiff.matchers.epi import SparseEpiMatcherRunner

    cfg = {**SMALL, "tau": 0.05}
    runner = make_matcher("Sparse Epi Matcher", model=cfg, seed=1)
    assert isinstance(runner, SparseEpiMatcherRunner)
    g = np.random.default_rng(0)
    img0 = cv2.GaussianBlur(g.integers(0, 255, (370, 1226), dtype=np.uint8), (0, 0), 3)
    img1 = np.ascontiguousarray(np.roll(img0, 5, axis=1))
    c = runner.match(img0, img1)
    assert len(c) > 0
    scale = np.array([128 / 1226, 96 / 370])
    net_centres = token_centers((4, 4), (24, 32), torch.zeros((), dtype=torch.float64)).numpy()
    centres = keypoints_to_original(net_centres, scale)
    d = np.abs(c.x0[:, None, :] - centres[None]).sum(-1).min(1)
    assert d.max() < 1e-9  # every x0 is a token centre mapped to 1226 x 370 pixels
    assert c.x1[:, 0].min() >= -0.5 and c.x1[:, 0].max() <= 1225.5 and c.x1[:, 1].max() <= 369.5
    assert np.all(np.diff(c.scores) <= 0)

    # a checkpoint of the network (model name, configuration, weights) reproduces the same matches
    path = tmp_path / "m.pt"
    torch.save(
        {
            "model_name": "sparse_epi_matcher",
            "model_config": to_dict(runner.model.cfg),
            "model": runner.model.state_dict(),
        },
        path,
    )
    again = make_matcher("Sparse Epi Matcher", checkpoint=str(path))
    c2 = again.match(img0, img1)
    np.testing.assert_array_equal(c.x1, c2.x1)
    c3 = again.match_features(again.extract(img0), again.extract(img1))  # the features, reusable
    np.testing.assert_array_equal(c3.x1, c2.x1)


def test_wrapper_checkpoint_errors(tmp_path):
    from epidiff.matchers import make_matcher

    def load(path):
        return make_matcher("Sparse Epi Matcher", checkpoint=str(path))

    def save(state, cfg, path):
        torch.save({"model_name": "sparse_epi_matcher", "model_config": to_dict(cfg), "model": state}, path)

    with pytest.raises(CheckpointError, match="not found"):
        load(tmp_path / "missing.pt")
    m = _model()
    bad = tmp_path / "bad.pt"
    state = m.state_dict()
    state.pop("lateral8.weight")
    save(state, m.cfg, bad)
    with pytest.raises(CheckpointError, match="lateral8.weight"):
        load(bad)
    torch.save({"weights": 1}, bad)
    with pytest.raises(CheckpointError, match="holds no model name"):
        load(bad)
    save(m.state_dict(), dataclasses.replace(m.cfg, fine_dim=8), bad)
    with pytest.raises(CheckpointError, match="do not fit"):
        load(bad)


def test_wrapper_loads_training_checkpoint(tmp_path):
    """A checkpoint of epidiff.train (written by save_checkpoint) is rebuilt from the model name and
    configuration it stores; its task name is never looked up."""
    from epidiff.matchers import make_matcher
    from epidiff.train import save_checkpoint
    from helpers import checkpoint_state

    m = _model(seed=3)
    state = checkpoint_state(
        m,
        "test-sparse-epi-matcher",
        {"model": to_dict(m.cfg)},
        model_name="sparse_epi_matcher",
        model_config=to_dict(m.cfg),
    )
    path = save_checkpoint(tmp_path / "ckpt.pt", state)
    loaded = make_matcher("Sparse Epi Matcher", checkpoint=str(path), model={"tau": 0.3}).model
    assert loaded.cfg.tau == 0.3 and loaded.cfg.fine_dim == SMALL["fine_dim"]
    for k, v in m.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k


def test_far_depth_is_unknown_for_mask_and_supervision():
    """Depth beyond max_depth_m (sky) gives no true position: no radius mask, dustbin target."""
    batch = _scene()
    out, ok = _hand_output(batch)
    far = batch["depth0"].clone()
    far[:, :48] = 1000.0  # the top half of the image is "sky"
    batch_far = {**batch, "depth0": far}
    x0 = out["coarse_keypoints0"]
    top = x0[0, :, 1] < 47.5
    cfg = {"supervised_weight": 1.0, "max_depth_m": 100.0}
    L = SparseEpiMatcherLoss(cfg, SparseEpiMatcherConfig(**SMALL))(out, batch_far)
    expect = (ok[0] & ~top).double().mean().item()
    assert 0 < expect < ok.double().mean().item()
    assert L["mask_fraction"].item() == pytest.approx(expect)
    # without the limit the same sky tokens count as valid (1000 m is a finite depth)
    L_inf = SparseEpiMatcherLoss({"supervised_weight": 1.0}, SparseEpiMatcherConfig(**SMALL))(out, batch_far)
    assert L_inf["mask_fraction"].item() > L["mask_fraction"].item()
    # with a dustbin the far tokens' NLL target is the dustbin column
    M = 16
    logA = torch.full((1, M + 1, M + 1), -30.0, dtype=torch.float64)
    logA[0, torch.arange(M), M] = 0.0  # every token fully in the dustbin
    L_bin = SparseEpiMatcherLoss(cfg, SparseEpiMatcherConfig(**SMALL))({**out, "log_assignment": logA}, batch_far)
    invalid = (~ok[0] | top).double()
    assert L_bin["supervised_nll"].item() == pytest.approx(30.0 * (1 - invalid.mean().item()))
    with pytest.raises(ConfigError, match="max_depth_m"):
        SparseEpiMatcherLossConfig(max_depth_m=0.0)


def test_robust_none_is_the_plain_sampson_distance():
    """``robust="none"`` (the paper's pure Sampson loss): the mean of ``d / 2`` itself, equal to the
    Huber loss below the knee and above it beyond (Huber grows like ``sqrt(d)`` there)."""
    batch = _scene()
    out, _ = _hand_output(batch, shift_px=20.0)
    _, _, Fm = gt_geometry(batch)
    d = sampson_distance(out["coarse_keypoints0"], out["soft_keypoints1"], Fm)
    plain = SparseEpiMatcherLoss({"robust": "none", "mask_mode": "none"})(out, batch)
    assert plain["sampson_coarse"].item() == pytest.approx(0.5 * d.mean().item(), rel=1e-9)
    huber = SparseEpiMatcherLoss({"mask_mode": "none"})(out, batch)
    wide = SparseEpiMatcherLoss({"mask_mode": "none", "huber_px": 1e4})(out, batch)
    assert huber["sampson_coarse"].item() < plain["sampson_coarse"].item()
    assert wide["sampson_coarse"].item() == pytest.approx(plain["sampson_coarse"].item(), rel=1e-9)
    with pytest.raises(ConfigError, match="robust"):
        SparseEpiMatcherLossConfig(robust="cauchy")
