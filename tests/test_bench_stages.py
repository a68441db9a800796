"""The timing sections (``epidiff.timing``) and the per-stage benchmark (``python -m epidiff.bench``)."""

from __future__ import annotations

import time

import pytest

from epidiff.bench.stages import BASELINE, bench_rows, markdown, stage_table
from epidiff.config import from_dict
from epidiff.data.depth import DepthProvider
from epidiff.data.kitti import load_kitti_sequence
from epidiff.data.render import RenderConfig, render_kitti_layout
from epidiff.eval.parts import Parts, PartsConfig
from epidiff.timing import SECTIONS, recording, section, timed


def test_sections_time_only_while_recording():
    with section("matching"):  # outside recording: nothing kept anywhere
        pass
    with recording() as times:
        with section("matching"):
            time.sleep(0.01)
            with section("fine stage"):
                time.sleep(0.01)
        with section("matching"):
            pass
    assert set(times) == {"matching", "fine stage"}
    assert times["matching"].calls == 2 and times["fine stage"].calls == 1
    # a section inside another counts in both
    assert times["matching"].seconds >= times["fine stage"].seconds >= 0.009
    with recording() as later:
        pass
    assert later == {}


def test_timed_functions_keep_their_result_and_errors():
    @timed("estimator")
    def f(x):
        if x < 0:
            raise ValueError("negative")
        return 2 * x

    with recording() as times:
        assert f(3) == 6
        with pytest.raises(ValueError, match="negative"):
            f(-1)
    assert times["estimator"].calls == 2
    assert f(4) == 8  # outside recording too


@pytest.fixture(scope="module")
def small_sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    cfg = from_dict(RenderConfig, height=96, width=320, n_frames=4)
    render_kitti_layout(root, ["09"], cfg, progress=False)
    return load_kitti_sequence(root, "09", depth="auto")


def test_stage_split_adds_up_to_the_row_time(small_sequence, two_threads):
    seq = small_sequence
    rows = bench_rows(seq, Parts(PartsConfig()), lambda: DepthProvider(seq, "auto"), rows=(BASELINE, "SIFT + RANSAC"))
    assert list(rows) == [BASELINE, "SIFT + RANSAC"]
    for r in rows.values():
        st = r["stages_ms"]
        assert set(st) == {*SECTIONS, "other"}
        assert all(v >= 0 for v in st.values())
        # every pair's time is in one stage or "other": the split sums to the measured total
        assert sum(st.values()) == pytest.approx(r["ms_per_pair"], rel=1e-6)
        assert st["features"] > 0 and st["matching"] > 0 and st["estimator"] > 0 and st["stereo scale"] > 0
        assert st["refiner network"] == 0 and st["fine stage"] == 0  # SIFT rows: no refiner, no fine stage
        assert r["pairs"] == len(seq) - 1
        assert r["pairs_per_s"] == pytest.approx(1e3 / r["ms_per_pair"])
    assert rows[BASELINE]["ratio_to_baseline"] == 1.0
    lines = stage_table("tiny", rows)
    assert lines[2].startswith("| row | ms / pair | pairs / s | speed vs SIFT + MAGSAC++ | features | matching |")
    assert len(lines) == 4 + len(rows)
    res = {
        "machine": {"cpu": {"model": "test cpu", "flags": ["avx2"]}, "threads": 2, "torch": "x"},
        "checkpoints": "outputs/default",
        "pairs": 3,
        "datasets": {"tiny": {"rows": rows}},
        "profile": {"data": "tiny", "slowest_stage": "features", "top_functions": ["ncalls tottime"]},
    }
    md = markdown(res, "python -m epidiff.bench")
    assert "slowest stage `features`" in md and "**tiny** (ms per pair)" in md
