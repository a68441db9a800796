"""ResNet-34 trunk (He et al. 2016) with torchvision's exact parameter names (the paper's Sec. III).

torchvision cannot be imported in this environment and ImageNet weights cannot be downloaded, so
the network is written here. Its modules carry torchvision's names (``conv1``, ``bn1``,
``layer1.0.conv1``, ``layer2.0.downsample.0`` ...) so that a state dict saved from
``torchvision.models.resnet34()`` loads with ``strict=True`` (:func:`load_torchvision_weights`).

The classification head (``avgpool``/``fc``) is not part of the trunk: a feature extractor never
uses it, and parameters that receive no gradient break DistributedDataParallel. When a trunk is
built with fewer than four stages (``num_stages=3`` stops at stride 16), the weights of the stages
it lacks are likewise not loaded. Every other key of the file must match the model exactly.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path

import torch
from torch import nn

from ..errors import CheckpointError, ConfigError

__all__ = ["BasicBlock", "ResNet34", "RESNET34_LAYERS", "load_torchvision_weights", "weights_follow"]

_WEIGHTS_FOLLOW: ContextVar[bool] = ContextVar("resnet_weights_follow", default=False)


@contextmanager
def weights_follow() -> Iterator[None]:
    """Inside it a :class:`ResNet34` skips torchvision's Kaiming initialisation, for a caller that
    loads every weight next (a strict ``load_state_dict`` of a checkpoint): the initialisation
    is most of the time it takes to build the trunk."""
    token = _WEIGHTS_FOLLOW.set(True)
    try:
        yield
    finally:
        _WEIGHTS_FOLLOW.reset(token)


#: Number of BasicBlocks per stage of ResNet-34 (He et al. 2016, Table 1).
RESNET34_LAYERS: tuple[int, int, int, int] = (3, 4, 6, 3)
#: Output channels of stages 1..4.
_WIDTHS: tuple[int, int, int, int] = (64, 128, 256, 512)
#: Keys of a torchvision state dict that belong to the classification head (never loaded).
_HEAD_PREFIXES: tuple[str, ...] = ("fc.",)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (torchvision ``BasicBlock`` names).

    Args:
        in_ch: input channels.
        out_ch: output channels.
        stride: stride of the first convolution (2 halves the resolution).
    """

    expansion = 1

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, in_ch, H, W)`` -> ``(B, out_ch, H / stride, W / stride)``."""
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet34(nn.Module):
    """ResNet-34 feature trunk returning the feature map of every stage.

    Args:
        num_stages: how many of the four residual stages to build (1..4); stage ``s`` has
            stride ``2 ** (s + 1)``: 4, 8, 16, 32.
        in_channels: image channels (3 for RGB as torchvision; the matcher feeds grey images
            replicated to 3 channels so that ImageNet weights apply unchanged).

    Raises:
        ConfigError: ``num_stages`` outside 1..4.
    """

    def __init__(self, num_stages: int = 4, in_channels: int = 3) -> None:
        super().__init__()
        if not 1 <= num_stages <= 4:
            raise ConfigError(f"ResNet34.num_stages: expected 1..4, got {num_stages}")
        self.num_stages = num_stages
        self.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        in_ch = 64
        for s in range(num_stages):
            stride = 1 if s == 0 else 2
            blocks = [BasicBlock(in_ch, _WIDTHS[s], stride)]
            blocks += [BasicBlock(_WIDTHS[s], _WIDTHS[s]) for _ in range(RESNET34_LAYERS[s] - 1)]
            self.add_module(f"layer{s + 1}", nn.Sequential(*blocks))
            in_ch = _WIDTHS[s]
        if not _WEIGHTS_FOLLOW.get():
            self.reset_parameters()

    @property
    def channels(self) -> dict[int, int]:
        """Channels of the returned feature maps, keyed by stride."""
        return {2 ** (s + 2): _WIDTHS[s] for s in range(self.num_stages)}

    def reset_parameters(self) -> None:
        """torchvision's initialisation: Kaiming-normal convolutions (fan_out, ReLU), BN (1, 0)."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> dict[int, torch.Tensor]:
        """Multi-scale features.

        Args:
            x: ``(B, C, H, W)`` image batch (ImageNet-normalised for pretrained weights).

        Returns:
            ``{stride: (B, C_s, ceil(H / stride), ceil(W / stride))}`` for the strides 4, 8, 16,
            32 of the stages built (channels 64, 128, 256, 512).
        """
        if x.ndim != 4:
            raise ValueError(f"ResNet34: expected a (B, C, H, W) batch, got shape {tuple(x.shape)}")
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        feats: dict[int, torch.Tensor] = {}
        for s in range(self.num_stages):
            x = getattr(self, f"layer{s + 1}")(x)
            feats[2 ** (s + 2)] = x
        return feats


def _skipped_prefixes(model: ResNet34) -> tuple[str, ...]:
    return _HEAD_PREFIXES + tuple(f"layer{s + 1}." for s in range(model.num_stages, 4))


def load_torchvision_weights(model: ResNet34, path: str | Path) -> ResNet34:
    """Load a torchvision-format ``resnet34`` state dict into ``model`` strictly.

    The file is what ``torch.save(torchvision.models.resnet34(weights=...).state_dict(), path)``
    writes (a plain ``{name: tensor}`` dict; a dict holding it under ``"state_dict"`` or
    ``"model"`` is accepted too). Keys of the classification head (``fc.*``) and of stages the
    trunk does not build are set aside; every remaining key must exist in the model with the
    same shape and every model key must be in the file (``strict=True``).

    Args:
        model: the trunk to fill, modified in place.
        path: the ``.pth`` file.

    Returns:
        ``model``.

    Raises:
        CheckpointError: the file is missing or unreadable, or keys / shapes do not match; the
            message names the file and the offending keys.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: ResNet-34 weights file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise CheckpointError(f"{path}: cannot read a torch state dict ({exc})") from exc
    if isinstance(state, dict) and not any(isinstance(v, torch.Tensor) for v in state.values()):
        for key in ("state_dict", "model"):
            if isinstance(state.get(key), dict):
                state = state[key]
                break
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: expected a state dict, got {type(state).__name__}")
    skip = _skipped_prefixes(model)
    kept = {k: v for k, v in state.items() if not k.startswith(skip)}
    own = model.state_dict()
    missing = sorted(set(own) - set(kept))
    unexpected = sorted(set(kept) - set(own))
    bad_shape = sorted(
        f"{k}: file {tuple(v.shape)} vs model {tuple(own[k].shape)}"
        for k, v in kept.items()
        if k in own and tuple(v.shape) != tuple(own[k].shape)
    )
    if missing or unexpected or bad_shape:
        raise CheckpointError(
            f"{path}: not a torchvision resnet34 state dict for this trunk; "
            f"missing keys {missing[:8]}{'...' if len(missing) > 8 else ''}, "
            f"unexpected keys {unexpected[:8]}{'...' if len(unexpected) > 8 else ''}, "
            f"shape mismatches {bad_shape[:8]}"
        )
    model.load_state_dict(kept, strict=True)
    return model
