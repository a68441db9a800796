"""epidiff.train: a run SIGKILLed mid-training and resumed ends exactly like an uninterrupted one;
checkpoints are atomic and strictly validated."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

import toy_task  # noqa: F401  (registers the "toy" task)

from epidiff.config import from_dict
from epidiff.errors import CheckpointError, ConfigError
from epidiff.train import (
    TrainConfig,
    history_without_timing,
    load_checkpoint,
    load_model_from_checkpoint,
    make_task,
    resolve_device,
    train,
)
from epidiff.train import checkpoint as ck

# dropout > 0 makes the result depend on the restored torch RNG state, 40 / 8 = 5 steps per epoch
TASK = {"n_train": 40, "n_val": 12, "hidden": 8, "dropout": 0.2, "data_seed": 1}
# the cosine schedule: resuming must continue it (the lr is a function of the epoch)
TRAIN = {
    "epochs": 3,
    "batch_size": 8,
    "lr": 0.01,
    "lr_schedule": "cosine",
    "weight_decay": 0.01,
    "grad_clip": 1.0,
    "seed": 7,
}


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    # tests/ on the path: `--import toy_crash` (the crashing toy task lives with the tests)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(Path(__file__).parent), env.get("PYTHONPATH")) if p)
    return env


def _run(ckpt_out: Path, **overrides) -> object:
    cfg = from_dict(TrainConfig, TRAIN, ckpt_out=str(ckpt_out), **overrides)
    return train(make_task("toy", TASK), cfg, progress=False)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One uninterrupted 3-epoch run (module-wide: the checkpoint tests reuse its files)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = tmp_path_factory.mktemp("full") / "toy.pt"
        return _run(out)
    finally:
        torch.set_num_threads(n)


def test_sigkill_then_resume_equals_uninterrupted(trained, tmp_path, one_thread):
    params = tmp_path / "p.yaml"
    params.write_text(yaml.safe_dump({"train": TRAIN, "task": TASK}))
    out = tmp_path / "run" / "toy.pt"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "epidiff.train",
            "toy_crash",
            "--import",
            "toy_crash",
            "--params",
            str(params),
            "--no-progress",
            "--set",
            f"train.ckpt_out={out}",
            "--set",
            "task.die_after_epoch=1",
        ],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    killed = load_checkpoint(out.with_name("toy.last.pt"))
    assert killed["epoch"] == 1 and len(killed["history"]) == 1
    assert killed["task"] == "toy" and "die_after_epoch" not in killed["task_params"]

    res = _run(out, resume=True)
    full_last = load_checkpoint(trained.last_path)
    res_last = load_checkpoint(res.last_path)
    assert res_last["epoch"] == 3 and res_last["global_step"] == full_last["global_step"] == 15
    for k, v in full_last["model"].items():
        assert torch.equal(v, res_last["model"][k]), k
    for a, b in zip(full_last["optimizer"]["state"].values(), res_last["optimizer"]["state"].values()):
        assert torch.equal(a["exp_avg"], b["exp_avg"]) and torch.equal(a["exp_avg_sq"], b["exp_avg_sq"])
    assert history_without_timing(res.history) == history_without_timing(trained.history)
    assert res.best_val == trained.best_val and res.best_epoch == trained.best_epoch
    # epoch 1 came from the killed run's checkpoint, not from training it again
    assert res.history[0]["seconds"] == killed["history"][0]["seconds"]
    # the training really learnt: validation loss fell
    assert trained.history[-1]["val_total"] < trained.history[0]["val_total"]
    # resuming a finished run trains nothing and returns the stored result
    again = _run(out, resume=True)
    assert again.history == res.history and load_checkpoint(out.with_name("toy.last.pt"))["global_step"] == 15
    # no temporary files left by the kill or the resumed run
    assert sorted(p.name for p in out.parent.iterdir()) == ["toy.last.pt", "toy.pt"]


def test_cosine_learning_rate_per_epoch(trained):
    import math

    from epidiff.train import epoch_lr

    # Loshchilov & Hutter 2017 without restarts: lr (r + (1 - r) (1 + cos(pi (e - 1) / E)) / 2), r = 0.01
    expected = [0.01 * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * (e - 1) / 3))) for e in (1, 2, 3)]
    assert [r["lr"] for r in trained.history] == pytest.approx(expected, rel=1e-12)
    assert expected[0] == pytest.approx(0.01) and expected[2] == pytest.approx(0.01 * (0.01 + 0.99 * 0.25))
    assert epoch_lr(TrainConfig(lr=1e-3, epochs=5), 5) == 1e-3  # constant by default
    with pytest.raises(ConfigError, match="lr_schedule"):
        TrainConfig(lr_schedule="step")
    with pytest.raises(ConfigError, match="lr_final_ratio"):
        TrainConfig(lr_final_ratio=2.0)


def test_resume_reads_fields_added_later_as_their_defaults(tmp_path, one_thread):
    """A checkpoint written before a TrainConfig field existed ran at that field's default."""
    out = tmp_path / "toy.pt"
    _run(out, epochs=1, lr_schedule="constant")
    last = out.with_name("toy.last.pt")
    ck_ = load_checkpoint(last)
    old = {k: v for k, v in ck_.items() if k not in ("format", "format_version", "epidiff_version", "torch_version")}
    old["train_config"] = {k: v for k, v in ck_["train_config"].items() if k not in ("lr_schedule", "lr_final_ratio")}
    ck.save_checkpoint(last, old)
    assert _run(out, epochs=1, lr_schedule="constant", resume=True).best_epoch == 1  # resumes (finished)
    with pytest.raises(CheckpointError, match="lr_schedule"):
        _run(out, epochs=1, lr_schedule="cosine", resume=True)


