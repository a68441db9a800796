"""`scripts/reproduce.py` stamps: a step is keyed by its notebook, its parameters, the epidiff
source and every file or folder a parameter names, so a change of any of them reruns it.

The digest functions run on a temporary tree; the skip / rerun decision runs with papermill
replaced by a stub, so no notebook executes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import pytest

from helpers import load_script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rep():
    return load_script("reproduce", "reproduce_stamps")


def _touch_later(p: Path) -> None:
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 2_000_000_000))


@pytest.fixture
def tree(tmp_path) -> SimpleNamespace:
    """A repository root with a package, a checkpoint and a data root, and the params naming them."""
    root = tmp_path / "repo"
    pkg = root / "src" / "pkg"
    (pkg / "resources").mkdir(parents=True)
    (pkg / "__init__.py").write_text("X = 1\n")
    (pkg / "resources" / "table.csv").write_text("a,b\n1,2\n")
    (root / "ckpt").mkdir()
    (root / "ckpt" / "matcher.pt").write_bytes(b"weights-1")
    seq = root / "data" / "kitti" / "sequences" / "00" / "image_0"
    seq.mkdir(parents=True)
    for k in range(3):
        (seq / f"{k:06d}.png").write_bytes(b"png%d" % k)
    (root / "cache").mkdir()
    (root / "cache" / "entry.npy").write_bytes(b"x")
    nb = root / "nb.ipynb"
    nb.write_text("{}")
    params = {
        "out_dir": "outputs/x",  # absent: not part of the digest
        "device": "cpu",
        "train": {"epochs": 2, "ckpt_out": "outputs/x/model.pt"},
        "task": {
            "roots": [{"layout": "kitti", "root": "data/kitti", "depth_cache": "cache"}],
            "matcher_ckpt": "ckpt/matcher.pt",
            "match_cache": "cache",
        },
        "whole_repo": ".",  # never a step's input
    }
    return SimpleNamespace(root=root, pkg=pkg, nb=nb, params=params, image=seq / "000001.png")


def _parts(rep, t) -> dict[str, str]:
    return rep.step_parts(t.nb, t.params, t.root, t.pkg)


def test_digest_names_the_library_the_checkpoint_and_the_data_root(rep, tree):
    parts = _parts(rep, tree)
    assert set(parts) == {
        "notebook",
        "parameters",
        "epidiff source",
        "file task.matcher_ckpt",
        "folder task.roots[0].root",
    }, "caches, the repository root and absent paths are not inputs"
    assert _parts(rep, tree) == parts  # stable


EDITS = {
    "library code": (lambda t: (t.pkg / "__init__.py").write_text("X = 2\n"), "epidiff source"),
    "a library resource": (lambda t: (t.pkg / "resources" / "table.csv").write_text("a,b\n1,3\n"), "epidiff source"),
    "a new library module": (lambda t: (t.pkg / "extra.py").write_text(""), "epidiff source"),
    "the checkpoint's bytes": (
        lambda t: (t.root / "ckpt" / "matcher.pt").write_bytes(b"weights-2"),
        "file task.matcher_ckpt",
    ),
    "a data file's size": (lambda t: t.image.write_bytes(b"a longer png"), "folder task.roots[0].root"),
    "a data file's mtime": (lambda t: _touch_later(t.image), "folder task.roots[0].root"),
    "a data file removed": (lambda t: t.image.unlink(), "folder task.roots[0].root"),
    "a data file added": (lambda t: (t.image.parent / "000009.png").write_bytes(b"p"), "folder task.roots[0].root"),
    "the notebook": (lambda t: t.nb.write_text('{"cells": []}'), "notebook"),
}


@pytest.mark.parametrize("what", list(EDITS))
def test_a_change_of_what_determines_a_step_changes_its_digest(rep, tree, what):
    before = _parts(rep, tree)
    edit, part = EDITS[what]
    edit(tree)
    after = _parts(rep, tree)
    assert rep.step_digest(after) != rep.step_digest(before)
    assert rep.changed({"parts": before}, after) == [part]


NOT_INPUTS = {
    "a cache entry": lambda t: (t.root / "cache" / "entry.npy").write_bytes(b"another entry"),
    "compiled bytecode": lambda t: (
        (t.pkg / "__pycache__").mkdir() or (t.pkg / "__pycache__" / "m.pyc").write_bytes(b"0")
    ),
    "a file outside every named path": lambda t: (t.root / "notes.txt").write_text("x"),
}


@pytest.mark.parametrize("what", list(NOT_INPUTS))
def test_what_does_not_determine_a_step_leaves_its_digest(rep, tree, what):
    before = rep.step_digest(_parts(rep, tree))
    NOT_INPUTS[what](tree)
    assert rep.step_digest(_parts(rep, tree)) == before


def test_a_path_only_the_parameters_cell_names_is_an_input(rep, tree):
    defaults = {"dfm_ckpt": "ckpt/matcher.pt", "out_dir": "outputs/x"}
    parts = rep.step_parts(tree.nb, {}, tree.root, tree.pkg, defaults=defaults)
    assert "file dfm_ckpt" in parts
    (tree.root / "ckpt" / "matcher.pt").write_bytes(b"weights-2")
    after = rep.step_parts(tree.nb, {}, tree.root, tree.pkg, defaults=defaults)
    assert rep.changed({"parts": parts}, after) == ["file dfm_ckpt"]
    assert "file dfm_ckpt" not in rep.step_parts(tree.nb, {"dfm_ckpt": ""}, tree.root, tree.pkg, defaults=defaults)


def test_absolute_paths_and_paths_in_lists_are_named(rep, tree, tmp_path):
    outside = tmp_path / "elsewhere.pt"
    outside.write_bytes(b"w")
    got = rep.path_digests({"ckpts": [str(outside)], "root": str(tree.root / "data")}, tree.root)
    assert set(got) == {"file ckpts[0]", "folder root"}


# ----------------------------------------------------------------------------- skip / rerun
_NB = {
    "cells": [
        {
            "cell_type": "code",
            "metadata": {"tags": ["parameters"]},
            "source": 'out_dir = "outputs/p/NAME"\nmodel_ckpt = ""\ndata_root = ""\n',
            "outputs": [],
            "execution_count": None,
        }
    ],
    "metadata": {},
    "nbformat": 4,
    "nbformat_minor": 5,
}


def test_reproduce_reruns_a_step_whose_inputs_changed_and_every_later_one(rep, tree, monkeypatch, capsys):
    root = tree.root
    (root / "notebooks").mkdir()
    (root / "params" / "p").mkdir(parents=True)
    for name in ("01_data", "02_train", "03_eval"):
        (root / "notebooks" / f"{name}.ipynb").write_text(json.dumps(_NB).replace("NAME", name))
    profile = {
        "01": {"out_dir": "outputs/p/01_data", "data_root": "data/kitti"},
        "02": {"out_dir": "outputs/p/02_train"},
        "03": {"out_dir": "outputs/p/03_eval", "model_ckpt": "ckpt/matcher.pt"},
    }
    for num, values in profile.items():
        (root / "params" / "p" / f"{num}.yaml").write_text(json.dumps(values))
    calls: list[str] = []

    def execute_notebook(nb, out, parameters, **kw):
        calls.append(Path(nb).name[:2])
        folder = root / parameters["out_dir"]
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "metrics.json").write_text(str(len(calls)))  # a step's own output
        Path(out).write_text("{}")

    monkeypatch.setattr(rep, "ROOT", root)
    monkeypatch.setattr(rep, "PACKAGE_DIR", tree.pkg)
    monkeypatch.setattr(
        rep, "pm", SimpleNamespace(execute_notebook=execute_notebook, PapermillExecutionError=RuntimeError)
    )

    def run(*argv: str) -> list[str]:
        calls.clear()
        assert rep.main(["--profile", "p", *argv]) == 0
        return list(calls)

    assert run() == ["01", "02", "03"]
    assert run() == [], "what a step wrote into its own out_dir does not rerun it"
    (root / "ckpt" / "matcher.pt").write_bytes(b"retrained")
    assert run("--only", "03") == ["03"]
    assert "changed: file model_ckpt" in capsys.readouterr().out
    assert run() == []
    _touch_later(tree.image)  # data edited outside notebook 01
    assert run() == ["01", "02", "03"]
    (tree.pkg / "__init__.py").write_text("X = 3\n")
    assert run("--only", "02", "03") == ["02", "03"]
    assert "changed: epidiff source" in capsys.readouterr().out
    assert run("--only", "01") == ["01"]
    assert run() == ["02", "03"], "a step after a rerun one runs again"
    stamp = json.loads((root / "outputs" / "p" / "executed" / "03_eval.done").read_text())
    assert stamp["digest"] == rep.step_digest(stamp["parts"]) and "file model_ckpt" in stamp["parts"]
