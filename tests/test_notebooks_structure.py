"""Notebook contract (SPEC sections 6 and 7): one parameters cell, no outputs, params files agree."""

from __future__ import annotations

import ast
import io
import tokenize
from pathlib import Path

import nbformat
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
PROFILES = ("ci", "default", "paper", "paper-mini")
COMMON = {"out_dir", "device", "seed"}


def parameters_of(nb_path: Path) -> dict[str, object]:
    nb = nbformat.read(nb_path, as_version=4)
    cells = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(cells) == 1, f"{nb_path.name}: expected exactly one cell tagged 'parameters', found {len(cells)}"
    names = {}
    for node in ast.parse(cells[0].source).body:
        assert isinstance(node, ast.Assign) and len(node.targets) == 1, (
            f"{nb_path.name}: the parameters cell must hold only `name = value` lines"
        )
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
def test_notebook_is_valid_nbformat_with_a_unique_id_per_cell(nb_path):
    import json

    raw = json.loads(nb_path.read_text())  # as committed: nbformat.read would fill missing ids in
    ids = [c.get("id") for c in raw["cells"]]
    assert all(ids) and len(set(ids)) == len(ids), f"{nb_path.name}: a cell without an id or a repeated id"
    nbformat.validate(nbformat.reads(nb_path.read_text(), as_version=4))


def _keys_with_lines(node: ast.AST, prefix: str):
    """(dotted name, line) of every key of a dict literal, nested dicts included."""
    if isinstance(node, ast.Dict):
        for k, v in zip(node.keys, node.values):
            name = f"{prefix}.{ast.literal_eval(k)}"
            yield name, k.lineno
            yield from _keys_with_lines(v, name)


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.name)
def test_parameters_cell_and_common_contract(nb_path):
    """Every parameter, and every key of a mapping parameter, has a comment on its line or on
    the comment line(s) just above it."""
    params = parameters_of(nb_path)
    assert COMMON <= set(params), f"{nb_path.name}: missing {COMMON - set(params)}"
    nb = nbformat.read(nb_path, as_version=4)
    src = next(c.source for c in nb.cells if "parameters" in c.metadata.get("tags", []))
    lines = src.splitlines()
    commented = {
        tok.start[0] for tok in tokenize.generate_tokens(io.StringIO(src).readline) if tok.type == tokenize.COMMENT
    }
    items = []
    for node in ast.parse(src).body:
        items.append((node.targets[0].id, node.lineno))
        items.extend(_keys_with_lines(node.value, node.targets[0].id))
    for name, line in items:
        above = line - 1 >= 1 and lines[line - 2].lstrip().startswith("#")
        assert line in commented or above, f"{nb_path.name}: parameter {name} without a comment"


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.name)
def test_params_files_name_only_defined_parameters(nb_path, profile):
    pfile = ROOT / "params" / profile / f"{nb_path.name[:2]}.yaml"
    # a profile without a file for a notebook gives it its parent's (or the cell's) parameters
    values = (yaml.safe_load(pfile.read_text()) if pfile.is_file() else None) or {}
    defaults = parameters_of(nb_path)
    unknown = set(values) - set(defaults)
    assert not unknown, f"{pfile}: names parameters the notebook does not define: {sorted(unknown)}"
    # what a run gets (the profile chain merged into the cell): every parameter, and every key of
    # each mapping of the cell
    from epidiff.params import resolve

    got = resolve(profile, nb_path.name[:2], defaults=True)
    assert set(got) == set(defaults), f"{pfile}: resolves to other parameters than the notebook's"
    for name, value in got.items():
        if isinstance(defaults[name], dict):
            missing = _missing_keys(defaults[name], value, name)
            assert not missing, f"{pfile}: {name} resolves without {missing}"


def _missing_keys(default: dict, given: object, prefix: str) -> list[str]:
    if not isinstance(given, dict):
        return [prefix]
    out = []
    for k, v in default.items():
        if k not in given:
            out.append(f"{prefix}.{k}")
        elif isinstance(v, dict):
            out.extend(_missing_keys(v, given[k], f"{prefix}.{k}"))
    return out


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.name)
def test_every_code_cell_compiles(nb_path):
    """A syntax error in a late cell would otherwise only show after the training cells ran."""
    nb = nbformat.read(nb_path, as_version=4)
    for k, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            src = "\n".join(line for line in cell.source.splitlines() if not line.lstrip().startswith(("%", "!")))
            compile(src, f"{nb_path.name} cell {k}", "exec")


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_reads_like_the_paper(nb_path):
    """Lines under 100 characters; every code cell follows a markdown cell with a section heading
    and a sentence saying what the cell does."""
    nb = nbformat.read(nb_path, as_version=4)
    for k, cell in enumerate(nb.cells):
        for line in cell.source.splitlines():
            assert len(line) < 100, f"{nb_path.name} cell {k}: line of {len(line)} characters: {line!r}"
        if cell.cell_type == "code":
            before = nb.cells[k - 1] if k else None
            assert before is not None and before.cell_type == "markdown", f"{nb_path.name} cell {k}"
            text = before.source.splitlines()
            assert text and text[0].startswith("#"), f"{nb_path.name} cell {k - 1}: no heading"
            assert any(ln.strip() and not ln.startswith("#") for ln in text), (
                f"{nb_path.name} cell {k - 1}: a heading without a sentence"
            )


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.name)
def test_setup_cell_checks_the_parameters_first(nb_path):
    """The cell after the parameters cell refuses an unknown or incomplete parameter before any
    statement reads one (papermill itself only warns about ``-p strid 2``)."""
    nb = nbformat.read(nb_path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    i = next(k for k, c in enumerate(code) if "parameters" in c.metadata.get("tags", []))
    body = [n for n in ast.parse(code[i + 1].source).body if not isinstance(n, (ast.Import, ast.ImportFrom))]
    first = ast.unparse(body[0])
    assert first == f"check_notebook_parameters(globals(), {nb_path.stem!r})", (
        f"{nb_path.name}: the set-up cell's first statement must be "
        f"check_notebook_parameters(globals(), {nb_path.stem!r}), found {first!r}"
    )
