"""The matched-pair data of the Stage 2/3 tasks: device-independent cache keys, the matcher and
the DDPM refiner on the configured device, every frame described once (batched, bounded
memory) with the matches of the per-pair path, per-item work done once, compact graph masks."""

from __future__ import annotations

import weakref

import numpy as np
import pytest
import torch

import epidiff.matchers as matchers_mod
from epidiff.config import from_dict
from epidiff.data.kitti import load_kitti_sequence
from epidiff.data.pairs import build_pair_index
from epidiff.data.render import RenderConfig, render_kitti_layout
from epidiff.errors import ConfigError
from epidiff.matchers.base import Correspondences
from epidiff.matchers.epi import SparseEpiMatcherRunner
from epidiff.models.ddpm import POSITIONS, DDPMConfig, offset_targets, pair_condition
from epidiff.models.graph_batch import sample_graph_masks
from epidiff.train.tasks import ddpm_task
from epidiff.train.tasks import matched_pairs as mp
from epidiff.train.tasks import pair_matching as pm
from epidiff.train.tasks.graph_task import GraphPairDataset, PackedMask, make_record, synthetic_pair

#: torch warns about TF32 of Intel GPUs when the oneDNN flags are toggled
NO_ONEDNN_WARNING = pytest.mark.filterwarnings("ignore:TF32 acceleration on top of oneDNN")
#: A tiny untrained Sparse Epi Matcher (tau low enough that random weights give matches).
TINY = dict(image_hw=[96, 128], feature_dim=32, fine_dim=16, patch_size=6, tau=0.05)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("mcd")
    render_kitti_layout(
        r / "kitti", seqs=("00",), cfg=from_dict(RenderConfig, height=96, width=256, n_frames=6), progress=False
    )
    return r


def _cfg(root, **kw) -> mp.MatchedPairsConfig:
    base = dict(data="render", root=str(root), matcher="SIFT", max_baseline=2, max_pairs=None, min_corr=8)
    return from_dict(mp.MatchedPairsConfig, {**base, **kw})


def _epi_cfg(root, **kw) -> mp.MatchedPairsConfig:
    return _cfg(root, **{"matcher": "Sparse Epi Matcher", "matcher_params": {"model": TINY, "seed": 1}, **kw})


# ------------------------------------------------------------------------- device and keys
def test_device_field_is_validated_and_not_in_the_cache_keys(root):
    assert mp.MatchedPairsConfig(data="synthetic").device == "cpu"
    for bad in ("gpu0", 3):
        with pytest.raises(ConfigError, match="device"):
            _cfg(root, device=bad)
    with pytest.raises(ConfigError, match="match_batch"):
        _cfg(root, match_batch=0)
    seqs = mp.depth_sequences(_cfg(root))
    index = build_pair_index([len(s) for s, _ in seqs], 2)
    keys = {
        mp.match_cache_key(c, seqs, index)
        for c in (
            _epi_cfg(root),
            _epi_cfg(root, device="cuda", match_batch=3),
            _cfg(root, matcher="Sparse Epi Matcher", matcher_params={"model": TINY, "seed": 1, "device": "cuda:1"}),
        )
    }
    assert len(keys) == 1
    assert mp.match_cache_key(_epi_cfg(root, matcher_params={"model": TINY, "seed": 2}), seqs, index) not in keys


def test_matcher_gets_the_device_when_its_config_has_one(root, monkeypatch):
    seen: list[tuple[str, dict]] = []

    class Stop(Exception):
        pass

    def capture(name, **kw):
        seen.append((name, kw))
        raise Stop

    monkeypatch.setattr(matchers_mod, "make_matcher", capture)
    for cfg in (
        _epi_cfg(root, device="cuda:1"),
        _cfg(root, device="cuda:1"),
        _cfg(root, matcher="Sparse Epi Matcher", matcher_params={"device": "cpu"}, device="cuda"),
    ):
        with pytest.raises(Stop):
            pm.build_matcher(cfg)
    assert seen[0][1]["device"] == "cuda:1"
    assert seen[2][1]["device"] == "cpu"  # an explicit matcher_params device is kept
    # SIFT declares no device (uses_device): the one given is not part of its configuration
    assert seen[1][1]["device"] == "cuda:1"
    monkeypatch.undo()
    assert not getattr(matchers_mod.MATCHERS["SIFT"], "uses_device", False)
    assert matchers_mod.make_matcher("SIFT", device="cuda:1").cfg == matchers_mod.SiftConfig()


