"""The table of departures in docs/DEVIATIONS.md: one switch per departure, the paper's value in
`params/paper` and `params/paper-mini`, the suite's in `params/default`, every parameter path a
key of the notebook's parameters and a field of the configuration the notebook builds from it."""

from __future__ import annotations

import ast
import dataclasses
import math
from functools import cache
from pathlib import Path

import nbformat
import pytest
import yaml

from epidiff.config import from_dict
from epidiff.params import resolve
from epidiff.models.ddpm import DDPMConfig
from epidiff.models.dfm import DFMConfig
from epidiff.models.dsac import DSACConfig
from epidiff.models.graph_svd import GraphSVDConfig
from epidiff.models.matcher import SparseEpiMatcherConfig
from epidiff.models.matcher_loss import SparseEpiMatcherLossConfig
from epidiff.train.tasks.ddpm_task import DDPMTaskConfig
from epidiff.train.tasks.graph_task import GraphTaskConfig
from epidiff.train.tasks.matcher_task import MatcherTaskConfig

ROOT = Path(__file__).resolve().parents[1]
DEVIATIONS = ROOT / "docs" / "DEVIATIONS.md"
HEADING = "## The departures, one switch each"
COLUMNS = ["departure", "the paper", "parameter", "paper value", "default value", "measured effect"]
PAPER_PROFILES = ("paper", "paper-mini")

#: The configuration each notebook builds from a mapping of its parameters (notebook, key path).
CONFIGS = {
    ("02", "task"): MatcherTaskConfig,
    ("02", "task.model"): SparseEpiMatcherConfig,
    ("02", "task.loss"): SparseEpiMatcherLossConfig,
    ("03", "task"): DDPMTaskConfig,
    ("03", "task.model"): DDPMConfig,
    ("04", "task"): GraphTaskConfig,
    ("04", "task.model"): GraphSVDConfig,
    ("04", "dfm_model"): DFMConfig,
    ("04", "dsac_model"): DSACConfig,
}

#: Rows no profile can set yet, by parameter: what it takes, and the checks that fail until then
#: ("path", "paper", "default"). Strict: when the change lands they pass, the test says so, and
#: the entry goes.
PENDING: dict[str, tuple[str, set[str]]] = {}
#: Rows whose `paper-mini` value is a size of its excerpt, not the paper's value (docs/DEVIATIONS.md,
#: "Profiles"), and why: `paper-mini` sets them, `params/paper` gives the paper's value.
MINI_SIZES = {"04:finetune_frames": "the TartanAir excerpt has 10 frames: the fine-tune takes frames 0-4, Table II 5-9"}


