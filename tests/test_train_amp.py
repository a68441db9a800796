"""Mixed precision keeps the geometry exact: under ``torch.autocast`` (bfloat16 on CPU here, the
same code path as ``train.amp`` on CUDA) the network layers run in reduced precision while
Sampson distances, epipolar lines, F / E construction, the weighted 8-point solves and the
losses' geometry give the float32 (or float64) numbers of a run without autocast.

Two kinds of checks:

* geometry alone, called inside and outside autocast on the same inputs: equal to 1e-5 relative
  (in practice bit-identical), and never in a reduced dtype;
* one training step's loss of every stage's task (matcher, ddpm, graph, dsac, dfm), with the same
  weights, batch and RNG, in float32 and under bfloat16 autocast. Tolerance: bfloat16 keeps 8
  significant bits (relative rounding 2^-8 = 0.4 %); a few layers of such rounding in the network
  move a loss by about a percent, so the losses must agree to ``rtol = 5e-2``. Without exact
  geometry the Stage-1 loss does not (its Sampson distances were off by an order of magnitude).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from epidiff.config import from_dict
from epidiff.data.render import RenderConfig, render_kitti_layout
from epidiff.geometry.epipolar import (
    epipolar_line_projection,
    essential_from_Rt,
    fundamental_from_essential,
    normalize_with_K,
    sampson_distance,
)
from epidiff.geometry.precision import exact_float, exact_geometry
from epidiff.geometry.se3 import so3_exp
from epidiff.geometry.solvers import project_to_essential, weighted_eight_point
from epidiff.models.dfm import essential_distance, pixel_sampson, virtual_loss
from epidiff.models.graph_svd import GraphSVDConfig, graph_svd_losses, weighted_svd_hypotheses
from epidiff.models.matcher_loss import SparseEpiMatcherLoss, gt_geometry
from epidiff.data.roots import open_root, root_spec
from epidiff.train.pair_data import PairDataset
from epidiff.train.tasks import MatcherTask
from epidiff.train.tasks.baselines_task import make_dfm_task, make_dsac_task
from epidiff.train.tasks.ddpm_task import make_ddpm_task
from epidiff.train.tasks.graph_task import make_graph_task

pytestmark = pytest.mark.usefixtures("two_threads")

BF16 = torch.bfloat16
LOSS_RTOL = 5e-2  # bfloat16 network layers (module docstring)
EXACT_RTOL = 1e-5  # geometry: the same numbers as without autocast


def autocast():
    return torch.autocast("cpu", dtype=BF16)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return float(((a - b).abs() / b.abs().clamp_min(1e-12)).max())


def _scene(B: int = 2, N: int = 300, noise_px: float = 0.5, seed: int = 0):
    """Pixel correspondences of a 640 x 480 camera (f = 320) with small noise, the true F, R, t, K."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[320.0, 0, 320], [0, 320, 240], [0, 0, 1]])
    R = torch.as_tensor(so3_exp(np.array([0.02, -0.03, 0.01])), dtype=torch.float32)
    t = torch.tensor([0.3, 0.05, 1.0])
    X = torch.cat([torch.rand(B, N, 2, generator=g) * 8 - 4, torch.rand(B, N, 1, generator=g) * 10 + 5], -1)
    X1 = X @ R.T + t
    x0 = (X @ K.T)[..., :2] / X[..., 2:]
    x1 = (X1 @ K.T)[..., :2] / X1[..., 2:] + noise_px * torch.randn(B, N, 2, generator=g)
    Fm = fundamental_from_essential(essential_from_Rt(R, t), K, K)
    return x0, x1, Fm.expand(B, 3, 3), R, t, K


# ---------------------------------------------------------------------------- the helper itself
class TestExactGeometry:
    def test_context_and_decorator_switch_autocast_off_and_back(self):
        @exact_geometry()
        def inside() -> bool:
            return torch.is_autocast_enabled("cpu")

        a = torch.randn(4, 4)
        with autocast():
            assert (a @ a).dtype == BF16 and not inside()
            with exact_geometry():
                assert not torch.is_autocast_enabled("cpu") and (a @ a).dtype == torch.float32
                with exact_geometry():  # nests
                    assert not torch.is_autocast_enabled("cpu")
            assert torch.is_autocast_enabled("cpu") and (a @ a).dtype == BF16
        assert not inside() and not torch.is_autocast_enabled("cpu")

    def test_exact_float(self):
        assert exact_float(torch.zeros(2, dtype=BF16)).dtype == torch.float32
        assert exact_float(torch.zeros(2, dtype=torch.float16)).dtype == torch.float32
        assert exact_float(torch.zeros(2, dtype=torch.float64)).dtype == torch.float64
        i = torch.zeros(2, dtype=torch.long)
        assert exact_float(i) is i