def test_checkpoint_provenance(trained):
    c = load_checkpoint(trained.best_path)
    assert c["epoch"] == trained.best_epoch and c["best_val"] == trained.best_val
    assert c["train_config"]["batch_size"] == 8 and c["task_params"]["n_train"] == 40
    assert c["data"]["n_train"] == 40 and len(c["data"]["sha256"]) == 64
    assert c["torch_version"] == torch.__version__ and c["world_size"] == 1
    assert c["git_commit"] == "unknown" or len(c["git_commit"]) == 40
    assert len(c["rng"]) == 1 and {"torch", "numpy", "python", "cuda"} <= set(c["rng"][0])


def test_load_model_for_inference(trained):
    model = load_model_from_checkpoint(trained.best_path)
    assert not model.training
    task = make_task("toy", TASK)
    x, y = task.collate([task.val_dataset()[i] for i in range(TASK["n_val"])])
    with torch.no_grad():
        mse = task.loss(model, [x, y])["total"].double().mean().item()
    # the stored best validation loss is the mean per-sample loss of exactly these weights
    assert mse == pytest.approx(trained.best_val, rel=1e-6)


def test_truncated_and_corrupt_checkpoints_raise(trained, tmp_path):
    data = trained.last_path.read_bytes()
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all" * 10)
    for bad in (trunc, garbage):
        with pytest.raises(CheckpointError, match=str(bad)):
            load_checkpoint(bad)
    incomplete = tmp_path / "incomplete.pt"
    c = load_checkpoint(trained.last_path)
    del c["optimizer"], c["rng"]
    torch.save(c, incomplete)
    with pytest.raises(CheckpointError, match=r"incomplete\.pt.*'optimizer'.*'rng'"):
        load_checkpoint(incomplete)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    # resuming from a truncated last checkpoint fails loudly instead of starting afresh
    out = tmp_path / "r" / "toy.pt"
    out.parent.mkdir()
    (out.parent / "toy.last.pt").write_bytes(data[:1000])
    with pytest.raises(CheckpointError, match="toy.last.pt"):
        _run(out, resume=True)


def test_resume_refuses_changed_settings(trained, tmp_path):
    out = tmp_path / "toy.pt"
    out.with_name("toy.last.pt").write_bytes(trained.last_path.read_bytes())
    with pytest.raises(CheckpointError, match=r"lr \(0\.01 -> 0\.02\)"):
        _run(out, resume=True, lr=0.02)


