"""The ablation of the departures (`make ablation`): the table it reads, the parameters of each
variant, the rows it compares, the files it writes, and the run itself with a stand-in for the
notebooks (what each would be given and what it leaves behind)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from epidiff.ablation import (
    ALL_OF_THEM,
    EFFECT_PREFIX,
    Departure,
    ablation_table,
    affected_rows,
    read_ablation,
    read_departures,
    slug,
    variant_parameters,
    variants,
    with_measured_effects,
    write_ablation,
)
from epidiff.errors import ConfigError
from epidiff.eval.methods import TABLE_I_ROWS
from helpers import load_script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ablation_script():
    return load_script("ablation", "ablation_script")


def test_reads_every_row_of_the_departures_table():
    deps = read_departures(ROOT / "docs" / "DEVIATIONS.md")
    assert len(deps) >= 20 and len({d.parameter for d in deps}) == len(deps)
    by = {d.parameter: d for d in deps}
    assert by["03:task.model.prior"].paper_value == "zero" and by["03:task.model.prior"].default_value == "consensus"
    assert by["04:finetune_frames"].paper_value == "-250:" and "paper-mini" in by["04:finetune_frames"].note
    assert by["02:task.loss.supervised_weight"].paper_value == 0.0


def test_bad_table_is_named(tmp_path):
    p = tmp_path / "D.md"
    p.write_text("# x\n\n## The departures, one switch each\n\n| a | b |\n|---|---|\n")
    with pytest.raises(ConfigError, match="D.md: the departures table must have the columns"):
        read_departures(p)
    p.write_text("# x\n")
    with pytest.raises(ConfigError, match="no section"):
        read_departures(p)


def test_variant_retrains_from_the_switched_stage_and_reuses_the_earlier_ones(ablation_script):
    base = ablation_script.base_parameters("default")
    deps = {d.parameter: d for d in read_departures(ROOT / "docs" / "DEVIATIONS.md")}
    stages, params = variant_parameters(base, [deps["03:task.model.prior"]], "outputs/default", "outputs/ablation/x")
    assert stages == ["03", "04", "05"]
    assert params["03"]["task"]["model"]["prior"] == "zero"
    assert base["03"]["task"]["model"].get("prior") != "zero"  # the base is not modified
    assert params["03"]["out_dir"] == "outputs/ablation/x/03_train_ddpm"
    m03 = params["03"]["task"]["matcher_ckpt"]
    assert m03 == base["03"]["task"]["matcher_ckpt"] and m03.startswith("outputs/default/02_")  # the base's Stage 1
    assert params["04"]["task"]["refiner_ckpt"].startswith("outputs/ablation/x/03_train_ddpm/")
    assert params["05"]["ddpm_ckpt"].startswith("outputs/ablation/x/03_train_ddpm/")
    assert params["05"]["matcher_ckpt"] == base["05"]["matcher_ckpt"]
    assert params["05"]["graph_ckpt"].startswith("outputs/ablation/x/04_train_graph_svd/")
    assert all(not str(v).startswith("outputs/ablation") for k, v in params["05"].items() if "cache" in k)


def test_every_variant_builds_its_models_configuration(ablation_script):
    """A paper value that does not work beside the suite's value of another switch is switched
    together with it (DFM's softmax weights and its inlier loss), so no variant fails to build."""
    from epidiff.config import from_dict
    from epidiff.models.dfm import DFMConfig
    from epidiff.models.dsac import DSACConfig
    from epidiff.models.graph_svd import GraphSVDConfig

    base = ablation_script.base_parameters("default")
    deps = read_departures(ROOT / "docs" / "DEVIATIONS.md")
    by_name = dict(variants(deps))
    assert [d.name for d in by_name["DFM weights"]] == ["DFM weights", "DFM inlier loss"]
    assert list(by_name)[-1] == ALL_OF_THEM and len(by_name[ALL_OF_THEM]) == len(deps)
    for name, ds in by_name.items():
        _, params = variant_parameters(base, ds, "outputs/default", "outputs/ablation/x")
        p04 = params["04"]
        for cls, values in ((DFMConfig, p04["dfm_model"]), (DSACConfig, p04["dsac_model"]),
                            (GraphSVDConfig, p04["task"]["model"])):  # fmt: skip
            from_dict(cls, values)  # a ConfigError names the variant's broken field
    bad = [Departure("A", "04", ("a",), 0, 1, "(switched together with B)")]
    with pytest.raises(ConfigError, match="'A' is switched together with \\['B'\\]: no such departure"):
        variants(bad)


def test_affected_rows():
    deps = {d.parameter: d for d in read_departures(ROOT / "docs" / "DEVIATIONS.md")}
    assert affected_rows([deps["04:dsac_model.refine_guard"]]) == [r for r in TABLE_I_ROWS if r.endswith("DSAC")]
    assert affected_rows([deps["04:dfm_model.weights"]]) == ["Deep Fundamental Matrix"]
    assert affected_rows([deps["04:finetune_frames"]]) == []  # Table II only
    graph = [r for r in TABLE_I_ROWS if r.endswith("GraphDiffSVD")]
    assert affected_rows([deps["04:task.model.n_iters"]]) == graph
    # the training noise and outliers reach DSAC and DFM too (baseline_params)
    stage3 = [r for r in TABLE_I_ROWS if r.endswith(("GraphDiffSVD", "DSAC")) or r == "Deep Fundamental Matrix"]
    for key in ("04:task.sigma_px", "04:task.outlier_ratio"):
        assert affected_rows([deps[key]]) == stage3 and len(stage3) >= 3, key
    assert set(affected_rows([deps["03:task.model.prior"]])) == {r for r in TABLE_I_ROWS if "DDPM" in r}
    assert set(affected_rows([deps["02:task.model.tau"]])) == set(TABLE_I_ROWS)


def test_table_and_files(tmp_path):
    base = {"rendered": {"A": {"RRE_deg": 1.0, "RTE_m": 0.5, "ATE_m": 2.0, "Sampson_px2": 3.0, "failures": 0}}}
    var = {"rendered": {"A": {"RRE_deg": 2.0, "RTE_m": 0.25, "ATE_m": 1.0, "Sampson_px2": None, "failures": 3}}}
    recs = ablation_table(base, [("switch x", "04:a.b", ["A"], var)])
    assert (
        recs[0]["RRE_deg"] == 2.0
        and recs[0]["RRE_deg_base"] == 1.0
        and recs[0]["Sampson_px2"] != recs[0]["Sampson_px2"]
    )
    paths = write_ablation(recs, tmp_path / "abl", "caption")
    md = paths[".md"].read_text()
    assert "| switch x | `04:a.b` | rendered | A | 1 -> 2 | 0.5 -> 0.25 | 2 -> 1 | 3 -> - | 0 -> 3 |" in md
    rows = list(csv.DictReader(paths[".csv"].open()))
    assert rows[0]["variant"] == "switch x" and float(rows[0]["failures"]) == 3


def test_run_gives_each_notebook_its_variant_and_writes_the_table(ablation_script, tmp_path, monkeypatch):
    """scripts/ablation.py with the notebooks replaced by a stand-in that records its parameters
    and writes the metrics.json notebook 05 would."""
    calls = []

    def fake_run_steps(notebooks, profile, out, force=False, label="params", all_notebooks=None):
        for nb in notebooks:
            p = profile[nb]
            calls.append((nb.name[:2], p))
            if nb.name.startswith("05"):
                rows = [r.strip() for r in p["methods"].split(";")] if p["methods"] != "all" else list(TABLE_I_ROWS)
                metrics = {"table": [{"method": r, "RRE_deg": 0.5, "RTE_m": 0.1, "ATE_m": 1.0,
                                      "Sampson_px2": 9.0, "pairs": 9, "failures": 1} for r in rows]}  # fmt: skip
                d = tmp_path / "repo" / p["out_dir"]
                d.mkdir(parents=True, exist_ok=True)
                (d / "metrics.json").write_text(json.dumps(metrics))
        return 0

    base_dir = tmp_path / "repo" / "outputs" / "ci" / "05_eval_kitti"
    base_dir.mkdir(parents=True)
    base_rows = [{"method": r, "RRE_deg": 1.0, "RTE_m": 0.2, "ATE_m": 2.0, "Sampson_px2": 3.0, "pairs": 9,
                  "failures": 0} for r in TABLE_I_ROWS]  # fmt: skip
    (base_dir / "metrics.json").write_text(json.dumps({"table": base_rows}))
    monkeypatch.setattr(ablation_script, "ROOT", tmp_path / "repo")
    monkeypatch.setattr(ablation_script.reproduce, "run_steps", fake_run_steps)
    monkeypatch.setattr(ablation_script, "notebook", lambda nb: next((ROOT / "notebooks").glob(f"{nb}_*.ipynb")))
    rc = ablation_script.main(
        [
            "--profile",
            "ci",
            "--only",
            "DSAC guarded refinement;all of them",
            "--real-root",
            "/data/kitti",
            "--out",
            "figures/abl",
        ]  # fmt: skip
    )
    assert rc == 0
    # the base on real frames, then per variant: its training stages, then 05 twice
    assert [c[0] for c in calls] == ["05", "04", "05", "05", "02", "03", "04", "05", "05"]
    real_base = calls[0][1]
    assert real_base["kitti_root"] == "/data/kitti" and real_base["seq"] == "06" and real_base["n_frames"] == 51
    dsac_04 = calls[1][1]
    assert dsac_04["dsac_model"]["refine_guard"] is False
    assert dsac_04["out_dir"] == f"outputs/ablation/{slug('DSAC guarded refinement')}/04_train_graph_svd"
    assert calls[2][1]["methods"] == ";".join(r for r in TABLE_I_ROWS if r.endswith("DSAC"))
    allv = {nb: p for nb, p in calls[4:7]}
    assert allv["02"]["task"]["model"]["trunk"] == "resnet34" and allv["03"]["task"]["model"]["prior"] == "zero"
    md = (tmp_path / "repo" / "figures" / "abl.md").read_text()
    assert "make ablation PROFILE=ci" in md
    # a run of some departures says so, and how to repeat it
    assert "2 of the " in md and "--only 'DSAC guarded refinement;all of them'" in md
    assert md.count(f"| {ALL_OF_THEM} |") == 2 * len(TABLE_I_ROWS)  # rendered and real, every row
    assert "| DSAC guarded refinement | `04:dsac_model.refine_guard` | rendered |" in md
    assert (tmp_path / "repo" / "figures" / "abl.png").stat().st_size > 5_000


def test_unknown_departure_is_one_line_exit_2(ablation_script, capsys):
    assert ablation_script.main(["--profile", "ci", "--only", "no such thing", "--dry-run"]) == 2
    assert "--only: unknown departure(s) ['no such thing']" in capsys.readouterr().err


TABLE = """# Departures

## The departures, one switch each

| departure | the paper | parameter | paper value | default value | measured effect |
|---|---|---|---|---|---|
| A | x | `04:task.a` | `0` | `1` | not measured |
| B | y | `04:task.b` | `0` | `2` | notebook 03, by hand: 1 -> 2 |
| C | z | `04:task.c` | `0` | `3` | not measured |

## Next
"""


def _record(variant, ev, row, rre, rre_base, failures=0.0):
    rec = {"variant": variant, "parameter": "", "evaluation": ev, "row": row}
    for m, v in (("RRE_deg", rre), ("RTE_m", 0.1), ("ATE_m", 2 * rre), ("Sampson_px2", 1.0), ("failures", failures)):
        rec[m] = v
    for m, v in (("RRE_deg", rre_base), ("RTE_m", 0.1), ("ATE_m", 2 * rre_base), ("Sampson_px2", 1.0)):
        rec[f"{m}_base"] = v
    rec["failures_base"] = 0.0
    return rec


def test_the_measured_effects_are_written_from_the_ablation(tmp_path):
    recs = [
        _record("A", "rendered", "SIFT + DSAC", 0.2, 0.1, 2.0),
        _record("A", "real KITTI", "SIFT + DSAC", 0.3, 0.3),
        _record("B", "rendered", "DFM", 0.05, 0.5),
    ]
    out = with_measured_effects(TABLE, recs)
    cells = _effects(out)
    assert cells["A"] == (
        f"{EFFECT_PREFIX} rendered: SIFT + DSAC RRE 0.1 -> 0.2 deg, ATE 0.2 -> 0.4 m, failures 0 -> 2; "
        "real KITTI: SIFT + DSAC RRE 0.3 -> 0.3 deg, ATE 0.6 -> 0.6 m, failures 0 -> 0"
    )
    assert cells["B"].startswith(f"{EFFECT_PREFIX} rendered: DFM RRE 0.5 -> 0.05 deg")
    assert cells["B"].endswith(" Earlier: notebook 03, by hand: 1 -> 2"), "a hand-written measurement stays"
    assert cells["C"] == "not measured" and out.endswith("## Next\n")
    assert with_measured_effects(out, recs) == out, "twice is once"
    assert with_measured_effects(out, []) == TABLE, "an ablation that no longer runs a departure leaves the hand text"
    # the records read back from the CSV the ablation writes give the same cells
    write_ablation(recs, tmp_path / "abl", "caption")
    assert with_measured_effects(TABLE, read_ablation(tmp_path / "abl.csv")) == out


def _effects(text):
    """The measured-effect cell by departure of a DEVIATIONS text's table."""
    rows = [ln.strip().strip("|").split("|") for ln in text.splitlines() if ln.startswith("| ")]
    return {c[0].strip(): c[5].strip() for c in rows[1:]}
