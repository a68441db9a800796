"""The model registry: checkpoints rebuild their network without the trainer, and a name read
from a checkpoint is only looked up, never imported (no code runs when a checkpoint loads)."""

from __future__ import annotations

import sys

import pytest
import torch

from epidiff.config import to_dict
from epidiff.errors import CheckpointError, ConfigError, EpidiffError
from epidiff.models import MODELS, describe_model, known_models, load_model
from epidiff.models.ddpm import DDPMConfig, KeypointDiffusion
from epidiff.models.dfm import DeepFundamentalMatrix, DFMConfig
from epidiff.models.dsac import DSAC, DSACConfig
from epidiff.models.graph_svd import GraphDiffSVD, GraphSVDConfig
from epidiff.models.matcher import SparseEpiMatcher, SparseEpiMatcherConfig
from epidiff.train import TrainConfig, load_checkpoint, load_model_from_checkpoint, make_task, save_checkpoint, train
from helpers import checkpoint_state

MATCHER = dict(image_hw=(96, 128), feature_dim=32, fine_dim=16, patch_size=6)
DDPM = dict(d_model=32, n_layers=1, n_heads=4, num_steps=20, ddim_steps=5, descriptor="none")
GRAPH = dict(d_model=32, n_layers=1, n_heads=4)
DSAC_ = dict(hypotheses=16, hidden=16, blocks=1)
DFM = dict(hidden=16, blocks=1)
TINY = {
    "sparse_epi_matcher": (SparseEpiMatcher, SparseEpiMatcherConfig, MATCHER),
    "ddpm": (KeypointDiffusion, DDPMConfig, DDPM),
    "graph_diff_svd": (GraphDiffSVD, GraphSVDConfig, GRAPH),
    "dsac": (DSAC, DSACConfig, DSAC_),
    "dfm": (DeepFundamentalMatrix, DFMConfig, DFM),
}
# task name -> (model name, tiny task parameters)
TASKS = {
    "matcher": (
        "sparse_epi_matcher",
        {"image_hw": [96, 128], "model": {k: v for k, v in MATCHER.items() if k != "image_hw"}},
    ),
    "ddpm": ("ddpm", {"data": "synthetic", "model": DDPM}),
    "graph": ("graph_diff_svd", {"data": "synthetic", "model": GRAPH}),
    "dsac": ("dsac", {"data": "synthetic", "model": DSAC_}),
    "dfm": ("dfm", {"data": "synthetic", "model": DFM}),
}


def _tiny(name: str, seed: int = 0) -> torch.nn.Module:
    model_cls, cfg_cls, fields = TINY[name]
    torch.manual_seed(seed)
    return model_cls(cfg_cls(**fields)).eval()


def _save_new(tmp_path, name: str, seed: int = 0) -> tuple:
    model = _tiny(name, seed)
    model_name, cfg = describe_model(model)
    assert model_name == name
    path = save_checkpoint(
        tmp_path / f"{name}.pt", checkpoint_state(model, "some-task", {}, model_name=model_name, model_config=cfg)
    )
    return model, path


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_registry_covers_every_trained_network():
    assert known_models() == sorted(TINY)
    for name, (model_cls, cfg_cls, _) in TINY.items():
        assert MODELS[name].model_cls is model_cls and MODELS[name].config_cls is cfg_cls
    assert describe_model(torch.nn.Linear(2, 2)) is None


# ----------------------------------------------------------------------------- no code runs
EVIL = "evilmod:Thing"


@pytest.fixture
def evil(tmp_path, monkeypatch):
    """A module ``evilmod`` on ``sys.path`` whose import writes a marker file, and a checkpoint
    naming it as its task and model name."""
    code_dir = tmp_path / "code"
    code_dir.mkdir()
    marker = tmp_path / "imported.marker"
    (code_dir / "evilmod.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\nThing = object\n")
    monkeypatch.syspath_prepend(str(code_dir))
    monkeypatch.delitem(sys.modules, "evilmod", raising=False)
    model = _tiny("dsac")
    paths = [
        save_checkpoint(
            tmp_path / "new.pt", checkpoint_state(model, EVIL, {"model": DSAC_}, model_name=EVIL, model_config=DSAC_)
        )
    ]
    yield paths, marker
    assert "evilmod" not in sys.modules


def _loaders():
    import epidiff.refiners  # noqa: F401  (registers REFINERS["DDPM"])
    from epidiff.estimators import make_estimator
    from epidiff.eval.parts import REFINERS
    import epidiff.estimators.learned  # noqa: F401  (registers GraphDiffSVD, DSAC, DFM)
    from epidiff.matchers.base import make_matcher

    return {
        "load_model": lambda p: load_model(p),
        "load_model(expect)": lambda p: load_model(p, expect="dsac"),
        "load_model_from_checkpoint": lambda p: load_model_from_checkpoint(p),
        "load_model_from_checkpoint(name)": lambda p: load_model_from_checkpoint(p, task_factory=EVIL),
        "Sparse Epi Matcher": lambda p: make_matcher("Sparse Epi Matcher", checkpoint=str(p)),
        "DDPM refiner": lambda p: REFINERS["DDPM"](checkpoint=str(p)),
        "GraphDiffSVD": lambda p: make_estimator("GraphDiffSVD", checkpoint=str(p)),
        "DSAC": lambda p: make_estimator("DSAC", checkpoint=str(p)),
        "DFM": lambda p: make_estimator("DFM", checkpoint=str(p)),
    }