def test_refiner_is_built_once_on_the_device(root, monkeypatch):
    import epidiff.refiners.ddpm_refiner as dr

    built: list[tuple[str, str]] = []

    class FakeRefiner:
        def __init__(self, ckpt, device="cpu"):
            built.append((ckpt, device))

        def refine(self, img0, img1, corr, K):
            return Correspondences(x0=corr.x0 + 1.0, x1=corr.x1 - 1.0, scores=corr.scores)

    monkeypatch.setattr(dr, "DDPMRefiner", FakeRefiner)
    cfg = _cfg(root, device="cuda:1", refiner_ckpt="unused.pt")
    seqs = mp.depth_sequences(cfg)
    x = np.ones((3, 2))
    raw = [(0, 0, 1, x, x, np.ones(3)), (0, 0, 2, x, x, np.ones(3)), (0, 1, 2, x, x, np.ones(3))]
    out = pm.refine_pairs(cfg, seqs, raw, "test")
    assert built == [("unused.pt", "cuda:1")]
    assert [o[:3] for o in out] == [r[:3] for r in raw]
    np.testing.assert_array_equal(out[0][3], x + 1.0)


# ------------------------------------------------------------------ batched frame features
def _frames(n=5):
    g = np.random.default_rng(0)
    import cv2

    base = cv2.GaussianBlur(g.integers(0, 255, (150, 400), dtype=np.uint8), (0, 0), 2)
    return [np.ascontiguousarray(np.roll(base, 4 * k, axis=1)) for k in range(n)]


@NO_ONEDNN_WARNING
def test_extract_batch_equals_per_image_in_eval_mode(one_thread):
    runner = matchers_mod.make_matcher("Sparse Epi Matcher", model=TINY, seed=1)
    assert not runner.model.training
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in runner.model.modules())
    imgs = _frames()
    batch = runner.extract_batch(imgs)
    assert runner.extract_batch([]) == []
    for im, fb in zip(imgs, batch):
        one = runner.extract(im)
        assert fb.shape == one.shape and np.array_equal(fb.scale_xy, one.scale_xy)
        for k in one.feats:  # float rounding of the batched convolutions only
            assert fb.feats[k].shape == one.feats[k].shape
            torch.testing.assert_close(fb.feats[k], one.feats[k], atol=1e-4, rtol=1e-4)
    # with a batch-size-independent convolution (one thread, no oneDNN) the batch gives the
    # per-image features exactly
    with torch.backends.mkldnn.flags(enabled=False):
        batch = runner.extract_batch(imgs)
        for im, fb in zip(imgs, batch):
            assert all(torch.equal(fb.feats[k], v) for k, v in runner.extract(im).feats.items())
    # every frame owns its tensors (freeing one frees its memory)
    assert batch[0].feats["fine"].untyped_storage().data_ptr() != batch[1].feats["fine"].untyped_storage().data_ptr()
    runner.model.train()
    with pytest.raises(RuntimeError, match="eval mode"):
        runner.extract_batch(imgs)


def _per_pair(monkeypatch):
    """Force the per-pair path (``matcher.match`` on the two images of every pair)."""
    monkeypatch.setattr(pm, "frame_describer", lambda matcher: None)


def _instrument(monkeypatch) -> dict:
    """Count extract_batch calls / frames and the features alive at every match_features call."""
    stats = {"calls": 0, "frames": 0, "live_max": 0}
    refs: list[weakref.ref] = []
    real_x, real_m = SparseEpiMatcherRunner.extract_batch, SparseEpiMatcherRunner.match_features

    def extract_batch(self, images):
        out = real_x(self, images)
        stats["calls"] += 1
        stats["frames"] += len(out)
        refs.extend(weakref.ref(f) for f in out)
        return out

    def match_features(self, f0, f1):
        stats["live_max"] = max(stats["live_max"], sum(r() is not None for r in refs))
        return real_m(self, f0, f1)

    monkeypatch.setattr(SparseEpiMatcherRunner, "extract_batch", extract_batch)
    monkeypatch.setattr(SparseEpiMatcherRunner, "match_features", match_features)
    return stats


def _assert_same_kept(a, b, atol=0.0):
    assert [k[:3] for k in a] == [k[:3] for k in b]
    for ka, kb in zip(a, b):
        for u, v in zip(ka[3:], kb[3:]):
            np.testing.assert_allclose(u, v, rtol=0, atol=atol)


