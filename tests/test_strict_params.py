"""Strict notebook parameters: a name the parameters cell does not declare, a ``train`` / ``task``
mapping lacking a key of the cell's, a bad ``--profile`` and a YAML error are refused with one
line naming the parameter or the file, in a profile run by ``scripts/reproduce.py`` and in a
notebook run by hand with papermill.
"""

from __future__ import annotations

import copy
import json
import re
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from epidiff.config import check_notebook_parameters, check_parameters, declared_parameters
from epidiff.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted(p.stem for p in (ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))


def _without(nb: str, *dotted: str) -> dict:
    """The parameter cell's ``train`` / ``task`` of ``nb`` with the dotted keys removed."""
    declared = declared_parameters(nb)
    out = {}
    for d in dotted:
        head, *path = d.split(".")
        node = out.setdefault(head, copy.deepcopy(declared[head]))
        for p in path[:-1]:
            node = node[p]
        del node[path[-1]]
    return out


# ----------------------------------------------------------------------------- the checks
UNKNOWN = [(nb, {"strid": 2}, ["'strid'", f"the parameters of {nb}: ['out_dir', 'device', 'seed'"]) for nb in NOTEBOOKS]
UNKNOWN += [
    ("05_eval_kitti", {"strid": 2}, ["'strid' (did you mean 'stride'?)", "'stride'", "'table_out'"]),
    ("03_train_ddpm", {"epochs": 3}, ["'epochs'", "'train'", "'task'"]),  # a train field, not a parameter
    ("06_eval_tartanair", {"seq": "09"}, ["'seq'"]),  # notebook 05's, not 06's
]
MISSING = [
    ("03_train_ddpm", ("train.lr",), ["train lacks the key(s) ['train.lr']", "train.lr = 0.0005"]),
    ("03_train_ddpm", ("task.max_pairs",), ["task lacks the key(s) ['task.max_pairs']", "task.max_pairs = 400"]),
    ("03_train_ddpm", ("task.model.target",), ["['task.model.target']", "task.model.target = 'half'"]),
    ("02_train_matcher", ("train.ckpt_out",), ["['train.ckpt_out']", "02_train_matcher/matcher.pt"]),
    ("04_train_graph_svd", ("task.model",), ["['task.model']", "'n_hyp': 5"]),
    ("04_train_graph_svd", ("train.ckpt_out", "train.epochs"), ["['train.epochs', 'train.ckpt_out']"]),
]
CASES = [(nb, given, needles) for nb, given, needles in UNKNOWN]
CASES += [(nb, _without(nb, *keys), needles + ["give every key"]) for nb, keys, needles in MISSING]


