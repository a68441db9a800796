"""Strict notebook parameters: a name the parameters cell does not declare, a bad ``--profile``
(or ``extends``) and a YAML error are refused with one line naming the parameter or the file, in
a profile run by ``scripts/reproduce.py`` and in a notebook run by hand with papermill; a partial
``train`` / ``task`` mapping, or one of their keys by name, merges into the parameters cell.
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

from epidiff.config import check_notebook_parameters, check_parameters, declared_parameters, merge_parameters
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
    ("03_train_ddpm", {"epoch": 3}, ["'epoch'", "'train'", "'task'"]),  # no parameter, no key of train / task
    ("06_eval_tartanair", {"seq": "09"}, ["'seq'"]),  # notebook 05's, not 06's
]
PARTIAL = [
    ("03_train_ddpm", ("train.lr",)),
    ("03_train_ddpm", ("task.max_pairs",)),
    ("03_train_ddpm", ("task.model.target",)),
    ("02_train_matcher", ("train.ckpt_out",)),
    ("04_train_graph_svd", ("task.model",)),
    ("04_train_graph_svd", ("train.ckpt_out", "train.epochs")),
]
CASES = [(nb, given, needles) for nb, given, needles in UNKNOWN]


@pytest.mark.parametrize("nb, given, needles", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_unknown_parameters_are_named(nb, given, needles):
    with pytest.raises(ConfigError) as info:
        check_parameters(given, nb, "params/x/NN.yaml")
    msg = str(info.value)
    assert msg.startswith("params/x/NN.yaml: ") and "\n" not in msg, msg
    for n in needles:
        assert n in msg, (n, msg)


@pytest.mark.parametrize("nb, keys", PARTIAL)
def test_a_partial_mapping_keeps_the_cell_values_of_the_keys_it_lacks(nb, keys):
    given = _without(nb, *keys)
    check_parameters(given, nb, "params/x/NN.yaml")
    assert merge_parameters(given, nb) == declared_parameters(nb)


def test_a_key_of_train_or_task_by_name_goes_to_its_place():
    # papermill -p ddim_steps 4 -p epochs 2: task.model.ddim_steps and train.epochs, the rest kept
    given = {"ddim_steps": 4, "epochs": 2, "task": {"max_pairs": 9}}
    check_parameters(given, "03_train_ddpm", "papermill")
    got, cell = merge_parameters(given, "03_train_ddpm"), declared_parameters("03_train_ddpm")
    assert got["task"]["model"]["ddim_steps"] == 4 and got["train"]["epochs"] == 2 and got["task"]["max_pairs"] == 9
    assert (
        got["train"]["lr"] == cell["train"]["lr"] and got["task"]["model"]["target"] == cell["task"]["model"]["target"]
    )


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


def test_a_kernel_gets_the_partial_mapping_merged_into_the_cell():
    ns = _kernel("03_train_ddpm", '# Parameters\ntrain = {"epochs": 2}\nddim_steps = 3\n')
    check_notebook_parameters(ns, "03_train_ddpm")
    cell = declared_parameters("03_train_ddpm")
    assert ns["train"] == {**cell["train"], "epochs": 2}
    assert ns["task"]["model"] == {**cell["task"]["model"], "ddim_steps": 3}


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
    for prof in ("ci", "default"):  # ci extends default
        shutil.copytree(ROOT / "params" / prof, root / "params" / prof)
        for f in (root / "params" / prof).glob("[0-9][0-9].yaml"):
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
    _one_line(rep, capsys, ["--profile", name], f"--profile {name!r}", "['ci', 'default']")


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


@pytest.mark.parametrize(
    "text, needles",
    [
        ("extends: nope\n", ["params/ci/profile.yaml: extends 'nope'", "no folder params/nope"]),
        ("extends: ci\n", ["a cycle: ci -> ci"]),
        ("extend: default\n", ["unknown key(s) ['extend']"]),
    ],
)
def test_bad_extends_is_named_before_any_step(rep, capsys, text, needles):
    (rep.root / "params" / "ci" / "profile.yaml").write_text(text)
    _one_line(rep, capsys, ["--profile", "ci"], *needles)


def test_a_bad_file_of_the_profile_extended_is_named(rep, capsys):
    (rep.root / "params" / "default" / "05.yaml").write_text("strid: 2\n")
    _one_line(rep, capsys, ["--profile", "ci"], "params/default/05.yaml", "unknown parameter 'strid'")


def test_a_key_of_several_mappings_by_name_is_refused(tmp_path):
    import nbformat

    nb = nbformat.v4.new_notebook()
    params = nbformat.v4.new_code_cell('# Parameters\nseed = 0\ntrain = {"lr": 0.1}\ntask = {"model": {"lr": 0.2}}\n')
    params.metadata["tags"] = ["parameters"]
    nb.cells = [params]
    path = tmp_path / "nb.ipynb"
    nbformat.write(nb, path)
    with pytest.raises(ConfigError, match=r"'lr' is a key of several mappings of nb \(train.lr, task.model.lr\)"):
        check_parameters({"lr": 0.3}, path, "papermill")
    assert merge_parameters({"train": {"lr": 0.3}}, path)["task"] == {"model": {"lr": 0.2}}
