"""The one registry type: a part is built from a spec by the class it names, which declares
whether it takes a checkpoint (``trained``) and a device (``uses_device``)."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from epidiff.errors import ConfigError
from epidiff.registry import Registry, Trained


@dataclass(frozen=True)
class _NetConfig:
    checkpoint: str | None = None
    device: str = "cpu"
    steps: int = 7


@pytest.fixture
def reg() -> Registry:
    r = Registry("widget")

    @r.register("Net")
    class Net:
        config_cls = _NetConfig
        trained = Trained("net_ckpt", "notebooks/00_net.ipynb")
        uses_device = True

        def __init__(self, cfg: _NetConfig) -> None:
            self.cfg = cfg

    @r.register("Plain")
    class Plain:
        def __init__(self, width: float = 1.0) -> None:
            self.width = width

    return r


def test_a_spec_builds_the_part_with_what_its_class_declares(reg):
    net = reg.build({"name": "Net", "steps": 3}, device="cuda:1", checkpoints={"net_ckpt": "a.pt", "other": "b.pt"})
    assert net.cfg == _NetConfig(checkpoint="a.pt", device="cuda:1", steps=3)
    # the spec's own checkpoint wins; an option given as None is the part's default
    net = reg.build({"name": "Net", "checkpoint": "c.pt", "steps": None}, checkpoints={"net_ckpt": "a.pt"})
    assert net.cfg == _NetConfig(checkpoint="c.pt", steps=7)
    # a part declaring no device gets none; its options are its keyword arguments
    plain = reg.build({"name": "Plain", "width": 2.5}, device="cuda", checkpoints={"net_ckpt": "a.pt"})
    assert plain.width == 2.5 and reg.build("Plain").width == 1.0
    assert reg.trained("Net") == Trained("net_ckpt", "notebooks/00_net.ipynb") and reg.trained("Plain") is None
    assert reg.options("Net") == ["steps"] and reg.options("Plain") == ["width"]


def test_bad_specs_name_the_part_and_what_it_takes(reg):
    with pytest.raises(ConfigError, match=r"^widget: unknown name 'Gear'; known widgets are \['Net', 'Plain'\]"):
        reg.build("Gear")
    with pytest.raises(ConfigError, match="widget 'Plain': takes no checkpoint"):
        reg.build({"name": "Plain", "checkpoint": "x.pt"})
    with pytest.raises(ConfigError, match=r"unknown option\(s\) \['stepz'\] of widget 'Net'; its options: \['steps'\]"):
        reg.build({"name": "Net", "stepz": 1})
    with pytest.raises(ConfigError, match="needs a 'name'"):
        reg.build({"steps": 1})
    with pytest.raises(ConfigError, match="already registered"):
        reg.register("Net")(object)
