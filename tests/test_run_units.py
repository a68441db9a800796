"""A notebook run's outputs are one unit (``epidiff.io.run_folders.run_folder``).

Runs killed with SIGKILL at several points leave ``out_dir`` holding either the complete previous
run or the complete new one, never a mix; leftovers of killed runs are removed at the next start;
checkpoints are written beside the run folder, so a training killed mid-run leaves ``out_dir`` as
it was and its ``.last.pt`` for ``resume``; a table outside ``out_dir`` is copied out after the
swap, and a copy cut short is detected by its recorded hash; runs with different ``out_dir`` never
touch each other; a rerun with fewer rows leaves no old trajectory file; a killed
``scripts/reproduce.py`` step is not skipped next time. One real notebook 05 run is killed too.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from epidiff.io import published_files, recover_run_folders, run_folder
from epidiff.io.atomic_files import pid_alive
from epidiff.io.run_checks import MARKER

ROOT = Path(__file__).resolve().parents[1]
IO_DIR = ROOT / "src" / "epidiff" / "io"

# A child run: loads atomic_files.py, run_checks.py and run_folders.py alone (fast start), writes
# `n` row files and a manifest through a run folder, optionally a checkpoint beside it (train_path,
# adopt) and a table outside it (place), then commits; it stops at `pause` (prints "paused" and
# sleeps) so that the test can SIGKILL it exactly there.
CHILD = r"""
import importlib, json, os, sys, time, types
from pathlib import Path
pkg = types.ModuleType("io_child")  # a package of the three files alone: not epidiff.io's imports
pkg.__path__ = [sys.argv[1]]
sys.modules["io_child"] = pkg
af = importlib.import_module("io_child.atomic_files")
rf = importlib.import_module("io_child.run_folders")
cfg = json.loads(sys.argv[2])
out, tag, pause = Path(cfg["out"]), cfg["tag"], cfg.get("pause")

def step(name):
    print("step", name, flush=True)
    if name == pause:
        print("paused", flush=True)
        time.sleep(600)
    time.sleep(cfg.get("delay", 0))

if cfg.get("fallback"):  # no renameat2: the two-rename commit
    rf._exchange = lambda a, b: False
_rename, _rmtree, _copy, n_ren, n_pub = os.rename, rf._rmtree, rf._copy_atomic, [0], [0]
def rename(a, b):
    _rename(a, b)
    n_ren[0] += 1
    step(f"rename{n_ren[0]}")
def rmtree(p):
    step("swapped")
    _rmtree(p)
def copy(a, b):
    _copy(a, b)
    n_pub[0] += 1
    step(f"published{n_pub[0]}")
os.rename, rf._rmtree, rf._copy_atomic = rename, rmtree, copy

for k in range(cfg.get("runs", 1)):
    run = rf.run_folder(out, "05_eval", base=cfg.get("base"))
    step("started")
    table = run.place(cfg["table"], "table_out", suffixes=(".md", ".csv")) if cfg.get("table") else None
    files = []
    for i in range(cfg["n"]):
        p = run.path / "rows" / f"{tag}_row{i}.txt"
        p.parent.mkdir(exist_ok=True)
        with af.atomic_write(p) as fh:
            fh.write(tag)
        files.append(f"rows/{p.name}")
        step(f"row{i}")
    if cfg.get("ckpt"):
        ckpt = run.train_path(out / "model.pt", resume=True)
        for c in (ckpt, ckpt.with_name("model.last.pt")):
            with af.atomic_write(c) as fh:
                fh.write(tag)
        step("ckpt")
        files.append(str(run.adopt(ckpt, out / "model.pt").relative_to(run.path)))
    if table is not None:
        table.parent.mkdir(parents=True, exist_ok=True)
        for s in (".md", ".csv"):
            with af.atomic_write(table.with_suffix(s)) as fh:
                fh.write(tag)
            files.append(str(table.with_suffix(s).relative_to(run.path)))
        step("table")
    af.atomic_save_json(run.path / "manifest.json", {"tag": tag, "files": files})
    step("manifest")
    run.commit()
    step("committed")
