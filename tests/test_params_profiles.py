"""Profiles that extend profiles (``epidiff.params``): the chain, the merge, ``python -m epidiff.params``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from epidiff.config import declared_parameters
from epidiff.errors import ConfigError
from epidiff.params import chain, merge, notebook_path, profiles, resolve, restated

ROOT = Path(__file__).resolve().parents[1]


def test_the_profiles_and_what_they_extend():
    assert set(profiles()) >= {"ci", "default", "paper", "paper-mini"}
    assert chain("paper-mini") == ["paper-mini", "paper"]
    assert chain("ci") == ["ci", "default"]
    assert chain("default") == ["default"] and chain("paper") == ["paper"]


def test_merge_is_key_by_key_for_mappings_and_whole_otherwise():
    base = {"a": 1, "m": {"x": 1, "y": {"p": 1, "q": 2}}, "l": [1, 2]}
    got = merge(base, {"m": {"y": {"q": 3}, "z": 4}, "l": [5], "b": None})
    assert got == {"a": 1, "m": {"x": 1, "y": {"p": 1, "q": 3}, "z": 4}, "l": [5], "b": None}
    assert base["m"]["y"]["q"] == 2  # the base is not changed


def test_a_child_file_states_only_what_differs_and_gets_the_rest_from_its_parent():
    paper, mini = resolve("paper", "03", defaults=True), resolve("paper-mini", "03", defaults=True)
    own = yaml.safe_load((ROOT / "params" / "paper-mini" / "03.yaml").read_text())
    assert "lr" not in own["train"] and mini["train"]["lr"] == paper["train"]["lr"]
    assert mini["train"]["epochs"] == own["train"]["epochs"] != paper["train"]["epochs"]
    assert mini["task"]["model"] == paper["task"]["model"]  # the method is the paper's
    # with the parameters cell below: every parameter, every key of each mapping of the cell
    full, cell = resolve("paper-mini", "03", defaults=True), declared_parameters(notebook_path("03"))
    assert set(full) == set(cell) and set(full["train"]) >= set(cell["train"])


def _tree(tmp_path, files: dict[str, str]) -> Path:
    (tmp_path / "notebooks").mkdir()
    src = notebook_path("05")
    (tmp_path / "notebooks" / src.name).write_bytes(src.read_bytes())
    for rel, text in files.items():
        (tmp_path / "params" / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "params" / rel).write_text(text)
    return tmp_path


def test_three_levels_and_the_cell_below(tmp_path):
    root = _tree(
        tmp_path,
        {
            "a/05.yaml": "stride: 2\nseq: '05'\n",
            "b/profile.yaml": "extends: a\n",
            "b/05.yaml": "seq: '07'\n",
            "c/profile.yaml": "extends: b\ndescription: c is b on one frame pair\n",
            "c/05.yaml": "n_frames: 2\n",
        },
    )
    assert chain("c", root) == ["c", "b", "a"]
    assert resolve("c", "05", root) == {"stride": 2, "seq": "07", "n_frames": 2}
    full = resolve("c", "05", root, defaults=True)
    assert full["scale"] == declared_parameters(root / "notebooks" / notebook_path("05").name)["scale"]


@pytest.mark.parametrize(
    "files, needle",
    [
        ({"a/profile.yaml": "extends: a\n"}, "a cycle: a -> a"),
        ({"a/profile.yaml": "extends: b\n", "b/profile.yaml": "extends: a\n"}, "a cycle: a -> b -> a"),
        ({"a/profile.yaml": "extends: ../x\n"}, "expected the name of a folder under params/"),
        ({"a/profile.yaml": "extends: [b]\n"}, "expected the name of a folder under params/"),
        ({"a/profile.yaml": "parent: b\n"}, "unknown key(s) ['parent']"),
        ({"a/05.yaml": "- 1\n"}, "params/a/05.yaml: expected a mapping of parameter names"),
    ],
)
def test_bad_profiles_are_named(tmp_path, files, needle):
    root = _tree(tmp_path, files)
    with pytest.raises(ConfigError) as info:
        resolve("a", "05", root)
    assert needle in str(info.value)


@pytest.mark.parametrize("name", profiles())
def test_no_profile_file_restates_its_base(name):
    """Every key a profile file sets differs from its parent's value, or the cell's (one place)."""
    found = {f.name: restated(name, f.stem) for f in sorted((ROOT / "params" / name).glob("[0-9][0-9].yaml"))}
    assert not {k: v for k, v in found.items() if v}, f"params/{name}: restates its base"


def test_restated_names_what_a_file_repeats(tmp_path):
    root = _tree(
        tmp_path,
        {
            "a/05.yaml": "stride: 2\nseq: '05'\n",
            "b/profile.yaml": "extends: a\n",
            "b/05.yaml": "seq: '05'\nstride: 3\n",
        },
    )
    cell_seq = declared_parameters(notebook_path("05"))["seq"]
    (root / "params" / "c").mkdir()
    (root / "params" / "c" / "05.yaml").write_text(f"seq: '{cell_seq}'\nstride: 4\n")
    assert restated("a", "05", root) == [] and restated("b", "05", root) == ["seq"]
    assert restated("c", "05", root) == ["seq"]  # a root profile against the parameters cell
    ok = subprocess.run([sys.executable, "-m", "epidiff.params", "check"], capture_output=True, text=True, cwd=ROOT)
    assert ok.returncode == 0 and "states only what differs" in ok.stdout


def test_show_prints_what_a_notebook_gets():
    run = [sys.executable, "-m", "epidiff.params"]
    out = subprocess.run([*run, "show", "paper-mini", "03"], capture_output=True, text=True, check=True, cwd=ROOT)
    assert yaml.safe_load(out.stdout) == resolve("paper-mini", "03", defaults=True)
    own = subprocess.run([*run, "show", "ci", "05", "--own"], capture_output=True, text=True, check=True, cwd=ROOT)
    assert yaml.safe_load(own.stdout) == resolve("ci", "05")
    ch = subprocess.run([*run, "chain", "ci"], capture_output=True, text=True, check=True, cwd=ROOT)
    assert ch.stdout.strip() == "ci -> default"
    bad = subprocess.run([*run, "show", "nope", "05"], capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and "--profile 'nope'" in bad.stderr


def test_the_training_command_takes_a_task_from_a_profile():
    from epidiff.train.__main__ import main, profile_params

    train, task = profile_params("ci", "ddpm")
    nb = resolve("ci", "03", defaults=True)
    assert train == {**nb["train"], "seed": nb["seed"], "device": nb["device"]}
    assert task == {**nb["task"], "device": nb["device"], "data_seed": nb["seed"]}
    with pytest.raises(ConfigError, match="task 'dsac' has no notebook of its own"):
        profile_params("ci", "dsac")
    with pytest.raises(SystemExit):  # --params and --profile together: argparse refuses
        main(["ddpm", "--profile", "ci", "--params", "p.yaml"])
