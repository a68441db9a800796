"""The layout -> reader table and open_root: a reader module under tests/ (png_pairs_reader.py, one
registration line) opens the real KITTI excerpt copied into its layout exactly as the KITTI reader
does, and runs through notebook 05 to the same Table I."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import papermill as pm
import pytest
from png_pairs_reader import LAYOUT, open_png_pairs, write_png_pairs

from epidiff.data.readers import READERS, import_readers, register_reader
from epidiff.data.roots import RootSpec, depth_provider, open_root, root_spec
from epidiff.errors import ConfigError, DatasetError

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
N_FRAMES = 5


@pytest.fixture
def png_root(kitti_root, tmp_path) -> Path:
    """The first frames of the real KITTI sequence 06, copied into the png_pairs layout as "06"."""
    seq = open_root(root_spec("kitti", str(kitti_root), "06", depth="none", n_frames=N_FRAMES)).sequences[0]
    return write_png_pairs(seq, tmp_path / "png_pairs", "06")


def test_a_registered_layout_is_a_layout_everywhere():
    assert READERS[LAYOUT].open is open_png_pairs
    assert RootSpec(LAYOUT, "anywhere", seqs=["06"]).seqs == ("06",)
    import_readers("png_pairs_reader")  # named again: the one registration is kept
    assert READERS[LAYOUT].open is open_png_pairs
    with pytest.raises(ConfigError, match="already registered"):
        register_reader(LAYOUT)(lambda spec: [])
    with pytest.raises(ConfigError, match=r"^RootSpec.layout: expected one of .*'png_pairs'.*got 'euroc'"):
        RootSpec("euroc", "anywhere")
    with pytest.raises(ConfigError, match="^readers: cannot import reader module 'no_such_reader_module'"):
        import_readers("png_pairs_reader; no_such_reader_module")


def test_open_root_reads_the_same_frames_and_depth_in_both_layouts(kitti_root, png_root, tmp_path):
    common = dict(depth="sgbm", depth_cache=str(tmp_path / "cache"), sgbm={"num_disparities": 64})
    (kitti,), (kitti_depth,) = open_root(root_spec("kitti", str(kitti_root), "06", n_frames=N_FRAMES, **common))
    (png,), (png_depth,) = open_root(root_spec(LAYOUT, str(png_root), "06", **common))
    assert png.layout == LAYOUT and len(png) == len(kitti) == N_FRAMES
    np.testing.assert_array_equal(png.K, kitti.K)
    assert png.baseline_m == kitti.baseline_m and png.image_size == kitti.image_size
    np.testing.assert_array_equal(png.T_w_c, kitti.T_w_c)
    for k in (0, N_FRAMES - 1):
        np.testing.assert_array_equal(png.load_left(k), kitti.load_left(k))
        np.testing.assert_array_equal(png.load_right(k), kitti.load_right(k))
    np.testing.assert_array_equal(png_depth(1), kitti_depth(1))
    assert np.isfinite(png_depth(1)).mean() > 0.5
    # the frame range and the depth follow the spec whatever the layout
    (part,), (part_depth,) = open_root(root_spec(LAYOUT, str(png_root), "06", frames="1:3", **common))
    assert len(part) == 2 and part.left_paths == png.left_paths[1:3]
    np.testing.assert_array_equal(part_depth(0), png_depth(1))
    assert depth_provider(png, {"layout": LAYOUT, "root": str(png_root), "depth": "auto"}) is None
    with pytest.raises(DatasetError, match=r"has no depth files"):
        open_root(root_spec(LAYOUT, str(png_root), "06", depth="dataset"))


def _untimed(row: dict) -> dict:
    return {k: v for k, v in row.items() if k != "seconds"}


def _table_i(tmp_path: Path, name: str, **params) -> dict:
    """Notebook 05 with SIFT + RANSAC at the stereo scale on the first frames; its metrics.json."""
    out = tmp_path / name
    pm.execute_notebook(
        str(ROOT / "notebooks" / "05_eval_kitti.ipynb"),
        str(tmp_path / f"{name}.ipynb"),
        cwd=str(ROOT),
        parameters=dict(
            out_dir=str(out),
            seq=6,
            n_frames=N_FRAMES,
            scale="stereo",
            methods="SIFT + RANSAC",
            table_out=str(out / "table1"),
            depth_cache=str(tmp_path / "cache"),
            sgbm_num_disparities=64,
            repeats=1,
            **params,
        ),
        progress_bar=False,
        kernel_name="python3",
    )
    return json.loads((out / "metrics.json").read_text())


def test_notebook_05_evaluates_a_layout_registered_outside_the_package(kitti_root, png_root, tmp_path, monkeypatch):
    # the kernel imports the reader module named by `readers` from this folder
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(TESTS), os.environ.get("PYTHONPATH")])))
    kitti = _table_i(tmp_path, "kitti", kitti_root=str(kitti_root))
    png = _table_i(tmp_path, "png", kitti_root=str(png_root), layout=LAYOUT, readers="png_pairs_reader")
    assert png["dataset"]["root"] == str(png_root) and png["dataset"]["frames"] == N_FRAMES
    (row,) = png["table"]
    assert row["method"] == "SIFT + RANSAC" and row["pairs"] == N_FRAMES - 1 and row["failures"] == 0
    # the same frames, depth and numbers in both layouts (the run time aside)
    assert [_untimed(r) for r in png["table"]] == [_untimed(r) for r in kitti["table"]]
    assert [p["RRE_deg"] for p in png["per_pair"]] == [p["RRE_deg"] for p in kitti["per_pair"]]


def test_built_in_layouts_open_what_their_loaders_read(kitti_root, tartanair_root):
    from epidiff.data.kitti import load_kitti_sequence
    from epidiff.data.prep import check_spec, training_spec
    from epidiff.data.tartanair import load_tartanair_trajectory

    (seq,), (depth,) = open_root(root_spec("kitti", str(kitti_root), "6", depth="none", n_frames=9, frames="2:7"))
    ref = load_kitti_sequence(kitti_root, "06").subset(2, 5)
    assert depth is None and seq.name == ref.name and seq.left_paths == ref.left_paths
    np.testing.assert_array_equal(seq.T_w_c, ref.T_w_c)
    np.testing.assert_array_equal(seq.times, ref.times)
    # notebook 01's TartanAir check: the dataset's depth_left/ (the excerpt has no right images)
    (ta,), (ta_depth,) = open_root(check_spec("tartanair", tartanair_root))
    ref = load_tartanair_trajectory(tartanair_root)
    assert ta.left_paths == ref.left_paths and ta_depth.source == "dataset"
    np.testing.assert_array_equal(ta_depth(0), ref.load_depth(0))
    assert training_spec("kitti", kitti_root).seqs is None  # those of 00-08 present
    n_all = len(load_kitti_sequence(kitti_root, "06"))
    with pytest.raises(ConfigError, match=rf"^RootSpec.n_frames: expected at most the {n_all} frames"):
        open_root(root_spec("kitti", str(kitti_root), "06", n_frames=n_all + 1))
    with pytest.raises(ConfigError, match="^RootSpec.depth: layout 'render' uses its exact depth"):
        RootSpec("render", str(kitti_root), depth="sgbm")
    with pytest.raises(ConfigError, match="^RootSpec.seqs: TartanAir roots name one trajectory"):
        RootSpec("tartanair", str(tartanair_root), seqs=["00"])