"""


def _start(out: Path, tag: str, n: int, **kw) -> subprocess.Popen:
    cfg = dict(out=str(out), tag=tag, n=n, **kw)
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, str(IO_DIR), json.dumps(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _run(out: Path, tag: str, n: int, **kw) -> None:
    proc = _start(out, tag, n, **kw)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err


def _sigkill_when_paused(proc: subprocess.Popen, what: str) -> None:
    """SIGKILL a child when it prints ``paused`` (fail naming ``what`` if it never does); reaped,
    so its pid is dead for the next start."""
    try:
        for line in proc.stdout:
            if line.strip() == "paused":
                break
        else:
            pytest.fail(f"child never reached {what}: {proc.stderr.read()[-3000:]}")
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=30)


def _kill_at(out: Path, tag: str, n: int, pause: str, **kw) -> None:
    """Start a run and SIGKILL it when it reaches ``pause``."""
    _sigkill_when_paused(_start(out, tag, n, pause=pause, **kw), repr(pause))


def _unit(out: Path) -> str | None:
    """The tag of the one complete run ``out`` holds (None: no folder); fails on any mix."""
    if not out.exists():
        return None
    m = json.loads((out / "manifest.json").read_text())
    on_disk = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}
    assert on_disk == set(m["files"]) | {"manifest.json", MARKER}, (m, on_disk)
    assert set(json.loads((out / MARKER).read_text())["files"]) == on_disk - {MARKER}
    for f in m["files"]:
        assert (out / f).read_text() == m["tag"], f
    return m["tag"]


def _leftovers(out: Path) -> list[str]:
    """Temporary and old folders of ``out`` (its ``.resume`` folder is no leftover)."""
    return sorted(
        p.name for p in out.parent.iterdir() if p.name.startswith(out.name + ".") and p.name != out.name + ".resume"
    )


# killed before the swap: the previous run stays; killed after it: the new one is there
@pytest.mark.parametrize(
    "pause,fallback,expect",
    [
        ("started", False, "A"),
        ("row0", False, "A"),
        ("row1", False, "A"),
        ("manifest", False, "A"),
        ("swapped", False, "B"),  # exchanged, the old folder not yet deleted
        ("manifest", True, "A"),
        ("rename2", True, "B"),
        ("rename1", True, "B"),  # out_dir renamed aside, the new one not yet in: the next start finishes it
    ],
)
def test_killed_run_leaves_previous_or_new_run_whole(tmp_path, pause, fallback, expect):
    out = tmp_path / "05_eval"
    _run(out, "A", 4)
    assert _unit(out) == "A" and _leftovers(out) == []
    _kill_at(out, "B", 2, pause, fallback=fallback)
    if pause != "rename1":
        assert _unit(out) == expect
    assert _leftovers(out), "a killed run leaves its temporary folder (removed at the next start)"
    removed = recover_run_folders(out)
    assert removed and _leftovers(out) == []
    assert _unit(out) == expect
    # the next complete run replaces everything: no file of A or B survives
    _run(out, "C", 1)
    assert _unit(out) == "C" and not list(out.rglob("A_*")) and not list(out.rglob("B_*"))


def test_never_committed_first_run_leaves_no_out_dir(tmp_path):
    out = tmp_path / "run"
    _kill_at(out, "A", 3, "row2")
    assert not out.exists() and _leftovers(out)
    r = run_folder(out, "05_eval")  # the next start cleans up
    assert _leftovers(out) == [r.path.name]
    r.abort()
    assert _leftovers(out) == [] and not out.exists()


def test_checkpoints_are_written_beside_the_run_and_adopted_into_it(tmp_path):
    out = tmp_path / "02_train"
    _run(out, "A", 3, ckpt=True)
    assert _unit(out) == "A" and (out / "model.pt").read_text() == "A"
    assert not (out / "model.last.pt").exists(), "the .last.pt lives beside the run, not in out_dir"
    assert (tmp_path / "02_train.resume" / "model.last.pt").read_text() == "A"
    before = _snapshot(out)
    _kill_at(out, "B", 2, "ckpt", ckpt=True)  # trained (checkpoints B written), not committed
    assert _snapshot(out) == before, "a killed run leaves out_dir exactly as it was"
    assert (tmp_path / "02_train.resume" / "model.last.pt").read_text() == "B", "resume must find it"
    r = run_folder(out, "05_eval")  # the resumed run starts
    ckpt = r.train_path(out / "model.pt", resume=True)
    assert ckpt == tmp_path / "02_train.resume" / "model.pt" and ckpt.read_text() == "B"
    assert r.adopt(ckpt, out / "model.pt") == r.path / "model.pt"
    r.commit()
    assert sorted(os.listdir(out)) == [MARKER, "model.pt"] and (out / "model.pt").read_text() == "B"
    # a fresh start (resume false) removes the earlier checkpoints beside the run
    r = run_folder(out, "05_eval")
    assert not r.train_path(out / "model.pt", resume=False).exists()
    assert not (tmp_path / "02_train.resume" / "model.last.pt").exists()
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        r.adopt(tmp_path / "02_train.resume" / "model.pt", out / "model.pt")
    r.abort()


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize(
    "pause,expect",
    [
        ("table", "A"),  # tables written in the run folder, before the swap
        ("manifest", "A"),
        ("swapped", "B"),  # swapped in, nothing published yet
        ("published1", "B"),  # one of the two tables copied out
    ],
)
def test_table_out_outside_out_dir_is_published_after_the_swap(tmp_path, pause, expect):
    out, ext = tmp_path / "05_eval", tmp_path / "tables" / "t1"
    _run(out, "A", 1, table=str(ext))
    assert _unit(out) == "A" and ext.with_suffix(".md").read_text() == "A"
    _kill_at(out, "B", 1, pause, table=str(ext))
    assert _unit(out) == expect, "out_dir holds one whole run, its own copy of the tables included"
    status = published_files(out)
    assert sorted(status) == [str(ext.with_suffix(".csv")), str(ext.with_suffix(".md"))]
    stale = sorted(Path(p).suffix for p, (rec, cur) in status.items() if rec != cur)
    if expect == "A":  # nothing outside out_dir was written before the swap
        assert stale == [] and ext.with_suffix(".csv").read_text() == "A"
    else:  # every published file is either the run's or detectably not
        assert stale == ([".csv", ".md"] if pause == "swapped" else [".md"])
    recover_run_folders(out)
    _run(out, "C", 1, table=str(ext))  # a copy cut short never blocks the next run
    assert _unit(out) == "C" and all(rec == cur for rec, cur in published_files(out).values())
    assert ext.with_suffix(".csv").read_text() == "C" and ext.with_suffix(".md").read_text() == "C"


def _train_unit(out: Path, epochs: int, resume: bool, pause: int | None = None) -> dict:
    """Notebook 03's run at library level: train (the toy task) beside the run folder and adopt
    the best checkpoint (epidiff.train.stage_runs.train_stage), write metrics.json, commit; with
    ``pause``, stop after that epoch."""
    from epidiff.io import atomic_save_json
    from epidiff.train.stage_runs import train_stage
    from toy_task import ToyRegressionTask

    run = run_folder(out, "03_train_ddpm")
    task = ToyRegressionTask({"n_train": 32, "n_val": 8})

    def on_epoch_end(epoch: int, last: Path) -> None:
        print("epoch", epoch, flush=True)
        if epoch == pause:
            print("paused", flush=True)
            time.sleep(600)

    task.on_epoch_end = on_epoch_end
    train = {"epochs": epochs, "batch_size": 8, "lr": 1e-2, "ckpt_out": str(out / "ddpm.pt"), "resume": resume}
    stage = train_stage(run, task, train, seed=0, device="cpu", progress=False, log_every=100)
    metrics = {"history": stage.result.history, "checkpoint": str(stage.checkpoint)}
    atomic_save_json(run.path / "metrics.json", {**metrics, "stage": stage.to_json()})
    run.commit()
    return metrics


TRAIN_CHILD = r"""
import json, sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from test_run_units import _train_unit
cfg = json.loads(sys.argv[2])
_train_unit(Path(cfg["out"]), cfg["epochs"], cfg["resume"], cfg["pause"])
"""


def test_training_killed_mid_run_leaves_out_dir_exactly_as_it_was(tmp_path):
    from epidiff.train.checkpoint import load_checkpoint

    out = tmp_path / "03_train_ddpm"
    first = _train_unit(out, 2, resume=False)  # the previous, complete run
    assert Path(first["checkpoint"]) == out / "ddpm.pt" and not (out / "ddpm.last.pt").exists()
    before = _snapshot(out)
    cfg = json.dumps({"out": str(out), "epochs": 4, "resume": False, "pause": 2})
    proc = subprocess.Popen(
        [sys.executable, "-c", TRAIN_CHILD, str(Path(__file__).parent), cfg],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    _sigkill_when_paused(proc, "the end of epoch 2")
    assert _snapshot(out) == before, "out_dir must hold exactly the previous run"
    last = tmp_path / "03_train_ddpm.resume" / "ddpm.last.pt"
    assert load_checkpoint(last)["epoch"] == 2, "the killed run's .last.pt waits beside out_dir"
    resumed = _train_unit(out, 4, resume=True)
    assert [h["epoch"] for h in resumed["history"]] == [1, 2, 3, 4]
    assert sorted(os.listdir(out)) == [MARKER, "ddpm.pt", "metrics.json"] and _leftovers(out) == []
    best = min(resumed["history"], key=lambda h: h["val_total"])["epoch"]
    assert load_checkpoint(out / "ddpm.pt")["epoch"] == best, "the run's best checkpoint, over all 4 epochs"


def test_dead_processes_atomic_temporaries_are_removed_live_ones_kept(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / f".model.pt.{dead.pid}.0123abcd.tmp").write_text("half")
        (out / f".model.pt.{live.pid}.0123abcd.tmp").write_text("half")
        (tmp_path / f"o.tmp-{live.pid}-0123abcd").mkdir()  # a concurrent run's folder
        (tmp_path / f"o.tmp-{dead.pid}-0123abcd").mkdir()  # a killed run's folder
        (tmp_path / f"other.tmp-{dead.pid}-0123abcd").mkdir()  # another out_dir's: not looked at
        recover_run_folders(out)
        assert sorted(p.name for p in out.iterdir()) == [f".model.pt.{live.pid}.0123abcd.tmp"]
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            ["o", f"o.tmp-{live.pid}-0123abcd", f"other.tmp-{dead.pid}-0123abcd"]
        )
    finally:
        live.kill()
        live.wait()


def test_two_runs_at_once_with_different_out_dirs_never_touch_each_other(tmp_path):
    # names that share a prefix: "run" must never take "run2"'s (or "run.x"'s) folders for its own
    a, b = tmp_path / "run", tmp_path / "run2"
    pa = _start(a, "A", 4, runs=4, delay=0.02)
    pb = _start(b, "B", 3, runs=4, delay=0.02)
    for p in (pa, pb):
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    assert _unit(a) == "A" and _unit(b) == "B"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "run2"]


def test_recorded_paths_name_the_final_folder(tmp_path):
    out = tmp_path / "05"
    r = run_folder(out, "05_eval")
    assert r.redirect(out / "table1_kitti") == r.path / "table1_kitti"
    assert r.redirect(tmp_path / "elsewhere" / "t") == tmp_path / "elsewhere" / "t"
    assert r.final_path(r.path / "trajectories" / "gt.kitti.txt") == out / "trajectories" / "gt.kitti.txt"
    with r:
        (r.path / "x").write_text("1")
    assert (out / "x").read_text() == "1" and _leftovers(out) == []
    with pytest.raises(RuntimeError), run_folder(out, "05_eval") as r2:
        (r2.path / "y").write_text("2")
        raise RuntimeError("cell failed")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "x"] and _leftovers(out) == []


@pytest.fixture(scope="module")
def kitti_source(tmp_path_factory) -> tuple[Path, str]:
    """A KITTI-layout sequence of this module's own (4 rendered frames), so the real notebook runs
    here read no other test's outputs (the ci profile's rendering may be rewritten meanwhile)."""
    from epidiff.config import from_dict
    from epidiff.data.render import RenderConfig, render_kitti_layout

    root = tmp_path_factory.mktemp("kitti_source") / "kitti"
    cfg = from_dict(RenderConfig, height=160, width=512, n_frames=4, texture_size=128)
    render_kitti_layout(root, ["09"], cfg, progress=False)
    return root, "09"


def test_rerun_with_fewer_rows_leaves_no_old_trajectory_files(kitti_source, tmp_path):
    from epidiff.data.depth import DepthProvider
    from epidiff.data.kitti import load_kitti_sequence
    from epidiff.eval.parts import PartsConfig
    from epidiff.eval.pipeline import EvalConfig
    from epidiff.eval.report import run_evaluation
    from epidiff.resources import PAPER_TABLES_CSV

    root, seq = kitti_source
    sequence = load_kitti_sequence(root, seq).subset(0, 3)
    out = tmp_path / "05_eval_kitti"

    def evaluate(methods: str) -> dict:
        run = run_folder(out, "05_eval_kitti")
        res = run_evaluation(
            sequence,
            "I",
            methods,
            PartsConfig(),
            EvalConfig(scale="oracle", repeats=1),
            DepthProvider(sequence, "auto"),
            run.path,
            PAPER_TABLES_CSV,
            run.path / "table1_kitti",
            caption="t",
            dataset_info={},
            final_dir=run.final,
        )
        run.commit()
        return res

    evaluate("SIFT + RANSAC;SIFT + MAGSAC++")
    assert (out / "trajectories" / "sift__ransac.kitti.txt").is_file()
    evaluate("SIFT + MAGSAC++")
    traj = sorted(p.name for p in (out / "trajectories").iterdir())
    assert traj == ["gt.kitti.txt", "gt.tum.txt", "sift__magsacpp.kitti.txt", "sift__magsacpp.tum.txt"]
    m = json.loads((out / "metrics.json").read_text())
    assert [r["method"] for r in m["table"]] == ["SIFT + MAGSAC++"]
    for suffix, p in m["files"].items():  # the final location, not the temporary folder
        assert Path(p) == out / f"table1_kitti{suffix}" and Path(p).is_file()
    assert _leftovers(out) == []


def test_notebook_07_copies_the_tables_into_figures_dir(tmp_path):
    from epidiff.plotting.report import copy_tables

    src = tmp_path / "05"
    src.mkdir()
    files = {}
    for s in (".csv", ".md", ".tex"):
        (src / f"t{s}").write_text(s)
        files[s] = str(src / f"t{s}")
    figs = tmp_path / "figures"
    got = copy_tables({"05": {"files": files}, "06": None}, figs)
    assert got["06"] == [] and sorted(p.name for p in got["05"]) == [
        "table1_kitti.csv",
        "table1_kitti.md",
        "table1_kitti.tex",
    ]
    assert (figs / "table1_kitti.md").read_text() == ".md"


def _descendant_pids(pid: int) -> set[int]:
    kids = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.add(int(stat.parent.name))
    return kids | {g for k in kids for g in _descendant_pids(k)}


def _wait_reaped(pid: int | None) -> None:
    """Wait (up to 10 s) until a killed kernel, reparented to init, is reaped."""
    for _ in range(200):
        if pid is None or not pid_alive(pid):
            return
        time.sleep(0.05)


def _kill_kernel(proc: subprocess.Popen, kernel: int) -> None:
    """SIGKILL the notebook kernel ``kernel``, checked to be a process of this test's run ``proc``."""
    assert kernel in _descendant_pids(proc.pid), "the run folder's pid is not this test's kernel"
    os.kill(kernel, signal.SIGKILL)


