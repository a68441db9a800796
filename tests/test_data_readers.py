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