def test_failed_write_leaves_previous_file_and_no_temporary(trained, tmp_path, monkeypatch):
    target = tmp_path / "toy.pt"
    target.write_bytes(trained.best_path.read_bytes())
    before = target.read_bytes()
    stale = tmp_path / ".toy.pt.123.deadbeef.tmp"  # what a writer killed mid-write leaves
    stale.write_bytes(b"half")
    state = {
        k: v
        for k, v in load_checkpoint(trained.best_path).items()
        if k not in ("format", "format_version", "epidiff_version", "torch_version")
    }

    def broken_save(obj, fh, *a, **k):
        fh.write(b"partial bytes")
        raise OSError("disk full")

    monkeypatch.setattr(ck.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        ck.save_checkpoint(target, state)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [stale.name, "toy.pt"]
    assert ck.remove_stale_temporaries(target) == [stale]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["toy.pt"]


def test_config_errors(monkeypatch):
    with pytest.raises(ConfigError, match="unknown parameter"):
        from_dict(TrainConfig, {"epochs": 1, "learning_rate": 1e-3})
    with pytest.raises(ConfigError, match="batch_size"):
        TrainConfig(batch_size=0)
    assert TrainConfig(lr="1e-4").lr == 1e-4  # what yaml.safe_load makes of `lr: 1e-4`
    with pytest.raises(ConfigError, match="lr"):
        TrainConfig(lr="fast")
    with pytest.raises(ConfigError, match="device"):
        resolve_device("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="device"):
            resolve_device("cuda")
    task = make_task("toy", TASK)
    with pytest.raises(ConfigError, match="amp"):
        train(task, TrainConfig(ckpt_out="/nonexistent/x.pt", amp=True))
    monkeypatch.setenv("WORLD_SIZE", "3")
    with pytest.raises(ConfigError, match="batch_size=8.*WORLD_SIZE=3"):
        train(task, TrainConfig(ckpt_out="/nonexistent/x.pt"))


def test_cli_params_and_overrides(tmp_path):
    from epidiff.train.__main__ import apply_override, load_params

    p = tmp_path / "p.yaml"
    p.write_text("train:\n  lr: 1e-4\n  epochs: 2\ntask:\n  n_train: 10\n")
    train_p, task_p = load_params(p)
    assert train_p == {"lr": 1e-4, "epochs": 2} and task_p == {"n_train": 10}  # 1e-4 read as float
    for item in ("train.batch_size=4", "seed=3", "task.n_val=6", "data.roots=[a, b]", "resume=true"):
        apply_override(train_p, task_p, item)
    assert train_p == {"lr": 1e-4, "epochs": 2, "batch_size": 4, "seed": 3, "resume": True}
    assert task_p == {"n_train": 10, "n_val": 6, "data": {"roots": ["a", "b"]}}
    with pytest.raises(ConfigError, match="key=value"):
        apply_override(train_p, task_p, "lr")
    p.write_text("train: {}\nmodel: {}\n")
    with pytest.raises(ConfigError, match=r"unknown top-level key\(s\) \['model'\]"):
        load_params(p)


def test_dataset_construction_draws_do_not_reach_training(trained, tmp_path, one_thread):
    """A task whose dataset building draws from every global RNG (as a match-cache miss does when
    it builds the matcher network) trains exactly like the same task that draws nothing."""
    import random

    import numpy as np

    from epidiff.seeding import preserved_rng
    from toy_task import ToyRegressionTask

    class DrawingToy(ToyRegressionTask):
        def train_dataset(self):
            torch.nn.Linear(64, 64)  # a network initialised from torch's global RNG
            np.random.rand(10)
            random.random()
            return super().train_dataset()

    cfg = from_dict(TrainConfig, TRAIN, ckpt_out=str(tmp_path / "toy.pt"))
    res = train(DrawingToy(TASK), cfg, progress=False)
    assert history_without_timing(res.history) == history_without_timing(trained.history)
    a = load_checkpoint(res.best_path)["model"]
    b = load_checkpoint(trained.best_path)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    torch.manual_seed(3)
    with preserved_rng():
        torch.rand(5), np.random.rand(3), random.random()
    after = torch.rand(2)
    torch.manual_seed(3)
    assert torch.equal(after, torch.rand(2))