@NO_ONEDNN_WARNING
def test_batched_matching_describes_each_frame_once_and_equals_the_per_pair_path(root, monkeypatch, one_thread):
    cfg = _epi_cfg(root, match_batch=3)
    seqs = mp.depth_sequences(cfg)
    index = build_pair_index([len(s) for s, _ in seqs], cfg.max_baseline)  # 6 frames, 9 pairs
    with torch.backends.mkldnn.flags(enabled=False):  # batch-independent convolutions: exact equality
        stats = _instrument(monkeypatch)
        batched = pm.match_pairs(cfg, seqs, index, "batched")
        assert stats["calls"] == 2 and stats["frames"] == 6  # every frame once, 3 per forward pass
        assert stats["live_max"] <= cfg.match_batch + cfg.max_baseline + 1
        subset = index[[0, 4, 8]]  # a sparse subset (as max_pairs gives): only its frames
        stats.update(calls=0, frames=0)
        sub = pm.match_pairs(cfg, seqs, subset, "subset")
        assert stats["frames"] == len({(s, k) for s, i, j in subset.tolist() for k in (i, j)})
        monkeypatch.undo()
        _per_pair(monkeypatch)
        ref = pm.match_pairs(cfg, seqs, index, "per pair")
    assert sum(len(k[3]) for k in ref) > 0
    _assert_same_kept(batched, ref)
    _assert_same_kept(sub, [ref[0], ref[4], ref[8]])


def test_batched_matching_on_real_kitti_matches_the_per_pair_path(kitti_root, monkeypatch, one_thread):
    """Default convolutions: the batched features differ from the per-image ones by float
    rounding only; where that does not flip a discrete choice of the untrained matcher (a
    near-tied mutual match), the matches agree to 1e-4 network pixels."""
    cfg = from_dict(
        mp.MatchedPairsConfig,
        dict(
            data="kitti",
            root=str(kitti_root),
            matcher="Sparse Epi Matcher",
            matcher_params={"model": TINY, "seed": 1},
            max_baseline=2,
            max_pairs=None,
            min_corr=8,
            match_batch=4,
        ),
    )
    seqs = [(load_kitti_sequence(kitti_root, "06", n_frames=8), None)]
    index = build_pair_index([8], 2)
    batched = pm.match_pairs(cfg, seqs, index, "batched")
    _per_pair(monkeypatch)
    ref = pm.match_pairs(cfg, seqs, index, "per pair")
    assert [k[:3] for k in batched] == [k[:3] for k in ref]
    scale = np.array([128 / seqs[0][0].image_size[1], 96 / seqs[0][0].image_size[0]])  # original -> network px
    same = 0
    for a, b in zip(batched, ref):
        if len(a[3]) != len(b[3]) or not np.array_equal(a[3], b[3]):
            continue  # another set or order of matches: a near tie flipped
        same += 1
        np.testing.assert_allclose(a[4] * scale, b[4] * scale, rtol=0, atol=1e-4)
        np.testing.assert_allclose(a[5], b[5], rtol=0, atol=1e-5)
    assert same >= 0.75 * len(ref), f"only {same} of {len(ref)} pairs agree"


def test_split_matcher_path_is_unchanged(root, monkeypatch):
    """SIFT (detect / match_features): each frame detected once, the same matches as per pair."""
    cfg = _cfg(root)
    seqs = mp.depth_sequences(cfg)
    index = build_pair_index([len(s) for s, _ in seqs], cfg.max_baseline)
    got = pm.match_pairs(cfg, seqs, index, "split")
    _per_pair(monkeypatch)
    _assert_same_kept(got, pm.match_pairs(cfg, seqs, index, "per pair"))


# ------------------------------------------------------------------------ DDPM items once
def _reference_item(ds: ddpm_task.DDPMPairDataset, idx: int) -> dict[str, np.ndarray]:
    """An item computed the direct way: the consensus refitted on this access's noisy keypoints."""
    r, c = ds.records[idx], ds.mcfg
    rng = mp.item_rng(ds.train, ds.seed, idx)
    x0 = r.x0 + ds.sigma * rng.standard_normal(r.x0.shape)
    x1 = r.x1 + ds.sigma * rng.standard_normal(r.x1.shape)
    cond = pair_condition(x0, x1, r.K0, r.K1, c)
    if c.desc_dim:
        cond[:, -c.desc_dim :] = r.desc
    if ds.pos_shift > 0:
        cond[:, POSITIONS] += np.tile(rng.uniform(-ds.pos_shift, ds.pos_shift, 2), 2).astype(np.float32)
    k0 = np.clip(offset_targets(x0, x1, r.F, c.target) / c.patch_size, -c.clip_sample, c.clip_sample)
    return {"cond": cond, "k0": k0.astype(np.float32), "x0": x0, "x1": x1, "F": r.F}