def test_a_checkpoint_naming_a_module_never_imports_it(evil):
    paths, marker = evil
    for path in paths:
        for what, load in _loaders().items():
            with pytest.raises(EpidiffError) as info:
                load(path)
            msg = str(info.value)
            assert str(path) in msg, (what, msg)
            assert EVIL in msg and "known" in msg, (what, msg)
            assert not marker.exists(), f"{what} imported the module a checkpoint named"
    with pytest.raises(ConfigError, match="not registered"):
        make_task(EVIL, {})
    assert not marker.exists()


def test_unknown_model_name_lists_the_known_ones(tmp_path):
    model = _tiny("dfm")
    path = save_checkpoint(tmp_path / "x.pt", checkpoint_state(model, "dfm", {}, model_name="nope", model_config={}))
    with pytest.raises(CheckpointError) as info:
        load_model(path)
    assert str(path) in str(info.value) and str(known_models()) in str(info.value)


# ------------------------------------------------------------------------------- round trip
def test_trainer_checkpoint_round_trip(tmp_path):
    """The trainer stores the model name and configuration; load_model rebuilds the network
    without the task and gives the saved model's outputs."""
    torch.set_num_threads(1)
    params = {"data": "synthetic", "synthetic_pairs": 8, "synthetic_points": 32, "max_corr": 32, "model": DFM}
    task = make_task("dfm", params)
    res = train(task, TrainConfig(epochs=1, batch_size=4, lr=1e-3, ckpt_out=str(tmp_path / "dfm.pt")), progress=False)
    ck = load_checkpoint(res.best_path)
    assert ck["model_name"] == "dfm" and ck["model_config"] == to_dict(DFMConfig(**DFM))
    saved = task.build_model()
    saved.load_state_dict(ck["model"])
    saved.eval()
    got = load_model(res.best_path, expect="dfm")
    assert got.name == "dfm" and got.config == DFMConfig(**DFM) and got.path == res.best_path
    assert not got.model.training and _same_weights(got.model, saved)
    batch = task.collate([task.val_dataset()[0]])
    with torch.no_grad():
        a = got.model(batch["x0"], batch["x1"], batch["K"], batch["mask"])
        b = saved(batch["x0"], batch["x1"], batch["K"], batch["mask"])
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("name", sorted(TINY))
def test_every_model_round_trips(tmp_path, name):
    model, path = _save_new(tmp_path, name, seed=1)
    got = load_model(path, expect=name)
    assert type(got.model) is type(model) and _same_weights(got.model, model)
    assert got.config == model.cfg  # (MATCHER names no trunk file, the one field load_model resets)


def test_matcher_round_trip_gives_the_same_features(tmp_path):
    model, path = _save_new(tmp_path, "sparse_epi_matcher", seed=2)
    got = load_model(path, expect=("sparse_epi_matcher",)).model
    img = torch.rand(1, 1, 96, 128, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        a, b = got.extract(img), model.extract(img)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ------------------------------------------------------------------------------- old format
def test_a_checkpoint_without_model_name_is_refused(tmp_path):
    """A training checkpoint of the older format (task and task parameters, no model name) is not
    read: the error names the file and says to retrain."""
    model = _tiny("dsac")
    path = save_checkpoint(tmp_path / "old.pt", checkpoint_state(model, "dsac", {"data": "synthetic", "model": DSAC_}))
    assert "model_name" not in load_checkpoint(path)
    with pytest.raises(CheckpointError, match="holds no model name") as info:
        load_model(path, expect="dsac")
    assert str(path) in str(info.value) and "retrain" in str(info.value)


# ------------------------------------------------------------------------------- wrong kind
def test_wrong_kind_names_the_path_and_what_it_holds(tmp_path):
    from epidiff.matchers.base import make_matcher

    _, new = _save_new(tmp_path, "ddpm")
    for path, holds in ((new, "'ddpm' model"),):
        for load in (
            lambda p: make_matcher("Sparse Epi Matcher", checkpoint=str(p)),
            lambda p: load_model(p, expect="sparse_epi_matcher"),
        ):
            with pytest.raises(CheckpointError) as info:
                load(path)
            msg = str(info.value)
            assert str(path) in msg and holds in msg and "expected 'sparse_epi_matcher'" in msg, msg
    with pytest.raises(CheckpointError, match="expected 'dsac' or 'dfm'"):
        load_model(new, expect=("dsac", "dfm"))
    with pytest.raises(ConfigError, match="known"):
        load_model(new, expect="ResNet")


def test_weights_that_do_not_fit_name_the_path(tmp_path):
    model = _tiny("dsac")
    path = save_checkpoint(
        tmp_path / "x.pt", checkpoint_state(model, "dsac", {}, model_name="dsac", model_config={**DSAC_, "hidden": 8})
    )
    with pytest.raises(CheckpointError, match="do not fit") as info:
        load_model(path)
    assert str(path) in str(info.value)
    with pytest.raises(CheckpointError, match="not found"):
        load_model(tmp_path / "missing.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint" * 8)
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_model(tmp_path / "garbage.pt")


# ----------------------------------------------------------------------------------- device
def test_load_model_places_parameters_on_the_device(tmp_path):
    _, path = _save_new(tmp_path, "dsac")
    devices = ["cpu", torch.device("cpu"), "meta"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        got = load_model(path, device=device).model
        want = torch.device(device).type
        assert all(p.device.type == want for p in got.parameters()), device
        assert all(b.device.type == want for b in got.buffers()), device


def test_inference_code_imports_nothing_of_the_trainer():
    import subprocess

    code = (
        "import sys, epidiff.estimators.learned, epidiff.refiners, epidiff.matchers.epi, epidiff.models; "
        "print(sorted(m for m in sys.modules if m.startswith('epidiff.train')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