def _end_run(proc: subprocess.Popen, kernel: int | None) -> None:
    """Stop the run ``proc`` and wait until its killed kernel is reaped."""
    proc.kill()
    proc.wait(timeout=60)
    _wait_reaped(kernel)


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find the notebook's kernel")
def test_real_notebook_05_killed_midway_keeps_previous_run(kitti_source, tmp_path):
    """Notebook 05 (SIFT + MAGSAC++, 4 frames) killed after writing its metrics.json, before its commit."""
    root, seq = kitti_source
    out = tmp_path / "05_eval_kitti"
    (out / "trajectories").mkdir(parents=True)  # the previous, complete run
    for name in ("gt.kitti.txt", "old_row.kitti.txt"):
        (out / "trajectories" / name).write_text("previous\n")
    (out / "table1_kitti.md").write_text("previous\n")
    (out / "metrics.json").write_text(
        json.dumps({"table": [{"method": "old row"}], "files": {".md": str(out / "table1_kitti.md")}})
    )
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    (out / MARKER).write_text(json.dumps({"notebook": "05_eval_kitti", "files": files, "published": {}}))
    before = {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    params = [
        "-p",
        "out_dir",
        str(out),
        "-p",
        "kitti_root",
        str(root),
        "-p",
        "seq",
        seq,
        "-p",
        "methods",
        "SIFT + MAGSAC++",
        "-p",
        "n_frames",
        "4",
        "-p",
        "scale",
        "oracle",
        "-p",
        "repeats",
        "1",
        "-p",
        "depth_cache",
        str(tmp_path / "cache"),
    ]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "papermill",
            str(ROOT / "notebooks" / "05_eval_kitti.ipynb"),
            str(tmp_path / "05.ipynb"),
            "--cwd",
            str(ROOT),
            *params,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    kernel = None
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and proc.poll() is None:
            tmps = [p for p in tmp_path.glob("05_eval_kitti.tmp-*") if (p / "metrics.json").is_file()]
            if tmps:
                kernel = int(tmps[0].name.split("-")[1])
                break
            time.sleep(0.05)
        assert kernel is not None, f"the notebook never wrote its metrics.json: {proc.stderr.read()[-3000:]}"
        _kill_kernel(proc, kernel)
    finally:
        _end_run(proc, kernel)
    after = {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before, "out_dir must still hold exactly the previous run"
    assert _leftovers(out), "the killed run's temporary folder (removed at the next start)"
    recover_run_folders(out)
    assert _leftovers(out) == []


def _load_reproduce():
    from helpers import load_script

    return load_script("reproduce", "reproduce_under_test")


def test_killed_reproduce_step_is_rerun_with_every_later_step(tmp_path, monkeypatch):
    mod = _load_reproduce()
    (tmp_path / "notebooks").mkdir()
    (tmp_path / "params" / "p").mkdir(parents=True)
    for name in ("01_a", "02_b", "03_c"):
        (tmp_path / "notebooks" / f"{name}.ipynb").write_text(name)
    stamps = tmp_path / "outputs" / "p" / "executed"
    calls, kill_at = [], []

    def execute_notebook(nb, out, **kw):
        name = Path(nb).stem
        # the step's stamp and those after it are gone before it runs
        assert not [p.name for p in stamps.glob("*.done") if p.stem >= name], name
        calls.append(name[:2])
        if name[:2] in kill_at:
            raise KeyboardInterrupt  # what a kill leaves: the step never finishes

    monkeypatch.setattr(mod, "ROOT", tmp_path)
    monkeypatch.setattr(
        mod,
        "pm",
        SimpleNamespace(execute_notebook=execute_notebook, PapermillExecutionError=mod.pm.PapermillExecutionError),
    )
    assert mod.main(["--profile", "p"]) == 0 and calls == ["01", "02", "03"]
    calls.clear()
    assert mod.main(["--profile", "p"]) == 0 and calls == []  # unchanged: skipped
    kill_at.append("02")
    with pytest.raises(KeyboardInterrupt):
        mod.main(["--profile", "p", "--only", "02", "--force"])
    assert sorted(p.stem for p in stamps.glob("*.done")) == ["01_a"]
    kill_at.clear()
    calls.clear()
    assert mod.main(["--profile", "p", "--only", "03"]) == 0 and calls == ["03"]  # 03's stamp went with 02's
    calls.clear()
    assert mod.main(["--profile", "p"]) == 0 and calls == ["02", "03"]  # the killed step is not skipped
    calls.clear()
    assert mod.main(["--profile", "p"]) == 0 and calls == []


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find the notebook's kernel")
def test_real_notebook_03_killed_mid_training_keeps_previous_run(tmp_path):
    """Notebook 03 itself (the ci profile's settings on a rendering of its own) killed after its
    first training epoch: out_dir still holds the previous run byte for byte, and the killed run's
    last checkpoint waits beside it, in ``<out_dir>.resume/``, for ``resume``."""
    import yaml

    from epidiff.config import from_dict
    from epidiff.data.render import RenderConfig, render_kitti_layout

    root = tmp_path / "data"
    cfg = from_dict(RenderConfig, height=160, width=512, n_frames=5, texture_size=128)
    render_kitti_layout(root / "kitti", ["00", "10"], cfg, progress=False)
    out = tmp_path / "03_train_ddpm"
    out.mkdir()  # the previous, complete run
    (out / "ddpm.pt").write_bytes(b"previous weights")
    (out / "metrics.json").write_text(json.dumps({"history": [], "checkpoint": str(out / "ddpm.pt")}))
    (out / MARKER).write_text(
        json.dumps({"notebook": "03_train_ddpm", "files": ["ddpm.pt", "metrics.json"], "published": {}})
    )
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    params = yaml.safe_load((ROOT / "params" / "ci" / "03.yaml").read_text())
    params.update(out_dir=str(out), eval_root=str(root / "kitti"), other_matchers="")
    params["train"].update(epochs=50, max_steps_per_epoch=1, ckpt_out=str(out / "ddpm.pt"))
    params["task"].update(root=str(root), match_cache=str(tmp_path / "matches"), max_pairs=8)
    (tmp_path / "03.yaml").write_text(yaml.safe_dump(params))
    nb = ROOT / "notebooks" / "03_train_ddpm.ipynb"
    cmd = [sys.executable, "-m", "papermill", str(nb), str(tmp_path / "03.ipynb"), "--cwd", str(ROOT)]
    proc = subprocess.Popen(cmd + ["-f", str(tmp_path / "03.yaml")], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    last = tmp_path / "03_train_ddpm.resume" / "ddpm.last.pt"
    kernel = None
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and proc.poll() is None and not last.is_file():
            time.sleep(0.05)
        assert last.is_file(), f"training never finished an epoch: {proc.stderr.read()[-3000:]!r}"
        tmps = list(tmp_path.glob("03_train_ddpm.tmp-*"))
        assert len(tmps) == 1, tmps
        kernel = int(tmps[0].name.split("-")[1])
        _kill_kernel(proc, kernel)
    finally:
        _end_run(proc, kernel)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before, "out_dir must hold exactly the previous run"
    assert last.is_file(), "the killed run's last checkpoint, for resume"