def _cell_values(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


@cache
def table() -> tuple[dict[str, str], ...]:
    """The rows of the table under :data:`HEADING`, by column name."""
    text = DEVIATIONS.read_text()
    assert f"\n{HEADING}\n" in text, f"{DEVIATIONS.name}: no section {HEADING!r}"
    lines = text.split(f"\n{HEADING}\n", 1)[1].splitlines()
    start = next(k for k, ln in enumerate(lines) if ln.startswith("|"))
    block = []
    for ln in lines[start:]:
        if not ln.startswith("|"):
            break
        block.append(ln)
    assert _cell_values(block[0]) == COLUMNS, _cell_values(block[0])
    assert set(block[1].replace("|", "").strip()) <= set("-: "), "second line: the header separator"
    rows = []
    for ln in block[2:]:
        cells = _cell_values(ln)
        assert len(cells) == len(COLUMNS), f"{DEVIATIONS.name}: {len(cells)} cells in {ln!r}"
        rows.append(dict(zip(COLUMNS, cells)))
    return tuple(rows)


def _code(cell: str) -> str:
    """The first `...` span of a cell (the value; the rest is a note)."""
    assert cell.count("`") >= 2, f"expected a `value`, got {cell!r}"
    return cell.split("`")[1]


def _value(cell: str):
    return yaml.safe_load(_code(cell))


def _param(row: dict[str, str]) -> tuple[str, list[str]]:
    nb, _, path = _code(row["parameter"]).partition(":")
    assert len(nb) == 2 and nb.isdigit() and path, f"parameter {row['parameter']!r}: expected `NN:key.path`"
    return nb, path.split(".")


@cache
def notebook_parameters(nb: str) -> dict:
    """The parameters cell of notebook ``nb`` as ``name -> value`` (its defaults)."""
    (path,) = (ROOT / "notebooks").glob(f"{nb}_*.ipynb")
    cell = next(c for c in nbformat.read(path, as_version=4).cells if "parameters" in c.metadata.get("tags", []))
    return {n.targets[0].id: ast.literal_eval(n.value) for n in ast.parse(cell.source).body}


@cache
def profile(name: str, nb: str) -> dict:
    """The parameters profile ``name`` gives notebook ``nb``: its files merged over the cell."""
    return resolve(name, nb, defaults=True)


_MISSING = object()


def field_default(nb: str, parent: list[str], key: str):
    """The default of field ``key`` of the configuration built from mapping ``parent``."""
    cls = CONFIGS.get((nb, ".".join(parent)))
    assert cls is not None, f"{nb}:{'.'.join(parent)}: no configuration known for this mapping (CONFIGS)"
    fields = {f.name: f for f in dataclasses.fields(cls)}
    assert key in fields, f"{nb}:{'.'.join([*parent, key])}: {cls.__name__} has no field {key!r}"
    f = fields[key]
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def value_at(name: str, nb: str, path: list[str]):
    """What profile ``name`` gives parameter ``path`` of notebook ``nb``: the profile chain merged
    over the notebook's parameters cell, and for a key of a mapping that neither gives, the
    default of the configuration field it sets."""
    assert path[0] in notebook_parameters(nb), f"{nb}:{'.'.join(path)}: notebook {nb} has no parameter {path[0]!r}"
    node = profile(name, nb)[path[0]]
    for k, key in enumerate(path[1:], 1):
        assert isinstance(node, dict), f"{name}/{nb}.yaml: {'.'.join(path[:k])} is not a mapping"
        if key not in node:
            return field_default(nb, path[:k], key)
        node = node[key]
    return node


def _same(a, b) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(a, b)
    return a == b


def _rows(check: str):
    """The table's rows as test parameters, those :data:`PENDING` for ``check`` strict xfails."""
    out = []
    for r in table():
        reason, checks = PENDING.get(_code(r["parameter"]), ("", set()))
        marks = [pytest.mark.xfail(strict=True, reason=reason)] if check in checks else []
        out.append(pytest.param(r, id=_code(r["parameter"]), marks=marks))
    return out


def test_table_has_one_switch_per_departure_and_every_column_filled():
    rows = table()
    params = [_code(r["parameter"]) for r in rows]
    assert len(params) == len(set(params)), "a parameter switches two departures"
    assert len({r["departure"] for r in rows}) == len(rows), "a departure listed twice"
    for r in rows:
        assert all(r[c] for c in COLUMNS), r
        assert not _same(_value(r["paper value"]), _value(r["default value"])), f"{r['departure']}: no departure"
    # the departures that had no switch have one
    assert {
        "04:dsac_model.refine_guard",
        "04:dfm_model.select_iteration",
        "03:task.model.consensus_polish_evals",
    } <= set(params)
    assert set(PENDING) | set(MINI_SIZES) <= set(params), "an entry for a row the table does not have"


@pytest.mark.parametrize("row", _rows("path"))
def test_parameter_path_is_a_field_of_the_config_the_notebook_builds(row):
    nb, path = _param(row)
    assert path[0] in notebook_parameters(nb), f"notebook {nb} has no parameter {path[0]!r}"
    if len(path) == 1:  # a scalar parameter of the notebook
        assert not isinstance(notebook_parameters(nb)[path[0]], dict)
        return
    field_default(nb, path[:-1], path[-1])  # asserts the field exists


@pytest.mark.parametrize("row", _rows("paper"))
def test_paper_profiles_set_the_paper_value(row):
    nb, path = _param(row)
    want = _value(row["paper value"])
    for name in PAPER_PROFILES:
        got = value_at(name, nb, path)
        if name == "paper-mini" and _code(row["parameter"]) in MINI_SIZES:
            continue  # a size of the excerpt (MINI_SIZES)
        assert _same(got, want), f"params/{name}/{nb}.yaml: {'.'.join(path)} = {got!r}, the paper's is {want!r}"


@pytest.mark.parametrize("row", _rows("default"))
def test_default_profile_keeps_the_default_value(row):
    nb, path = _param(row)
    want = _value(row["default value"])
    got = value_at("default", nb, path)
    assert _same(got, want), f"params/default/{nb}.yaml: {'.'.join(path)} = {got!r}, the table says {want!r}"


@pytest.mark.parametrize("name", ["default", *PAPER_PROFILES])
def test_profiles_build_every_model_configuration_the_table_names(name):
    """The profiles' model mappings are valid configurations (the paper's values combine)."""
    for (nb, mapping), cls in CONFIGS.items():
        if cls in (MatcherTaskConfig, DDPMTaskConfig, GraphTaskConfig):
            continue  # task configurations need their data; their model mappings are built here
        path = mapping.split(".")
        node = profile(name, nb).get(path[0], _MISSING)
        for key in path[1:]:
            node = node.get(key, {}) if isinstance(node, dict) else _MISSING
        if node is _MISSING:
            continue  # a mapping the notebook does not take (yet)
        from_dict(cls, dict(node))


def _make_task_calls(nb: str) -> dict[str, ast.Call]:
    """The ``make_task("<task>", ...)`` calls of notebook ``nb``'s code cells, by task name."""
    (path,) = (ROOT / "notebooks").glob(f"{nb}_*.ipynb")
    calls = {}
    for cell in nbformat.read(path, as_version=4).cells:
        if cell.cell_type != "code" or "parameters" in cell.metadata.get("tags", []):
            continue
        for node in ast.walk(ast.parse(cell.source)):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "make_task" and node.args:
                first = node.args[0]
                if isinstance(first, ast.Constant) and isinstance(first.value, str):
                    calls.setdefault(first.value, node)
    return calls


@pytest.mark.parametrize("task, param", [("dsac", "dsac_model"), ("dfm", "dfm_model")])
def test_notebook_04_passes_each_model_mapping_as_its_task_model(task, param):
    """``make_task(task, baseline_params(graph_params, <param>))``: a profile's mapping reaches
    the model (``baseline_params`` makes it the task's ``model``)."""
    from epidiff.train.tasks.baselines_task import baseline_params

    call = _make_task_calls("04").get(task)
    assert call is not None and len(call.args) == 2, f"notebook 04 builds no {task!r} task from a parameter mapping"
    arg = call.args[1]
    assert isinstance(arg, ast.Call) and getattr(arg.func, "id", None) == "baseline_params", (
        f"notebook 04: make_task({task!r}, ...) does not take baseline_params(...)"
    )
    assert len(arg.args) == 2 and getattr(arg.args[1], "id", None) == param, (
        f"notebook 04: the {task!r} task's model is not built from {param}"
    )
    assert baseline_params({"outlier_ratio": 0.0}, {"a": 1})["model"] == {"a": 1}


@pytest.mark.parametrize("name", ["default", *PAPER_PROFILES])
def test_dsac_task_trains_the_refinement_each_profile_sets(name):
    """The dsac task built as notebook 04 builds it takes the profile's ``dsac_model``."""
    from epidiff.train import make_task

    mapping = profile(name, "04").get("dsac_model", notebook_parameters("04")["dsac_model"])
    model = make_task("dsac", {"data": "synthetic", "model": dict(mapping)}).build_model()
    assert model.cfg.refine_guard is (name not in PAPER_PROFILES), (name, model.cfg)


def _task_model_fields(node: ast.AST) -> set[str]:
    """The keys ``k`` of every ``task["model"][k]`` read inside ``node``."""
    out = set()
    for n in ast.walk(node):
        if isinstance(n, ast.Subscript) and isinstance(n.slice, ast.Constant) and isinstance(n.value, ast.Subscript):
            inner = n.value
            if (
                isinstance(inner.value, ast.Name)
                and inner.value.id == "task"
                and getattr(inner.slice, "value", None) == "model"
            ):
                out.add(n.slice.value)
    return out


def test_notebook_03_consensus_reference_row_is_the_task_consensus():
    """Every ``ConsensusRefiner`` of notebook 03 (the held-out Consensus rows) takes the consensus
    model and polish of ``task.model``, the DDPM's prior (so ``consensus_polish_evals: 0`` of the
    paper profiles reaches the reference row too)."""
    (path,) = (ROOT / "notebooks").glob("03_*.ipynb")
    trees = [
        ast.parse(c.source)
        for c in nbformat.read(path, as_version=4).cells
        if c.cell_type == "code" and "parameters" not in c.metadata.get("tags", [])
    ]
    reads = {  # name -> the task.model fields its assignment reads
        n.targets[0].id: _task_model_fields(n.value)
        for t in trees
        for n in ast.walk(t)
        if isinstance(n, ast.Assign) and len(n.targets) == 1 and isinstance(n.targets[0], ast.Name)
    }
    calls = [
        n
        for t in trees
        for n in ast.walk(t)
        if isinstance(n, ast.Call) and getattr(n.func, "id", None) == "ConsensusRefiner"
    ]
    assert calls, "notebook 03 builds no ConsensusRefiner"
    for call in calls:
        kw = {k.arg: k.value for k in call.keywords}
        for arg, field in (("model", "consensus_model"), ("polish_evals", "consensus_polish_evals")):
            assert arg in kw, f"notebook 03 line {call.lineno}: ConsensusRefiner without {arg}= (task.model.{field})"
            got = _task_model_fields(kw[arg]).union(
                *(reads.get(n.id, set()) for n in ast.walk(kw[arg]) if isinstance(n, ast.Name))
            )
            assert field in got, f"ConsensusRefiner({arg}=...) does not read task.model.{field}: {ast.unparse(kw[arg])}"
    assert "consensus_polish_evals" in notebook_parameters("03")["task"]["model"]


def test_the_measured_effects_are_the_committed_ablations():
    """Every "measured effect" the ablation wrote is that of figures/ablation.csv (make ablation
    writes both); without the file, no cell claims to come from it."""
    from epidiff.ablation import EFFECT_PREFIX, read_ablation, with_measured_effects

    text = DEVIATIONS.read_text()
    csv_path = ROOT / "figures" / "ablation.csv"
    records = read_ablation(csv_path) if csv_path.is_file() else []
    assert with_measured_effects(text, records) == text, (
        "docs/DEVIATIONS.md's measured effects differ from figures/ablation.csv: run "
        "`scripts/ablation.py --effects-only`"
    )
    if not records:
        assert not [ln for ln in text.splitlines() if ln.startswith("|") and EFFECT_PREFIX in ln]
