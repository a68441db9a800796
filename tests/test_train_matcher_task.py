"""Stage-1 training glue: pair data, the "matcher" task, its checkpoint in the matcher wrapper."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from epidiff.config import from_dict
from epidiff.data.pairs import build_pair_index
from epidiff.data.render import RenderConfig, render_kitti_layout
from epidiff.data.resize import keypoints_to_network, resize_image_and_K
from epidiff.errors import ConfigError, DatasetError
from epidiff.geometry.epipolar import sampson_distance
from epidiff.geometry.se3 import point_transform
from epidiff.matchers import Correspondences, make_matcher
from epidiff.train import TrainConfig, load_model_from_checkpoint, train
from epidiff.data.roots import open_root, open_roots, root_spec
from epidiff.train.pair_data import PairDataset, split_pairs
from epidiff.train.tasks import MatcherTask

RENDER_HW = (120, 200)  # original (rendered) size; the network runs at NET_HW
NET_HW = (96, 128)
TINY_MODEL = dict(feature_dim=32, fine_dim=16, patch_size=6, top_k=16, tau=0.0)


pytestmark = pytest.mark.usefixtures("two_threads")


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    """Three rendered KITTI-layout sequences of 4 frames with exact depth."""
    root = tmp_path_factory.mktemp("rendered") / "kitti"
    cfg = from_dict(
        RenderConfig,
        dict(
            height=RENDER_HW[0],
            width=RENDER_HW[1],
            n_frames=4,
            texture_size=128,
            noise_sigma=0.0,
            blur_px=0.0,
            exposure_jitter=0.0,
        ),
    )
    render_kitti_layout(root, ["00", "01", "02"], cfg, progress=False)
    return root


def _depth_projection(seq, i, j, n=40, seed=0):
    """Pixels of frame i (original) and their exact positions in frame j from depth and pose."""
    depth = seq.load_depth(i)
    H, W = depth.shape
    rng = np.random.default_rng(seed)
    u, v = rng.integers(0, W, 4 * n), rng.integers(0, H, 4 * n)
    z = depth[v, u].astype(np.float64)
    ok = np.isfinite(z) & (z > 0) & (z < 200)
    u, v, z = u[ok][:n], v[ok][:n], z[ok][:n]
    x0 = np.stack([u, v], 1).astype(np.float64)
    X = z[:, None] * (np.c_[x0, np.ones(len(x0))] @ np.linalg.inv(seq.K).T)
    R, t = point_transform(seq.T_i_j(i, j))
    Xj = X @ R.T + t
    x1 = (Xj @ seq.K.T)[:, :2] / Xj[:, 2:]
    return x0, x1


class TestPairData:
    def test_item_geometry_against_depth_projection(self, tiny_root):
        seqs, depth = open_root(root_spec("render", str(tiny_root), "00"))
        ds = PairDataset(seqs, np.array([[0, 0, 2]]), NET_HW, depth)
        item = ds[0]
        assert item["image0"].shape == (1, *NET_HW) and item["image0"].dtype == torch.float32
        assert 0.0 <= float(item["image0"].min()) and float(item["image0"].max()) <= 1.0
        assert item["T_i_j"].dtype == torch.float64 and bool(item["has_depth"])
        seq = seqs[0]
        np.testing.assert_allclose(item["T_i_j"].numpy(), np.linalg.inv(seq.T_w_c[0]) @ seq.T_w_c[2], atol=1e-12)
        # K and F at network resolution: exact depth-projected correspondences, moved to network
        # pixels by the resize map, lie on the epipolar lines of F_gt
        x0, x1 = _depth_projection(seq, 0, 2)
        s = item["scale_xy"].numpy()
        d = sampson_distance(keypoints_to_network(x0, s), keypoints_to_network(x1, s), item["F_gt"].numpy())
        assert np.max(d) < 1e-6
        _, K_r, _ = resize_image_and_K(seq.load_left(0), seq.K, NET_HW)
        np.testing.assert_allclose(item["K"].numpy(), K_r)
        assert item["depth0"].shape == NET_HW and np.isfinite(item["depth0"].numpy()).mean() > 0.9

    def test_real_tartanair_item(self, tartanair_root):
        seqs, depth = open_root(root_spec("tartanair", str(tartanair_root)))
        assert depth[0] is not None
        item = PairDataset(seqs, np.array([[0, 0, 1]]), (240, 320), depth)[0]
        x0, x1 = _depth_projection(seqs[0], 0, 1)
        d = sampson_distance(
            keypoints_to_network(x0, item["scale_xy"].numpy()),
            keypoints_to_network(x1, item["scale_xy"].numpy()),
            item["F_gt"].numpy(),
        )
        assert np.median(d) < 1e-6 and bool(item["has_depth"])

    def test_real_kitti_has_no_depth(self, kitti_root):
        seqs, depth = open_root(root_spec("kitti", str(kitti_root), "06", n_frames=3))
        item = PairDataset(seqs, np.array([[0, 0, 1]]), NET_HW, depth)[0]
        assert depth == [None] and not bool(item["has_depth"]) and torch.isnan(item["depth0"]).all()

    def test_split_whole_sequences(self):
        index = build_pair_index([10, 12, 8, 9, 11], max_baseline=3)
        train_idx, val_idx = split_pairs(index, 0.4, seed=1)
        assert len(train_idx) + len(val_idx) == len(index)
        assert not set(train_idx[:, 0]) & set(val_idx[:, 0]) and len(set(val_idx[:, 0])) == 2
        again = split_pairs(index, 0.4, seed=1)
        np.testing.assert_array_equal(again[1], val_idx)

    def test_split_single_sequence_by_last_frames(self):
        index = build_pair_index([20], max_baseline=3)
        train_idx, val_idx = split_pairs(index, 0.25)
        assert train_idx[:, 1:].max() < val_idx[:, 1:].min()  # no frame shared, straddling pairs dropped
        assert val_idx[:, 1].min() == 15 and train_idx[:, 2].max() == 14

    def test_bad_inputs(self, tiny_root):
        with pytest.raises(ConfigError, match="val_fraction"):
            split_pairs(build_pair_index([5, 5], 1), 1.0)
        with pytest.raises(ConfigError, match="layout"):
            root_spec("euroc", str(tiny_root))
        with pytest.raises(DatasetError, match="depth_0"):
            open_root({"layout": "render", "root": str(tiny_root / "missing"), "seqs": ["00"]})


class TestMatcherTask:
    def _params(self, root, **kw):
        p = dict(
            roots=[root_spec("render", str(root))],
            image_hw=list(NET_HW),
            max_baseline=2,
            val_fraction=0.34,
            model=TINY_MODEL,
            loss=dict(supervised_weight=0.5),
            precise_bn_pairs=4,
        )
        p.update(kw)
        return p

    def test_mixed_depth_batch_equals_separate_losses(self, tiny_root):
        roots = [root_spec("render", str(tiny_root), "00;01"), root_spec("kitti", str(tiny_root), "02", depth="none")]
        task = MatcherTask(self._params(tiny_root, roots=roots, loss={}))
        seqs, depth = open_roots(task.cfg.roots)
        assert [d is not None for d in depth] == [True, True, False]
        ds = PairDataset(seqs, np.array([[0, 0, 1], [2, 0, 1]]), NET_HW, depth)
        torch.manual_seed(0)
        model = task.build_model().eval()
        with torch.no_grad():
            mixed = task.loss(model, default_collate([ds[0], ds[1]]))
            alone = [task.loss(model, default_collate([ds[k]])) for k in (0, 1)]
        for key in ("total", "sampson_coarse", "mask_fraction"):
            np.testing.assert_allclose(mixed[key].numpy(), [alone[0][key][0], alone[1][key][0]], rtol=1e-5, atol=1e-7)

    def test_depth_term_needs_depth_everywhere(self, tiny_root):
        roots = [root_spec("kitti", str(tiny_root), "00;01", depth="none")]
        task = MatcherTask(self._params(tiny_root, roots=roots))
        with pytest.raises(DatasetError, match="needs depth"):
            task.train_dataset()

    def test_unknown_parameter(self, tiny_root):
        with pytest.raises(ConfigError, match="lr_typo"):
            MatcherTask(self._params(tiny_root, lr_typo=1))

    def test_train_checkpoint_wrapper(self, tiny_root, tmp_path):
        task = MatcherTask(self._params(tiny_root, max_val_pairs=2))
        assert len(task.train_dataset()) == 10 and len(task.val_dataset()) == 2  # 2 x 5 pairs; 2 of the held-out 5
        cfg = from_dict(
            TrainConfig, dict(epochs=1, batch_size=2, lr=1e-3, ckpt_out=str(tmp_path / "m.pt"), max_steps_per_epoch=2)
        )
        result = train(task, cfg, progress=False)
        row = result.history[0]
        assert np.isfinite(row["train_total"]) and np.isfinite(row["val_total"]) and row["val_supervised_nll"] > 0
        ckpt = torch.load(result.best_path, weights_only=True)
        assert ckpt["task"] == "matcher"
        val_names = {q["name"] for q in ckpt["data"]["val"]["sequences"]}
        assert len(val_names) == 1 and not val_names & {q["name"] for q in ckpt["data"]["train"]["sequences"]}
        json.dumps(ckpt["task_params"])

        model = load_model_from_checkpoint(result.best_path)
        for k, v in model.state_dict().items():
            torch.testing.assert_close(v, ckpt["model"][k])

        seq = open_root(root_spec("render", str(tiny_root), "02"))[0][0]
        img0, img1 = seq.load_left(0), seq.load_left(1)
        matcher = make_matcher("Sparse Epi Matcher", checkpoint=str(result.best_path))
        corr = matcher.match(img0, img1)
        assert isinstance(corr, Correspondences) and len(corr) > 0
        # independent path: the checkpoint's model on images resized here, keypoints mapped back by hand
        r0, _, s = resize_image_and_K(img0, seq.K, NET_HW)
        r1, _, _ = resize_image_and_K(img1, seq.K, NET_HW)
        with torch.no_grad():
            out = model(
                {
                    "image0": torch.from_numpy(r0)[None, None].float() / 255,
                    "image1": torch.from_numpy(r1)[None, None].float() / 255,
                }
            )
        keep = out["match_mask"][0]
        k1 = out["keypoints1"][0][keep].double().numpy()
        np.testing.assert_allclose(corr.x1, (k1 + 0.5) / s - 0.5, atol=1e-3)
        # x0 are token centres ((c + 0.5) 32 - 0.5, (r + 0.5) 24 - 0.5) of the network grid, so in
        # ORIGINAL pixels they are exactly these 16 points (u = (u_r + 0.5) / s - 0.5)
        rr, cc = np.meshgrid(np.arange(NET_HW[0] // 24), np.arange(NET_HW[1] // 32), indexing="ij")
        centres = np.stack([(cc + 0.5) * 32 / s[0] - 0.5, (rr + 0.5) * 24 / s[1] - 0.5], -1).reshape(-1, 2)
        dist = np.linalg.norm(corr.x0[:, None] - centres[None], axis=-1).min(axis=1)
        assert dist.max() < 1e-6 and centres[:, 0].max() > NET_HW[1]  # original pixels, not network pixels

    def test_precise_bn_is_the_mean_over_calibration_pairs(self, tiny_root):
        task = MatcherTask(self._params(tiny_root, precise_bn_pairs=4, precise_bn_batch=2))
        torch.manual_seed(0)
        model = task.build_model()
        ds = task.train_dataset()
        grabbed = []
        hook = model.backbone.bn1.register_forward_hook(lambda mod, inp, out: grabbed.append(inp[0].detach()))
        assert task.recalibrate_bn(model) == 4 and not model.training
        hook.remove()
        # independent: the mean of bn1's inputs (conv1 outputs) over all images of the 4 pairs
        x = torch.cat(grabbed)  # (2 * 4, 64, h, w): two equal batches of 2 pairs
        assert x.shape[0] == 8
        torch.testing.assert_close(model.backbone.bn1.running_mean, x.mean(dim=(0, 2, 3)), rtol=1e-4, atol=1e-5)
        assert model.backbone.bn1.momentum == 0.1
        picked = [int(round(k * (len(ds) - 1) / 3)) for k in range(4)]
        first = default_collate([ds[i] for i in picked[:2]])["image0"]
        torch.testing.assert_close(
            grabbed[0][:2], model.backbone.conv1((first.expand(-1, 3, -1, -1) - model._mean) / model._std)
        )
