"""ResNet-34 trunk: torchvision parameter names and shapes, strict loading, init, output strides."""

from __future__ import annotations

import math

import pytest
import torch

from epidiff.errors import CheckpointError, ConfigError
from epidiff.models.resnet import ResNet34, load_torchvision_weights

#: Parameter count of torchvision.models.resnet34 (torchvision docs, ResNet34_Weights.IMAGENET1K_V1).
TORCHVISION_RESNET34_PARAMS = 21_797_672


def torchvision_resnet34_shapes() -> dict[str, tuple[int, ...]]:
    """The state-dict layout of torchvision's resnet34, written from the architecture
    (He et al. 2016 Table 1: BasicBlock, [3, 4, 6, 3], widths 64..512; torchvision names)."""
    shapes: dict[str, tuple[int, ...]] = {"conv1.weight": (64, 3, 7, 7)}

    def bn(prefix: str, c: int) -> None:
        for k in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{prefix}.{k}"] = (c,)
        shapes[f"{prefix}.num_batches_tracked"] = ()

    bn("bn1", 64)
    inplanes = 64
    for li, (planes, blocks) in enumerate([(64, 3), (128, 4), (256, 6), (512, 3)], start=1):
        for b in range(blocks):
            p = f"layer{li}.{b}"
            cin = inplanes if b == 0 else planes
            shapes[f"{p}.conv1.weight"] = (planes, cin, 3, 3)
            bn(f"{p}.bn1", planes)
            shapes[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
            bn(f"{p}.bn2", planes)
            if b == 0 and li > 1:
                shapes[f"{p}.downsample.0.weight"] = (planes, inplanes, 1, 1)
                bn(f"{p}.downsample.1", planes)
        inplanes = planes
    shapes["fc.weight"] = (1000, 512)
    shapes["fc.bias"] = (1000,)
    return shapes


def _fake_torchvision_file(tmp_path, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    state = {}
    for k, s in torchvision_resnet34_shapes().items():
        state[k] = torch.tensor(7) if k.endswith("num_batches_tracked") else torch.randn(s, generator=g)
    path = tmp_path / "resnet34-tv.pth"
    torch.save(state, path)
    return path, state


class TestLayout:
    def test_keys_and_shapes_equal_torchvision(self):
        ref = torchvision_resnet34_shapes()
        ref = {k: v for k, v in ref.items() if not k.startswith("fc.")}
        own = {k: tuple(v.shape) for k, v in ResNet34().state_dict().items()}
        assert own == ref

    def test_parameter_count_is_torchvision_minus_head(self):
        n = sum(p.numel() for p in ResNet34().parameters())
        assert n == TORCHVISION_RESNET34_PARAMS - (512 * 1000 + 1000)

    def test_three_stage_trunk_has_no_layer4(self):
        keys = ResNet34(num_stages=3).state_dict().keys()
        assert not any(k.startswith("layer4.") for k in keys) and any(k.startswith("layer3.5.") for k in keys)

    def test_bad_stages(self):
        with pytest.raises(ConfigError, match="num_stages"):
            ResNet34(num_stages=5)


class TestForward:
    def test_strides_and_channels(self):
        torch.manual_seed(0)
        out = ResNet34().eval()(torch.rand(1, 3, 64, 96))
        assert {s: tuple(f.shape) for s, f in out.items()} == {
            4: (1, 64, 16, 24),
            8: (1, 128, 8, 12),
            16: (1, 256, 4, 6),
            32: (1, 512, 2, 3),
        }

    def test_kaiming_fan_out_init(self):
        torch.manual_seed(0)
        m = ResNet34()
        w = m.layer3[1].conv1.weight  # fan_out = 256 * 9
        assert w.std().item() == pytest.approx(math.sqrt(2.0 / (256 * 9)), rel=0.02)
        assert torch.all(m.layer2[0].bn1.weight == 1) and torch.all(m.layer2[0].bn1.bias == 0)

    def test_rejects_non_batch(self):
        with pytest.raises(ValueError, match="B, C, H, W"):
            ResNet34()(torch.rand(3, 32, 32))


class TestLoad:
    def test_strict_roundtrip(self, tmp_path):
        path, state = _fake_torchvision_file(tmp_path)
        m = load_torchvision_weights(ResNet34(), path)
        own = m.state_dict()
        for k, v in own.items():
            assert torch.equal(v, state[k]), k

    def test_three_stages_skip_layer4_and_fc(self, tmp_path):
        path, state = _fake_torchvision_file(tmp_path)
        m = load_torchvision_weights(ResNet34(num_stages=3), path)
        assert torch.equal(m.layer3[5].conv2.weight, state["layer3.5.conv2.weight"])

    def test_wrong_key_names_file_and_key(self, tmp_path):
        path, state = _fake_torchvision_file(tmp_path)
        state["layer1.0.conv9.weight"] = state.pop("layer1.0.conv1.weight")
        torch.save(state, path)
        with pytest.raises(CheckpointError) as e:
            load_torchvision_weights(ResNet34(), path)
        assert str(path) in str(e.value) and "layer1.0.conv9.weight" in str(e.value)
        assert "layer1.0.conv1.weight" in str(e.value)

    def test_wrong_shape(self, tmp_path):
        path, state = _fake_torchvision_file(tmp_path)
        state["conv1.weight"] = torch.zeros(64, 1, 7, 7)
        torch.save(state, path)
        with pytest.raises(CheckpointError, match="conv1.weight"):
            load_torchvision_weights(ResNet34(), path)

    def test_missing_and_garbage_files(self, tmp_path):
        with pytest.raises(CheckpointError, match="not found"):
            load_torchvision_weights(ResNet34(), tmp_path / "nope.pth")
        bad = tmp_path / "bad.pth"
        bad.write_bytes(b"not a torch file")
        with pytest.raises(CheckpointError, match="bad.pth"):
            load_torchvision_weights(ResNet34(), bad)
