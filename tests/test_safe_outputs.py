"""No output folder or table path given to a run removes a file the suite did not write.

``epidiff.io.run_folders.run_folder`` refuses, before any work, an ``out_dir`` that is empty,
``.``, ``..``, a filesystem root, the repository root or a folder above it, a dataset root or a
folder with foreign files (given directly or through a symlink); it replaces only an empty folder
or a previous run of the same notebook. ``RunFolder.place`` refuses a ``table_out`` that names a
folder or would overwrite a file no run wrote. Every case runs against a temporary fake
repository and asserts the one-line message and that every file survives.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from epidiff.errors import ConfigError
from epidiff.io import published_files, run_folder
from epidiff.io.run_checks import MARKER

NB = "05_eval_kitti"


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    """A fake repository (``.git``, sources, a results folder) with a sibling file beside it."""
    root = tmp_path / "work" / "repo"
    for rel, text in {
        ".git/HEAD": "ref: refs/heads/main\n",
        "pyproject.toml": "[project]\nname = 'x'\n",
        "src/pkg/mod.py": "x = 1\n",
        "notes/uncommitted.md": "mine\n",
        "outputs/default/01_data_prep/metrics.json": "{}\n",
    }.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    (tmp_path / "work" / "sibling.txt").write_text("beside the repository\n")
    return root


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file() and not p.is_symlink()}


def _kitti_root(d: Path) -> Path:
    for rel in ("sequences/09/image_0/000000.png", "sequences/09/calib.txt", "poses/09.txt"):
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        (d / rel).write_text(rel)
    return d


def _foreign(d: Path) -> Path:
    for rel in ("notes.txt", "results/keep.csv"):
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        (d / rel).write_text(rel)
    return d


def _case(name: str, repo: Path) -> tuple[str, Path, str]:
    """(out_dir as given, the folder whose files must survive, what the message says)."""
    tmp = repo.parent.parent
    if name == "empty":
        return "", repo, "empty"
    if name == "dot":
        return ".", repo, "ends in '.'"
    if name == "dotdot":
        return "..", repo.parent, "ends in '..'"
    if name == "inner_dotdot":
        return "outputs/..", repo, "ends in '..'"
    if name == "repo_root":
        return str(repo), repo, "repository root"
    if name == "repo_parent":
        return str(repo.parent), repo.parent, "repository root or a folder above it"
    if name == "dataset_root_kitti":
        return str(_kitti_root(tmp / "kitti")), tmp / "kitti", "dataset root (it holds poses, sequences)"
    if name == "dataset_sequence":
        _kitti_root(tmp / "kitti")
        return str(tmp / "kitti" / "sequences" / "09"), tmp / "kitti", "dataset root (it holds calib.txt, image_0)"
    if name == "dataset_rendered_root":
        for rel in ("kitti/sequences/00/times.txt", "tartanair/neighborhood/Easy/P000/pose_left.txt"):
            (tmp / "rendered" / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / "rendered" / rel).write_text(rel)
        return str(tmp / "rendered"), tmp / "rendered", "dataset root (it holds kitti, tartanair)"
    if name == "foreign_files":
        return str(_foreign(tmp / "mine")), tmp / "mine", "holds files that are not a previous run of"
    if name == "symlink_to_foreign":
        _foreign(tmp / "mine")
        (tmp / "link").symlink_to(tmp / "mine", target_is_directory=True)
        return str(tmp / "link"), tmp / "mine", "holds files that are not a previous run of"
    if name == "symlink_to_repo":
        (tmp / "link").symlink_to(repo, target_is_directory=True)
        return str(tmp / "link"), repo, "is the repository root"
    if name == "run_of_another_notebook":
        r = run_folder(tmp / "o" / "06", "06_eval_tartanair", base=repo)
        (r.path / "metrics.json").write_text("{}")
        r.commit()
        return str(tmp / "o" / "06"), tmp / "o" / "06", "holds a run of notebook '06_eval_tartanair'"
    if name == "run_plus_foreign_file":
        r = run_folder(tmp / "o" / "05", NB, base=repo)
        (r.path / "metrics.json").write_text("{}")
        r.commit()
        (tmp / "o" / "05" / "my_notes.txt").write_text("mine")
        return str(tmp / "o" / "05"), tmp / "o" / "05", "plus files that run did not write (my_notes.txt)"
    if name == "a_file":
        (tmp / "f.txt").write_text("a file")
        return str(tmp / "f.txt"), tmp, "exists and is not a folder"
    raise AssertionError(name)


CASES = [
    "empty",
    "dot",
    "dotdot",
    "inner_dotdot",
    "repo_root",
    "repo_parent",
    "dataset_root_kitti",
    "dataset_sequence",
    "dataset_rendered_root",
    "foreign_files",
    "symlink_to_foreign",
    "symlink_to_repo",
    "run_of_another_notebook",
    "run_plus_foreign_file",
    "a_file",
]


@pytest.mark.parametrize("case", CASES)
def test_out_dir_refused_and_every_file_survives(case, repo):
    given, keep, says = _case(case, repo)
    before = _snapshot(keep)
    around = sorted(os.listdir(keep.parent))
    with pytest.raises(ConfigError) as exc:
        run_folder(given, NB, base=repo)
    msg = str(exc.value)
    assert msg.startswith("out_dir: ") and "\n" not in msg and says in msg, msg
    assert "give" in msg or "move" in msg, f"the message says what to do instead: {msg}"
    assert _snapshot(keep) == before, "every file survives"
    assert sorted(os.listdir(keep.parent)) == around, "no temporary folder was started"


def test_filesystem_root_refused(repo):
    before = sorted(os.listdir("/"))
    for given in ("/", "//", "/.."):
        with pytest.raises(ConfigError, match=r"^out_dir: .*(filesystem root|ends in '\.\.')") as exc:
            run_folder(given, NB, base=repo)
        assert "\n" not in str(exc.value)
    assert sorted(os.listdir("/")) == before


def test_previous_run_of_the_same_notebook_is_replaced(tmp_path, repo):
    out = tmp_path / "o" / "05"
    for tag in ("A", "B"):
        with run_folder(out, NB, base=repo) as r:
            (r.path / f"{tag}.txt").write_text(tag)
            (r.path / "metrics.json").write_text(json.dumps({"tag": tag}))
    assert sorted(os.listdir(out)) == [MARKER, "B.txt", "metrics.json"]
    marker = json.loads((out / MARKER).read_text())
    assert marker["notebook"] == NB and marker["files"] == ["B.txt", "metrics.json"]
    # an empty folder and a path that does not exist are accepted too
    for d in (tmp_path / "empty", tmp_path / "new" / "deeper"):
        if d.name == "empty":
            d.mkdir()
        with run_folder(d, NB, base=repo) as r:
            (r.path / "x").write_text("1")
        assert sorted(os.listdir(d)) == [MARKER, "x"]


def test_previous_run_of_another_notebook_is_refused(tmp_path, repo):
    out = tmp_path / "o" / "05"
    with run_folder(out, NB, base=repo) as r:
        (r.path / "metrics.json").write_text("{}")
    before = _snapshot(out)
    with pytest.raises(
        ConfigError, match=r"^out_dir: .* holds a run of notebook '05_eval_kitti', not of '03_train_ddpm'"
    ):
        run_folder(out, "03_train_ddpm", base=repo)
    assert _snapshot(out) == before


def _legacy_05(out: Path) -> None:
    """What notebook 05 of an earlier version left (no marker)."""
    (out / "trajectories").mkdir(parents=True)
    metrics = {"table": [], "files": {}, "per_pair": [], "dataset": {"seq": "09"}}
    (out / "metrics.json").write_text(json.dumps(metrics))
    for rel in ("trajectories/gt.kitti.txt", "table1_kitti.md", "table1_kitti.csv", "trajectories.png"):
        (out / rel).write_text(rel)


def test_unmarked_run_of_an_earlier_version(tmp_path, repo):
    out = tmp_path / "05_eval_kitti"
    _legacy_05(out)
    before = _snapshot(out)
    with pytest.raises(ConfigError, match="not a previous run of 06_eval_tartanair"):
        run_folder(out, "06_eval_tartanair", base=repo)  # another notebook's keys
    (out / "README.md").write_text("mine")  # a suffix a run writes, but in a folder of foreign files?
    (out / ".hidden").write_text("mine")
    with pytest.raises(ConfigError, match=r"holds files that are not a previous run of 05_eval_kitti \(\.hidden"):
        run_folder(out, NB, base=repo)
    assert _snapshot(out) == before | {"README.md": b"mine", ".hidden": b"mine"}
    (out / ".hidden").unlink()
    (out / "README.md").unlink()
    with run_folder(out, NB, base=repo) as r:  # exactly what an earlier run wrote: replaced
        (r.path / "metrics.json").write_text("{}")
    assert sorted(os.listdir(out)) == [MARKER, "metrics.json"]


def test_out_dir_changed_during_the_run_is_refused_at_commit(tmp_path, repo):
    out = tmp_path / "05"
    r = run_folder(out, NB, base=repo)
    (r.path / "metrics.json").write_text("{}")
    out.mkdir()
    (out / "dropped_in.txt").write_text("mine")
    with pytest.raises(ConfigError, match=r"^out_dir: .*dropped_in\.txt.*this run's outputs are kept in"):
        r.commit()
    assert (out / "dropped_in.txt").read_text() == "mine" and (r.path / "metrics.json").is_file()


@pytest.mark.parametrize(
    "given,says",
    [
        ("/", "names a folder, not a file"),
        ("tables/", "names a folder, not a file"),
        (".", "names a folder, not a file"),
        ("EXISTING", "is an existing folder"),
        ("INSIDE_A_FILE", "which is a file, not a folder"),
        ("OUT_DIR", "is out_dir or a folder above it"),
    ],
)
def test_table_out_that_names_a_folder_is_one_clear_line(tmp_path, repo, given, says):
    (tmp_path / "existing").mkdir()
    (tmp_path / "existing" / "kept.md").write_text("mine")
    (tmp_path / "a_file").write_text("mine")
    named = {"EXISTING": tmp_path / "existing", "INSIDE_A_FILE": tmp_path / "a_file" / "t", "OUT_DIR": tmp_path / "05"}
    given = str(named.get(given, given))
    r = run_folder(tmp_path / "05", NB, base=repo)
    with pytest.raises(ConfigError) as exc:
        r.place(given, "table_out")
    msg = str(exc.value)
    assert msg.startswith("table_out: ") and says in msg and "file prefix such as" in msg and "\n" not in msg, msg
    assert (tmp_path / "existing" / "kept.md").read_text() == "mine" and (tmp_path / "a_file").read_text() == "mine"
    r.abort()


def test_table_out_never_overwrites_a_file_no_run_wrote(tmp_path, repo):
    ext = tmp_path / "ext"
    ext.mkdir()
    (ext / "README.md").write_text("mine")
    r = run_folder(tmp_path / "05", NB, base=repo)
    with pytest.raises(ConfigError, match=r"^table_out: .*README\.md exists and no run of this suite wrote it"):
        r.place(ext / "README", "table_out")
    r.abort()
    assert (ext / "README.md").read_text() == "mine"


def test_two_runs_sharing_a_table_out_is_detected(tmp_path, repo):
    ext = tmp_path / "shared" / "table1_kitti"
    for tag in ("A", "B"):
        r = run_folder(tmp_path / tag, NB, base=repo)
        t = r.place(ext, "table_out")
        t.parent.mkdir(parents=True)
        for s in (".csv", ".md", ".tex"):
            t.with_suffix(s).write_text(tag)
        (r.path / "metrics.json").write_text(json.dumps({"files": {".md": str(r.final_path(t.with_suffix(".md")))}}))
        r.commit()
    assert (tmp_path / "shared" / "table1_kitti.md").read_text() == "B"
    # run A's metrics.json names its own copy, inside its out_dir, and the hash of the one it published
    m = json.loads((tmp_path / "A" / "metrics.json").read_text())
    assert Path(m["files"][".md"]).read_text() == "A"
    recorded = m["published"]["table_out"][str(ext.with_suffix(".md"))]
    status = published_files(tmp_path / "A")
    assert status[str(ext.with_suffix(".md"))][0] == recorded != status[str(ext.with_suffix(".md"))][1]
    assert all(rec == cur for rec, cur in published_files(tmp_path / "B").values())


def test_symlink_to_a_previous_run_replaces_the_run_and_keeps_the_link(tmp_path, repo):
    target, link = tmp_path / "disk" / "05", tmp_path / "05_link"
    with run_folder(target, NB, base=repo) as r:
        (r.path / "A.txt").write_text("A")
    link.symlink_to(target, target_is_directory=True)
    with run_folder(link, NB, base=repo) as r:
        assert r.final == target
        (r.path / "B.txt").write_text("B")
    assert link.is_symlink() and sorted(os.listdir(link)) == [MARKER, "B.txt"]
