"""epidiff.train under torchrun: 2 gloo processes on CPU take the same optimisation step as one
process on the combined batch, and as a hand-written AdamW step on it."""

from __future__ import annotations

import pytest
import torch
import yaml

from epidiff.config import from_dict
from epidiff.train import TrainConfig, load_checkpoint, make_task, seed_everything, train
from helpers import run_torchrun

import toy_task  # noqa: F401  (registers the "toy" task)

# 8 training samples and a global batch of 8: exactly one step (4 samples per process);
# 5 validation samples split 3 / 2 over the two ranks (no padding, exact global mean).
TASK = {"n_train": 8, "n_val": 5, "hidden": 8, "dropout": 0.0, "data_seed": 2}
TRAIN = {"epochs": 1, "batch_size": 8, "lr": 0.05, "weight_decay": 0.01, "seed": 11}


@pytest.fixture(scope="module")
def ddp_ckpt(tmp_path_factory):
    """Checkpoint of the 2-process run (one torchrun launch shared by the tests below)."""
    tmp = tmp_path_factory.mktemp("ddp")
    params = tmp / "p.yaml"
    params.write_text(yaml.safe_dump({"train": dict(TRAIN, ckpt_out=str(tmp / "toy.pt")), "task": TASK}))
    proc = run_torchrun("toy", params, timeout=180, imports=("toy_task",))
    assert proc.stdout.count('"best_path"') == 1  # only rank 0 prints the summary
    assert sorted(p.name for p in tmp.iterdir()) == ["p.yaml", "toy.last.pt", "toy.pt"]
    return load_checkpoint(tmp / "toy.last.pt")


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """The same configuration trained in this single process."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = tmp_path_factory.mktemp("single") / "toy.pt"
        train(make_task("toy", TASK), from_dict(TrainConfig, TRAIN, ckpt_out=str(out)), progress=False)
        return load_checkpoint(out.with_name("toy.last.pt"))
    finally:
        torch.set_num_threads(n)


def _reference_step():
    """One AdamW step on all 8 samples written out with plain torch: the initial and final
    weights, the optimizer state and the validation loss after the step."""
    task = make_task("toy", TASK)
    seed_everything(TRAIN["seed"])
    model = task.build_model()
    init = {k: v.clone() for k, v in model.state_dict().items()}
    opt = torch.optim.AdamW(model.parameters(), lr=TRAIN["lr"], weight_decay=TRAIN["weight_decay"])
    ds = task.train_dataset()
    x, y = ds.tensors
    loss = (model(x) - y).square().mean(dim=1).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()
    xv, yv = task.val_dataset().tensors
    with torch.no_grad():
        val = (model(xv) - yv).square().mean(dim=1).double().mean().item()
    return init, model.state_dict(), opt.state_dict()["state"], val


def test_two_process_step_equals_combined_batch_step(ddp_ckpt, single):
    assert ddp_ckpt["world_size"] == 2 and ddp_ckpt["global_step"] == single["global_step"] == 1
    assert len(ddp_ckpt["rng"]) == 2  # every rank's RNG state is kept for resumption
    init, ref, ref_opt, ref_val = _reference_step()
    for k, v in ref.items():
        assert torch.allclose(ddp_ckpt["model"][k], single["model"][k], atol=1e-6, rtol=0), k
        assert torch.allclose(ddp_ckpt["model"][k], v, atol=1e-6, rtol=0), k
        assert (v - init[k]).abs().max() > 1e-3  # the step moved every tensor
    # Adam's first step is almost lr * sign(grad), so compare the gradients themselves too:
    # after one step exp_avg = (1 - beta1) * grad and exp_avg_sq = (1 - beta2) * grad^2.
    for i, st in ref_opt.items():
        for name in ("exp_avg", "exp_avg_sq"):
            scale = st[name].abs().max()
            for got in (ddp_ckpt, single):
                assert torch.allclose(got["optimizer"]["state"][i][name], st[name], atol=1e-6 * scale, rtol=0)
    # validation losses all-reduced over the uneven 3 / 2 split equal the 5-sample mean
    (h_ddp,), (h_one,) = ddp_ckpt["history"], single["history"]
    assert h_ddp["val_total"] == pytest.approx(ref_val, rel=1e-6)
    assert h_one["val_total"] == pytest.approx(ref_val, rel=1e-6)
    assert h_ddp["train_total"] == pytest.approx(h_one["train_total"], rel=1e-6)