@pytest.mark.parametrize("nb, given, needles", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_unknown_or_incomplete_parameters_are_named(nb, given, needles):
    with pytest.raises(ConfigError) as info:
        check_parameters(given, nb, "params/x/NN.yaml")
    msg = str(info.value)
    assert msg.startswith("params/x/NN.yaml: ") and "\n" not in msg, msg
    for n in needles:
        assert n in msg, (n, msg)


@pytest.mark.parametrize("nb", NOTEBOOKS)
def test_every_profile_passes(nb):
    files = sorted((ROOT / "params").glob(f"*/{nb[:2]}.yaml"))
    assert files
    for pfile in files:
        check_parameters(yaml.safe_load(pfile.read_text()) or {}, nb, str(pfile))


def test_declared_parameters_are_the_cell_values():
    d = declared_parameters("03_train_ddpm")
    assert d["train"]["lr"] == 0.0005 and d["task"]["model"]["target"] == "half" and d["eval_pairs"] == 10


# ----------------------------------------------------------------------------- a running notebook
def _kernel(nb: str, injected: str | None, **later) -> dict:
    """A kernel namespace after the parameters cell, papermill's injected cell (if any) and ``later``."""
    declared = declared_parameters(nb)
    cells = json.loads((ROOT / "notebooks" / f"{nb}.ipynb").read_text())["cells"]
    own = next("".join(c["source"]) for c in cells if "parameters" in c.get("metadata", {}).get("tags", []))
    ns = dict(copy.deepcopy(declared), In=["", own], Out={}, _ih=[], __name__="__main__", json=json, **later)
    if injected is not None:
        ns["In"].append(injected)
        exec(injected, {}, ns)  # noqa: S102 (the test's own text)
    ns["In"].append("from epidiff.config import check_notebook_parameters\n...")
    return ns


KERNEL_BAD = [
    ("05_eval_kitti", "# Parameters\nstrid = 2\n", "notebook 05_eval_kitti: unknown parameter 'strid'"),
    ("05_eval_kitti", '# Parameters\nseq = 9\nout = "x"\n', "unknown parameter 'out'"),  # a name bound later
    ("03_train_ddpm", '# Parameters\ntrain = {"epochs": 2}\n', "train lacks the key(s) ['train.batch_size'"),
    ("07_figures", '# Parameters\nprofile = "ci"\nfigures = "f"\n', "'figures' (did you mean 'figures_dir'?)"),
]


@pytest.mark.parametrize("nb, injected, needle", KERNEL_BAD)
def test_injected_unknown_parameter_stops_the_notebook(nb, injected, needle):
    with pytest.raises(ConfigError, match=re.escape(needle)):
        check_notebook_parameters(_kernel(nb, injected), nb)


KERNEL_OK = {
    "no injection": ("05_eval_kitti", None, {}),
    "known names": ("05_eval_kitti", '# Parameters\nstride = 2\nseq = 9\nPAPERMILL_INPUT_PATH = "a"\n', {}),
    "a rerun in JupyterLab": ("05_eval_kitti", None, {"ckpts": {"a": "b"}, "scratch": 3}),
}


@pytest.mark.parametrize("case", list(KERNEL_OK))
def test_declared_parameters_pass_in_a_kernel(case):
    nb, injected, later = KERNEL_OK[case]
    check_notebook_parameters(_kernel(nb, injected, **later), nb)


def test_without_ipython_a_stray_plain_global_is_refused():
    ns = dict(declared_parameters("01_data_prep"), np=json, Path=Path, _private=1)
    check_notebook_parameters(ns, "01_data_prep")
    with pytest.raises(ConfigError, match=r"unknown parameter 'rendr_width' \(did you mean 'render_width'\?\)"):
        check_notebook_parameters(dict(ns, rendr_width=640), "01_data_prep")


def test_papermill_hand_run_refuses_an_unknown_parameter(tmp_path):
    """``papermill nb.ipynb out.ipynb -p strid 2``: an error naming strid, not a warning."""
    import nbformat
    import papermill as pm

    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "language": "python", "display_name": "Python 3"}
    params = nbformat.v4.new_code_cell('# Parameters\nstride = 1\ntrain = {"lr": 0.1, "ckpt_out": "m.pt"}\n')
    params.metadata["tags"] = ["parameters"]
    path = tmp_path / "nb.ipynb"
    check = f"from epidiff.config import check_notebook_parameters\ncheck_notebook_parameters(globals(), {str(path)!r})"
    nb.cells = [params, nbformat.v4.new_code_cell(check), nbformat.v4.new_code_cell("print('ran', stride)")]
    nbformat.write(nb, path)
    with pytest.raises(pm.PapermillExecutionError) as info:
        pm.execute_notebook(str(path), str(tmp_path / "out.ipynb"), parameters={"strid": 2}, progress_bar=False)
    assert info.value.ename == "ConfigError" and "unknown parameter 'strid' (did you mean 'stride'?)" in str(
        info.value.evalue
    )
    assert len(nbformat.read(tmp_path / "out.ipynb", as_version=4).cells[-1].outputs) == 0  # stopped there


