"""The match cache of the matched-pair tasks (epidiff.train.tasks.matched_pairs): one matcher
run per configuration, shared across ``max_corr`` values and tasks, keyed by content."""

from __future__ import annotations

import hashlib
import re

import numpy as np
import pytest

import epidiff.matchers as matchers_mod
from epidiff.config import from_dict
from epidiff.data.render import RenderConfig, render_kitti_layout
from epidiff.errors import ConfigError, DatasetError
from epidiff.train.tasks.match_cache import MatchCacheWarning, load_entry, network_sha256
from epidiff.train.tasks.matched_pairs import MatchedPairsConfig, build_matched_pairs, depth_sequences


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("mc")  # a notebook-01 root: kitti/ inside
    render_kitti_layout(
        r / "kitti", seqs=("00",), cfg=from_dict(RenderConfig, height=120, width=320, n_frames=5), progress=False
    )
    return r


def _count_matcher_builds(monkeypatch) -> list[str]:
    calls: list[str] = []
    real = matchers_mod.make_matcher

    def counting(name, **kw):
        calls.append(name)
        return real(name, **kw)

    monkeypatch.setattr(matchers_mod, "make_matcher", counting)
    return calls


def _cfg(root, cache, **kw) -> MatchedPairsConfig:
    return from_dict(
        MatchedPairsConfig,
        dict(
            data="render",
            root=str(root),
            matcher="SIFT",
            max_baseline=2,
            max_pairs=None,
            min_corr=8,
            match_cache=str(cache),
            **kw,
        ),
    )


def test_second_build_reads_the_cache_and_gives_identical_records(root, tmp_path, monkeypatch):
    calls = _count_matcher_builds(monkeypatch)
    cache = tmp_path / "cache"
    a, desc_a = build_matched_pairs(_cfg(root, cache, max_corr=64), need_depth=False)
    assert calls == ["SIFT"] and len(list(cache.glob("*.npz"))) == 1 and desc_a["match_cache"] == str(cache)
    # other max_corr, and the depth-lifting path of the graph task: no new matcher run
    b, _ = build_matched_pairs(_cfg(root, cache, max_corr=32), need_depth=True)
    assert calls == ["SIFT"] and len(list(cache.glob("*.npz"))) == 1
    nocache = from_dict(MatchedPairsConfig, {**_cfg(root, cache, max_corr=64).__dict__, "match_cache": None})
    ref, _ = build_matched_pairs(nocache, need_depth=False)
    assert calls == ["SIFT", "SIFT"]
    assert [r.name for r in a] == [r.name for r in ref] == [r.name for r in b] and len(a) == 7
    for ra, rr, rb in zip(a, ref, b):
        np.testing.assert_array_equal(ra.x0, rr.x0)
        np.testing.assert_array_equal(ra.x1, rr.x1)
        np.testing.assert_array_equal(ra.scores, rr.scores)
        assert len(ra.x0) <= 64 and len(rb.x0) <= 32
        np.testing.assert_array_equal(rb.x0, rr.x0[:32])
        assert rb.P is not None and rb.valid.any()


def test_key_changes_with_matcher_parameters_and_sequence_content(root, tmp_path, monkeypatch):
    calls = _count_matcher_builds(monkeypatch)
    cache = tmp_path / "cache"
    build_matched_pairs(_cfg(root, cache), need_depth=False)
    build_matched_pairs(_cfg(root, cache, matcher_params={"ratio": 0.7}), need_depth=False)
    assert calls == ["SIFT", "SIFT"] and len(list(cache.glob("*.npz"))) == 2
    # a re-rendered sequence (other seed: other poses) at the same path is a new entry
    other = tmp_path / "other"
    render_kitti_layout(
        other / "kitti",
        seqs=("00",),
        cfg=from_dict(RenderConfig, height=120, width=320, n_frames=5, seed=9),
        progress=False,
    )
    seqs = depth_sequences(_cfg(other, cache))
    build_matched_pairs(_cfg(other, cache), need_depth=False, sequences=seqs)
    assert len(list(cache.glob("*.npz"))) == 3
    assert not list(cache.glob(".*.tmp"))  # atomic writes leave nothing half-written


def test_bad_cache_parameter_is_named_and_a_corrupt_entry_is_removed_and_recomputed(root, tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="match_cache"):
        _cfg(root, "")
    cache = tmp_path / "cache"
    first, _ = build_matched_pairs(_cfg(root, cache), need_depth=False)
    entry = next(cache.glob("*.npz"))
    entry.write_bytes(b"not an npz file")
    calls = _count_matcher_builds(monkeypatch)
    with pytest.warns(MatchCacheWarning, match=re.escape(str(entry))):
        again, _ = build_matched_pairs(_cfg(root, cache), need_depth=False)
    assert calls == ["SIFT"] and list(cache.glob("*.npz")) == [entry]
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.x0, b.x0)
    assert len(load_entry(entry)) == 7  # rewritten, readable
    with pytest.raises(DatasetError, match="unusable match-cache entry"):
        load_entry(entry, key="0" * 64)  # another key's entry


def test_checkpoint_is_keyed_by_its_network_not_its_wall_clock_history(tmp_path):
    # two trainings with the same weights write files that differ in their epoch timings: one key
    import torch

    net = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    state = {"model": net.state_dict(), "model_name": "toy", "model_config": {"width": 2}}
    paths = []
    for k, seconds in enumerate((1.25, 7.5)):
        paths.append(tmp_path / f"run{k}.pt")
        torch.save({**state, "history": [{"epoch": 1, "seconds": seconds}]}, paths[-1])
    assert paths[0].read_bytes() != paths[1].read_bytes()
    assert network_sha256(paths[0]) == network_sha256(paths[1])
    changed = {k: v.clone() for k, v in net.state_dict().items()}
    changed["0.bias"][0] += 1e-6
    torch.save({**state, "model": changed}, tmp_path / "changed.pt")
    assert network_sha256(tmp_path / "changed.pt") != network_sha256(paths[0])
    torch.save({**state, "model_config": {"width": 3}}, tmp_path / "other_config.pt")
    assert network_sha256(tmp_path / "other_config.pt") != network_sha256(paths[0])
    (tmp_path / "bytes.bin").write_bytes(b"not a torch file")
    assert network_sha256(tmp_path / "bytes.bin") == hashlib.sha256(b"not a torch file").hexdigest()
    with pytest.raises(DatasetError, match="missing.pt: matcher checkpoint not found"):
        network_sha256(tmp_path / "missing.pt", "matcher checkpoint")