# ---------------------------------------------------------------------------- geometry functions
class TestGeometryUnderAutocast:
    def test_sampson_distance_is_float32_exact(self):
        x0, x1, Fm, *_ = _scene()
        ref = sampson_distance(x0, x1, Fm)
        with autocast():
            d = sampson_distance(x0, x1, Fm)
        assert d.dtype == torch.float32
        assert _rel(d, ref) < EXACT_RTOL
        assert 0.05 < float(ref.median()) < 5.0  # sub-pixel noise: a meaningful, small distance

    def test_fundamental_and_essential_are_float32_exact(self):
        _, _, Fm, R, t, K = _scene()
        with autocast():
            E = essential_from_Rt(R, t)
            Fa = fundamental_from_essential(E, K, K)
        assert E.dtype == Fa.dtype == torch.float32
        assert _rel(E, essential_from_Rt(R, t)) < EXACT_RTOL
        assert float((Fa - Fm[0]).abs().max() / Fm.abs().max()) < EXACT_RTOL

    def test_line_projection_and_normalisation_are_exact(self):
        x0, x1, Fm, _, _, K = _scene()
        ref = epipolar_line_projection(x0, x1, Fm)
        ref_n = normalize_with_K(x0, K)
        with autocast():
            got = epipolar_line_projection(x0, x1, Fm)
            got_n = normalize_with_K(x0, K)
        for a, b in zip(got + (got_n,), ref + (ref_n,)):
            assert a.dtype == torch.float32 and _rel(a, b) < EXACT_RTOL

    def test_reduced_precision_inputs_are_computed_in_float32(self):
        x0, x1, Fm, *_ = _scene()
        d = sampson_distance(x0.to(BF16), x1.to(BF16), Fm)
        assert d.dtype == torch.float32
        ref = sampson_distance(x0.to(BF16).float(), x1.to(BF16).float(), Fm)
        assert _rel(d, ref) < EXACT_RTOL

    def test_weighted_eight_point_is_exact(self):
        x0, x1, _, _, _, K = _scene()
        w = torch.rand(x0.shape[:2], generator=torch.Generator().manual_seed(1))
        ref = weighted_eight_point(x0, x1, w, K.expand(2, 3, 3))
        with autocast():
            E = weighted_eight_point(x0, x1, w, K.expand(2, 3, 3))
            P = project_to_essential(E)
        assert E.dtype == torch.float32 and _rel(E, ref) < EXACT_RTOL
        assert P.dtype == torch.float32

    def test_weighted_svd_hypotheses_and_graph_losses_are_exact(self):
        x0, x1, Fm, R, t, K = _scene()
        B, N = x0.shape[:2]
        w = torch.rand(B, 3, N, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
        mask = torch.ones(B, N, dtype=torch.bool)
        Kb = K.expand(B, 3, 3)
        ref = weighted_svd_hypotheses(x0, x1, Kb, w, mask, 25.0, 0.2)
        with autocast():
            got = weighted_svd_hypotheses(x0, x1, Kb, w, mask, 25.0, 0.2)
        for k in ("E", "sampson", "score", "prob"):
            assert got[k].dtype == torch.float64 and _rel(got[k], ref[k]) < EXACT_RTOL, k
        E_gt = essential_from_Rt(R, t).expand(B, 3, 3)
        out = {"passes": [dict(ref, weights=w)]}
        cfg = GraphSVDConfig()
        l_ref = graph_svd_losses(out, x0, x1, mask, Fm, E_gt, cfg)
        with autocast():
            l_got = graph_svd_losses(out, x0, x1, mask, Fm, E_gt, cfg)
        for k in l_ref:
            assert _rel(l_got[k], l_ref[k]) < EXACT_RTOL, k

    def test_dfm_dsac_geometry_is_exact(self):
        x0, x1, _, R, t, K = _scene()
        B, N = x0.shape[:2]
        Kb = K.expand(B, 3, 3)
        E_gt = essential_from_Rt(R, t).expand(B, 3, 3)
        E = weighted_eight_point(x0, x1, None, Kb)
        mask = torch.ones(B, N, dtype=torch.bool)
        ref = (pixel_sampson(x0, x1, E, Kb), essential_distance(E, E_gt), virtual_loss(x0, x1, mask, E, E_gt, Kb, 10.0))
        with autocast():
            got = (
                pixel_sampson(x0, x1, E, Kb),
                essential_distance(E, E_gt),
                virtual_loss(x0, x1, mask, E, E_gt, Kb, 10.0),
            )
        for a, b in zip(got, ref):
            assert a.dtype == torch.float64 and _rel(a, b) < EXACT_RTOL

    def test_matcher_loss_of_fixed_outputs_is_exact(self):
        """The Stage-1 loss of the same model outputs, inside and outside autocast."""
        x0, x1, _, R, t, K = _scene(N=64, noise_px=2.0)
        B, M = x0.shape[:2]
        T = torch.eye(4).repeat(B, 1, 1)
        T[:, :3, :3], T[:, :3, 3] = R.T, -(R.T @ t)  # T_0_1 = inv([R | t])
        g = torch.Generator().manual_seed(3)
        out = {
            "coarse_keypoints0": x0,
            "soft_keypoints1": x1,
            "fine_keypoints1": x1 + 0.3,
            "soft_mass0": torch.rand(B, M, generator=g),
            "partner_prob0": torch.rand(B, M, generator=g),
        }
        batch = {"K0": K.expand(B, 3, 3), "K1": K.expand(B, 3, 3), "T_0_1": T}
        loss = SparseEpiMatcherLoss({"mask_mode": "none"})
        ref = loss(out, batch)
        with autocast():
            got = loss(out, batch)
        for k in ("total", "sampson_coarse", "sampson_fine", "median_sampson_coarse"):
            assert got[k].dtype == torch.float32 and _rel(got[k], ref[k]) < EXACT_RTOL, k
        # bfloat16 keypoints (as a reduced-precision head would give) are scored in float32
        with autocast():
            low = loss({k: v.to(BF16) for k, v in out.items()}, batch)
        assert low["total"].dtype == torch.float32


# ---------------------------------------------------------------------------- one step per task
def _step_losses(task, model, batch, seed: int = 0) -> tuple[dict, dict]:
    """``task.loss`` in float32 and under bfloat16 autocast: same weights, batch and RNG state."""
    model.train()
    torch.manual_seed(seed)
    ref = task.loss(model, batch)
    torch.manual_seed(seed)
    with autocast():
        got = task.loss(model, batch)
    assert torch.isfinite(ref["total"]).all() and torch.isfinite(got["total"]).all()
    got["total"].float().mean().backward()  # the mixed-precision step's backward goes through
    return ref, got


def _assert_close_loss(ref: dict, got: dict, keys=("total",)) -> None:
    for k in keys:
        r, g = ref[k].detach().double().mean(), got[k].detach().double().mean()
        assert abs(float(g - r)) <= LOSS_RTOL * abs(float(r)) + 1e-6, (k, float(r), float(g))


@pytest.fixture(scope="module")
def tiny_render(tmp_path_factory):
    root = tmp_path_factory.mktemp("amp_render") / "kitti"
    cfg = from_dict(
        RenderConfig,
        dict(height=96, width=128, n_frames=2, texture_size=128, noise_sigma=0.0, blur_px=0.0, exposure_jitter=0.0),
    )
    render_kitti_layout(root, ["00"], cfg, progress=False)
    return root


# soft assignments (temperatures 10): the keypoints move with the network's rounding only in
# proportion to 1 / temperature, so a float32 / bfloat16 difference left in the Stage-1 loss is the
# geometry's (measured: < 1 % with exact geometry; sampson_coarse 20-28 % off, its median up to
# 40 %, with the Sampson terms computed in bfloat16)
MATCHER_MODEL = dict(
    feature_dim=32,
    fine_dim=16,
    patch_size=6,
    sinkhorn_iters=10,
    sinkhorn_tol=None,  # a fixed count of soft iterations, raw tokens: the precision of the loss
    token_norm="none",  #   is what this measures, not the convergence of the transport
    top_k=16,
    tau=0.0,
    temperature=10.0,
    fine_temperature=10.0,
)


def _matcher_task_and_batch(root, **model):
    task = MatcherTask(
        dict(
            roots=[root_spec("render", str(root), "00")],
            image_hw=[96, 128],
            max_baseline=1,
            model=dict(MATCHER_MODEL, **model),
            precise_bn_pairs=0,
        )
    )
    seqs, depth = open_root(root_spec("render", str(root), "00"))
    ds = PairDataset(seqs, np.array([[0, 0, 1], [0, 1, 0]]), (96, 128), depth)
    return task, default_collate([ds[0], ds[1]])


def _decided(out32: dict, out16: dict) -> torch.Tensor:
    """``(B, M)`` True where a token's partner (``argmax_j log P_ij``) is decided outside the
    rounding of the network: its two best partners in the float32 run are further apart than
    twice the largest ``log P`` difference between the two runs. Elsewhere (a near tie) either
    run may pick either partner, on any CPU, and the fine keypoint then sits in another window."""
    M, N = out32["assignment"].shape[1:]
    lp32, lp16 = out32["log_assignment"][:, :M, :N], out16["log_assignment"][:, :M, :N]
    err = (lp16 - lp32).abs().amax(dim=(1, 2))
    best = lp32.topk(2, dim=2).values
    return (best[..., 0] - best[..., 1]) > 2 * err[:, None]


class TestOneStepPerStage:
    def test_matcher_stage1(self, tiny_render):
        task, batch = _matcher_task_and_batch(tiny_render)
        torch.manual_seed(0)
        model = task.build_model()
        ref, got = _step_losses(task, model, batch)
        # the coarse terms are continuous in the network's outputs: the loss agrees as a whole
        _assert_close_loss(ref, got, ("sampson_coarse", "median_sampson_coarse"))
        images = {"image0": batch["image0"], "image1": batch["image1"]}
        geo = {k: batch[k] for k in ("K0", "K1", "T_0_1", "depth0")}
        with torch.no_grad():
            out32 = model(images)
            with autocast():
                out16 = model(images)
        # the fine stage: every partner decided outside the network's rounding is the same, and
        # on those tokens the fine keypoints and their Sampson distances agree
        decided = _decided(out32, out16)
        assert float(decided.float().mean()) > 0.5  # the check below covers most tokens
        same = out32["partner0"] == out16["partner0"]
        assert bool(same[decided].all()), "a partner flipped under autocast where the float32 run had a clear margin"
        kp32, kp16 = out32["fine_keypoints1"], out16["fine_keypoints1"]
        assert kp16.dtype == torch.float32
        assert float((kp16 - kp32)[same].abs().max()) < 0.05  # px: the network's rounding only
        _, _, Fm = gt_geometry(geo)
        d32 = sampson_distance(out32["coarse_keypoints0"], kp32, Fm)[same]
        d16 = sampson_distance(out16["coarse_keypoints0"], kp16, Fm)[same]
        assert abs(float(d16.mean() - d32.mean())) <= LOSS_RTOL * float(d32.mean())
        # the loss of the autocast forward's own outputs: the same inside and outside autocast
        with torch.no_grad(), autocast():
            inside = task.loss_fn(out16, geo)
        with torch.no_grad():
            outside = task.loss_fn(out16, geo)
        for k in ("total", "sampson_coarse", "sampson_fine", "median_sampson_coarse"):
            assert _rel(inside[k], outside[k]) < EXACT_RTOL, k

    def test_matcher_fine_stage_is_float32_function_of_features(self, tiny_render):
        """Given the network's own (bfloat16) features, the matching and the whole fine stage
        under autocast give the float32 numbers of the same features brought to float32 outside
        autocast: bit for bit, on a CPU with native bfloat16 kernels or without them, since no
        reduced-precision arithmetic is left after the feature maps."""
        task, batch = _matcher_task_and_batch(tiny_render, fine_temperature=0.1)
        torch.manual_seed(0)
        model = task.build_model().eval()
        with torch.no_grad(), autocast():
            feats = model.extract(torch.cat([batch["image0"], batch["image1"]], 0))
        assert feats["fine"].dtype == BF16  # the network layers did run in reduced precision
        f0 = {k: v[:2] for k, v in feats.items()}
        f1 = {k: v[2:] for k, v in feats.items()}
        with torch.no_grad(), autocast():
            got = model.match_features(f0, f1)
        with torch.no_grad():
            ref = model.match_features(*({k: v.float() for k, v in f.items()} for f in (f0, f1)))
        for k in ("partner0", "matches0", "match_indices", "match_mask"):
            assert torch.equal(got[k], ref[k]), k
        for k in (
            "scores_matrix",
            "assignment",
            "soft_keypoints1",
            "fine_keypoints1",
            "patch_similarity0",
            "keypoints1",
        ):
            assert got[k].dtype == torch.float32, k
            assert float((got[k] - ref[k]).abs().max()) <= EXACT_RTOL * float(ref[k].abs().max()), k
        # the fine keypoints moved off the partner centres: the soft-argmax did something
        c1 = got["coarse_keypoints1"].gather(1, got["partner0"][..., None].expand(-1, -1, 2))
        assert float((got["fine_keypoints1"] - c1).abs().max()) > 0.1

    def test_matcher_keypoints_are_float32_products(self, tiny_render):
        """Under autocast the soft correspondences are the exact float32 weighted means of the
        token centres under the model's own assignment P (the product is not rounded to bf16)."""
        task, batch = _matcher_task_and_batch(tiny_render, temperature=0.1, fine_temperature=0.1)
        torch.manual_seed(0)
        model = task.build_model().eval()
        with torch.no_grad(), autocast():
            out = model({"image0": batch["image0"], "image1": batch["image1"]})
        P, c = out["assignment"].double(), out["coarse_keypoints1"][0].double()
        soft = (P @ c) / P.sum(2, keepdim=True)
        assert out["soft_keypoints1"].dtype == out["fine_keypoints1"].dtype == torch.float32
        assert _rel(out["soft_keypoints1"], soft) < EXACT_RTOL

    def test_ddpm_stage2(self):
        task = make_ddpm_task(
            dict(
                data="synthetic",
                synthetic_pairs=4,
                synthetic_points=48,
                model=dict(d_model=16, n_layers=1, num_steps=10, ddim_steps=2),
            )
        )
        batch = task.collate([task.train_dataset()[i] for i in range(2)])
        torch.manual_seed(0)
        model = task.build_model()
        # the output layer starts at zero (eps_hat = 0 in any precision): the loss is then pure
        # diffusion / geometry arithmetic, and must be exact under autocast
        ref, got = _step_losses(task, model, batch)
        for k in ("total", "samp", "ddpm", "rec", "sampson_px2"):
            assert _rel(got[k].detach(), ref[k].detach()) < EXACT_RTOL, k
        with torch.no_grad():  # a trained-like output layer: the network's rounding enters the loss
            torch.nn.init.normal_(model.out[1].weight, std=0.3)
        model.zero_grad()
        ref, got = _step_losses(task, model, batch)
        _assert_close_loss(ref, got, ("total", "ddpm", "rec", "samp"))

    def test_graph_stage3(self):
        task = make_graph_task(
            dict(data="synthetic", synthetic_pairs=4, synthetic_points=48, model=dict(d_model=16, n_layers=1))
        )
        batch = task.collate([task.train_dataset()[i] for i in range(2)])
        torch.manual_seed(0)
        model = task.build_model()
        ref, got = _step_losses(task, model, batch)
        _assert_close_loss(ref, got, ("total", "align", "epi", "svd"))

    @pytest.mark.parametrize("make", [make_dsac_task, make_dfm_task], ids=["dsac", "dfm"])
    def test_baselines(self, make):
        task = make(dict(data="synthetic", synthetic_pairs=4, synthetic_points=48))
        batch = task.collate([task.train_dataset()[i] for i in range(2)])
        torch.manual_seed(0)
        model = task.build_model()
        ref, got = _step_losses(task, model, batch)
        _assert_close_loss(ref, got)