def test_real_notebook_hand_run_refuses_an_unknown_parameter(tmp_path):
    """The shipped notebook 05 run by hand with a misspelt parameter stops at its set-up cell."""
    import papermill as pm

    nb = Path(__file__).resolve().parents[1] / "notebooks" / "05_eval_kitti.ipynb"
    with pytest.raises(pm.PapermillExecutionError) as info:
        pm.execute_notebook(
            str(nb), str(tmp_path / "out.ipynb"), parameters={"strid": 2}, cwd=str(tmp_path), progress_bar=False
        )
    assert info.value.ename == "ConfigError" and "unknown parameter 'strid' (did you mean 'stride'?)" in str(
        info.value.evalue
    )
    assert not any(tmp_path.glob("outputs*"))  # nothing written


# ----------------------------------------------------------------------------- scripts/reproduce.py
@pytest.fixture
def rep(tmp_path, monkeypatch):
    """reproduce.py on a copy of notebooks 03 and 05 and the ci profile; papermill must not run."""
    from helpers import load_script

    mod = load_script("reproduce", "reproduce_strict")
    root = tmp_path / "repo"
    (root / "notebooks").mkdir(parents=True)
    for nb in ("03_train_ddpm", "05_eval_kitti"):
        shutil.copy(ROOT / "notebooks" / f"{nb}.ipynb", root / "notebooks")
    shutil.copytree(ROOT / "params" / "ci", root / "params" / "ci")
    for f in (root / "params" / "ci").glob("*.yaml"):
        if f.stem not in ("03", "05"):
            f.unlink()
    never = lambda *a, **k: pytest.fail("no notebook runs after a bad profile")  # noqa: E731
    monkeypatch.setattr(mod, "ROOT", root)
    monkeypatch.setattr(mod, "pm", SimpleNamespace(execute_notebook=never, PapermillExecutionError=RuntimeError))
    return SimpleNamespace(mod=mod, root=root)


def _one_line(rep, capsys, argv, *needles):
    assert rep.mod.main(argv) == 2
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("scripts/reproduce.py: error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert not (rep.root / "outputs").exists(), "nothing written"


@pytest.mark.parametrize("name", ["../../x", "..", "/tmp", "ci/../ci", "ci/", "nope", "", ".hidden"])
def test_profile_is_a_name_under_params_only(rep, capsys, name):
    _one_line(rep, capsys, ["--profile", name], f"--profile {name!r}", "['ci']")


PROFILE_BAD = {
    "python tag": ("05", "seed: !!python/object/apply:os.system ['true']\n", ["line 1, column 7", "remove the tag"]),
    "syntax": ("05", "seed: 0\nstride: [1,\n", ["not valid YAML", "line 3, column 1"]),
    "indent": ("05", "seed: 0\n  stride: 2\n", ["line 2, column 9", "not valid YAML"]),
    "not a mapping": ("05", "- seed\n", ["expected a mapping of parameter names"]),
    "unknown key": ("05", "strid: 2\n", ["unknown parameter 'strid'", "the parameters of 05_eval_kitti", "'stride'"]),
}


@pytest.mark.parametrize("case", list(PROFILE_BAD))
def test_bad_profile_file_is_named_before_any_step(rep, capsys, case):
    num, text, needles = PROFILE_BAD[case]
    (rep.root / "params" / "ci" / f"{num}.yaml").write_text(text)
    _one_line(rep, capsys, ["--profile", "ci"], f"params/ci/{num}.yaml", *needles)


@pytest.mark.parametrize("key", ["train.ckpt_out", "task.model", "task.model.target", "train.lr"])
def test_profile_mapping_lacking_a_key_is_named(rep, capsys, key):
    pfile = rep.root / "params" / "ci" / "03.yaml"
    prof = yaml.safe_load(pfile.read_text())
    head, *path = key.split(".")
    node = prof[head]
    for p in path[:-1]:
        node = node[p]
    del node[path[-1]]
    pfile.write_text(yaml.safe_dump(prof))
    _one_line(rep, capsys, ["--profile", "ci"], "params/ci/03.yaml", f"['{key}']", "give every key")
