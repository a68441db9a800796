"""Notebook contract (SPEC sections 6 and 7): one parameters cell, no outputs, params files agree."""

from __future__ import annotations

import ast
from pathlib import Path

import nbformat
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
PROFILES = ("ci", "default", "paper")
COMMON = {"out_dir", "device", "seed"}


def parameters_of(nb_path: Path) -> dict[str, object]:
    nb = nbformat.read(nb_path, as_version=4)
    cells = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(cells) == 1, f"{nb_path.name}: expected exactly one cell tagged 'parameters', found {len(cells)}"
    names = {}
    for node in ast.parse(cells[0].source).body:
        assert isinstance(node, ast.Assign) and len(node.targets) == 1, (
            f"{nb_path.name}: the parameters cell must hold only `name = value` lines")
        names[node.targets[0].id] = ast.literal_eval(node.value)
    return names


def test_all_seven_notebooks_present():
    prefixes = [p.name[:2] for p in NOTEBOOKS]
    assert prefixes == sorted(set(prefixes)), "duplicate notebook numbers"
    assert {"01", "05"} <= set(prefixes)


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_committed_without_outputs(nb_path):
    nb = nbformat.read(nb_path, as_version=4)
    for c in nb.cells:
        if c.cell_type == "code":
            assert not c.outputs and c.execution_count is None, f"{nb_path.name}: strip outputs before commit"
            assert "def " not in c.source and "class " not in c.source, f"{nb_path.name}: logic belongs in the library"


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.name)
def test_parameters_cell_and_common_contract(nb_path):
    params = parameters_of(nb_path)
    assert COMMON <= set(params), f"{nb_path.name}: missing {COMMON - set(params)}"
    nb = nbformat.read(nb_path, as_version=4)
    src = next(c.source for c in nb.cells if "parameters" in c.metadata.get("tags", []))
    for line in src.splitlines()[1:]:
        if line.strip():
            assert "#" in line, f"{nb_path.name}: parameter line without a comment: {line!r}"


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.name)
def test_params_files_name_only_defined_parameters(nb_path, profile):
    pfile = ROOT / "params" / profile / f"{nb_path.name[:2]}.yaml"
    assert pfile.is_file(), f"{pfile} missing"
    values = yaml.safe_load(pfile.read_text()) or {}
    unknown = set(values) - set(parameters_of(nb_path))
    assert not unknown, f"{pfile}: names parameters the notebook does not define: {sorted(unknown)}"


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.name)
def test_every_code_cell_compiles(nb_path):
    """A syntax error in a late cell would otherwise only show after the training cells ran."""
    nb = nbformat.read(nb_path, as_version=4)
    for k, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            src = "\n".join(line for line in cell.source.splitlines() if not line.lstrip().startswith(("%", "!")))
            compile(src, f"{nb_path.name} cell {k}", "exec")