@pytest.mark.parametrize("sigma,train", [(1.0, True), (0.0, True), (1.0, False)])
def test_ddpm_items_are_unchanged_and_the_fixed_consensus_is_fitted_once(sigma, train, monkeypatch):
    import epidiff.models.ddpm.conditioning as ddpm_mod

    m = DDPMConfig(d_model=32, n_layers=1, n_heads=4)
    recs = ddpm_task.synthetic_records(4, 64, 0, m.desc_dim)
    for r in recs:  # non-zero descriptors, so that their columns are checked too
        r.desc = np.random.default_rng(1).standard_normal(r.desc.shape).astype(np.float32)
    fits = {"n": 0}
    real = ddpm_mod.consensus_features

    def counting(*a, **k):
        fits["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(ddpm_mod, "consensus_features", counting)
    monkeypatch.setattr(ddpm_task, "consensus_features", counting)
    ds = ddpm_task.DDPMPairDataset(recs, m, sigma, train, 3, pos_shift=5.0)
    fixed = not (train and sigma > 0)
    assert fits["n"] == (len(recs) if fixed else 0)
    for idx in range(len(ds)):
        with torch.random.fork_rng():
            torch.manual_seed(idx)
            ref = _reference_item(ds, idx)
        n = fits["n"]
        with torch.random.fork_rng():
            torch.manual_seed(idx)
            got = ds[idx]
        assert fits["n"] == n + (0 if fixed else 1)
        for k, v in ref.items():
            np.testing.assert_array_equal(got[k].numpy(), v, err_msg=k)


def test_ddpm_task_on_real_kitti_never_computes_depth(kitti_root, monkeypatch):
    import epidiff.data.depth as depth_mod
    from epidiff.train.tasks.baselines_task import DSACTask

    def no_sgbm(*a, **k):
        raise AssertionError("SGBM depth computed for a task that needs no depth")

    monkeypatch.setattr(depth_mod, "sgbm_disparity", no_sgbm)
    params = dict(
        data="kitti", root=str(kitti_root), frames="0:4", max_baseline=1, max_pairs=None, min_corr=8, max_corr=64
    )
    tr, va = ddpm_task.DDPMTask({**params, "model": {"d_model": 32, "n_layers": 1}}).split()
    assert len(tr) + len(va) == 3
    tr, va = DSACTask(params).split()
    assert len(tr) + len(va) == 3


def test_graph_task_caches_sgbm_depth_of_real_kitti(kitti_root, tmp_path, monkeypatch):
    import epidiff.data.depth as depth_mod
    from epidiff.train.tasks.graph_task import GraphTask

    calls = {"n": 0}
    real = depth_mod.sgbm_disparity

    def counting(*a, **k):
        calls["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(depth_mod, "sgbm_disparity", counting)
    params = dict(
        data="kitti",
        root=str(kitti_root),
        frames="0:3",
        max_baseline=2,
        max_pairs=None,
        min_corr=8,
        max_corr=64,
        depth_cache=str(tmp_path / "depth"),
        model={"d_model": 32, "n_layers": 1},
    )
    first = GraphTask(params).split()
    assert calls["n"] == 2  # anchors 0 (pairs 0-1, 0-2) and 1: each frame's depth once
    assert len(list((tmp_path / "depth").rglob("*.npy"))) == 2
    again = GraphTask(params).split()
    assert calls["n"] == 2  # read back from the cache
    for a, b in zip(first[0] + first[1], again[0] + again[1]):
        np.testing.assert_array_equal(a.P, b.P)


# ------------------------------------------------------------------------- packed graphs
def test_packed_graph_masks_densify_to_the_dense_masks():
    rng = np.random.default_rng(0)
    n = 256
    p = synthetic_pair(rng, n)
    valid = rng.random(n) >= 0.1
    P = np.where(valid[:, None], p["P"], np.nan)
    rec = make_record(p["x0"], p["x1"], np.ones(n), P, valid, p["K"], p["R"], p["t"], (480, 640), "t", 8, 8)
    m3, m2, _ = sample_graph_masks(p["x0"], np.where(valid[:, None], p["P"], 0.0), valid, 8, 8)
    np.testing.assert_array_equal(rec.mask3d, m3)
    np.testing.assert_array_equal(rec.mask2d, m2)
    assert rec.packed3d.nbytes + rec.packed2d.nbytes == 2 * (n * (n - 1) // 2 // 8) < 2 * n * n // 16 + 16
    item = GraphPairDataset([rec], 0.5, 0.1, False, 0)[0]
    assert torch.equal(item["mask3d"], torch.from_numpy(m3)) and torch.equal(item["mask2d"], torch.from_numpy(m2))
    for k in (0, 1, 2, 9):  # tiny sets, odd bit counts
        e = np.eye(k, dtype=bool)
        if k > 2:
            e[0, k - 1] = e[k - 1, 0] = True
        np.testing.assert_array_equal(PackedMask.pack(e).dense(), e)
    bad = np.eye(4, dtype=bool)
    bad[0, 1] = True
    with pytest.raises(ConfigError, match="symmetric"):
        PackedMask.pack(bad)
