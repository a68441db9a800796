"""Every network the suite trains, by name, and :func:`load_model` to rebuild one from a checkpoint.

:data:`MODELS` maps a model name to its configuration dataclass and module class; it is filled
in this module only, so a name read from a file is only ever looked up, never imported.

A checkpoint is a ``torch.save`` dict read with ``weights_only=True`` (tensors and plain values
only, no pickled code) holding ``{"model_name": str, "model_config": dict, "model": state_dict,
...}``: what the trainer of :mod:`epidiff.train` writes (next to its own keys), or any file
holding those three keys. :func:`load_model` is the one way every part rebuilds its network.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..config import from_dict, to_dict
from ..errors import CheckpointError, ConfigError
from ..registry import Registry
from .ddpm import DDPMConfig, KeypointDiffusion
from .dfm import DeepFundamentalMatrix, DFMConfig
from .dsac import DSAC, DSACConfig
from .graph_svd import GraphDiffSVD, GraphSVDConfig
from .resnet import weights_follow
from .matcher import SparseEpiMatcher, SparseEpiMatcherConfig

__all__ = [
    "ModelSpec",
    "MODELS",
    "TRAIN_CHECKPOINT_FORMAT",
    "LoadedModel",
    "known_models",
    "describe_model",
    "rebuild_model",
    "load_model",
    "build_network",
    "check_finite_weights",
]

#: ``format`` of the checkpoints written by :mod:`epidiff.train` (its version 1 is read here).
TRAIN_CHECKPOINT_FORMAT = "epidiff-train-checkpoint"
_TRAIN_CHECKPOINT_VERSIONS = (1,)


@dataclass(frozen=True)
class ModelSpec:
    """One registered network.

    Attributes:
        name: the model name stored in checkpoints.
        config_cls: its frozen configuration dataclass.
        model_cls: the ``nn.Module`` built as ``model_cls(config)``.
        on_load: fields forced when the weights come from a checkpoint (e.g. no pretrained
            trunk file to read).
    """

    name: str
    config_cls: type
    model_cls: type
    on_load: Mapping[str, Any] = field(default_factory=dict)


#: Every trained network by model name (:class:`epidiff.registry.Registry`, the registry type of
#: every kind), filled here and nowhere else.
MODELS: Registry = Registry("model")
for _spec in (
    ModelSpec("sparse_epi_matcher", SparseEpiMatcherConfig, SparseEpiMatcher, on_load={"resnet_weights": None}),
    ModelSpec("ddpm", DDPMConfig, KeypointDiffusion),
    ModelSpec("graph_diff_svd", GraphSVDConfig, GraphDiffSVD),
    ModelSpec("dsac", DSACConfig, DSAC),
    ModelSpec("dfm", DFMConfig, DeepFundamentalMatrix),
):
    MODELS.register(_spec.name)(_spec)


def known_models() -> list[str]:
    """The registered model names, sorted."""
    return sorted(MODELS)


def describe_model(model: torch.nn.Module) -> tuple[str, dict[str, Any]] | None:
    """``(model name, JSON-normalised configuration)`` of a registered network, else None.

    The model class must be registered exactly (not a subclass) and the model must carry its
    configuration as ``model.cfg``.
    """
    for spec in MODELS.values():
        if type(model) is spec.model_cls and isinstance(getattr(model, "cfg", None), spec.config_cls):
            return spec.name, json.loads(json.dumps(to_dict(model.cfg)))
    return None


@dataclass(frozen=True)
class LoadedModel:
    """What :func:`load_model` returns.

    Attributes:
        model: the network, on the requested device, in ``eval()`` mode.
        config: its configuration (an instance of ``MODELS[name].config_cls``).
        name: its model name.
        path: the checkpoint it came from.
    """

    model: torch.nn.Module
    config: Any
    name: str
    path: Path


def _expected(expect: str | tuple[str, ...] | list[str] | None) -> tuple[str, ...] | None:
    if expect is None:
        return None
    names = (expect,) if isinstance(expect, str) else tuple(expect)
    unknown = [n for n in names if n not in MODELS]
    if unknown or not names:
        raise ConfigError(f"load_model: expect={expect!r} names no known model; known: {known_models()}")
    return names


def _identify(ckpt: Mapping[str, Any], path: Path) -> tuple[str, dict[str, Any], str]:
    """``(model name, stored configuration, description of what the file holds)``."""
    if "model_name" in ckpt:
        name, cfg = ckpt["model_name"], ckpt.get("model_config")
        if not isinstance(name, str) or name not in MODELS:
            raise CheckpointError(f"{path}: holds model {name!r}, which is not a known model; known: {known_models()}")
        if not isinstance(cfg, Mapping):
            raise CheckpointError(
                f"{path}: 'model_config' must be a dict of {MODELS[name].config_cls.__name__} "
                f"fields, got {type(cfg).__name__}"
            )
        return name, dict(cfg), f"a {name!r} model"
    raise CheckpointError(
        f"{path}: holds no model name (expected an epidiff training checkpoint or a dict with "
        f"'model_name', 'model_config' and 'model'; got keys {sorted(map(str, ckpt))}); a checkpoint "
        "of an older format is not read: retrain it with its notebook"
    )


def check_finite_weights(state: Mapping[str, torch.Tensor], path: str | os.PathLike[str]) -> None:
    """CheckpointError naming ``path`` and the tensors of ``state`` that hold NaN or inf.

    Args:
        state: a ``state_dict`` (tensor name -> tensor); integer tensors are not checked.
        path: the file it came from.
    """
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        shown = ", ".join(bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3 else "")
        raise CheckpointError(
            f"{path}: the weights hold NaN or inf ({len(bad)} of {len(state)} tensors: {shown}); the "
            "training that wrote it diverged: retrain it (a lower lr, grad_clip) or name another checkpoint"
        )


def _is_allocation_error(exc: BaseException) -> bool:
    text = str(exc).lower()
    return isinstance(exc, MemoryError) or any(
        s in text for s in ("can't allocate memory", "out of memory", "bad_alloc", "not enough memory")
    )


_WEIGHT_BYTES: dict[tuple[type, Any], int | None] = {}


def _weight_bytes(model_cls: type, cfg: Any) -> int | None:
    """Bytes of the parameters and buffers ``model_cls(cfg)`` would hold (built on the meta device; None if it cannot be).

    Counted once per (class, configuration) in a process.
    """
    try:
        key = (model_cls, cfg)
        hash(key)
    except TypeError:  # an unhashable configuration is counted every time
        return _count_weight_bytes(model_cls, cfg)
    if key not in _WEIGHT_BYTES:
        _WEIGHT_BYTES[key] = _count_weight_bytes(model_cls, cfg)
    return _WEIGHT_BYTES[key]


def _count_weight_bytes(model_cls: type, cfg: Any) -> int | None:
    try:
        # a model that loads shipped weights in its constructor copies them into meta tensors (a
        # no-op that torch warns about): only the shapes count here
        with torch.device("meta"), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            m = model_cls(cfg)
        return sum(t.numel() * t.element_size() for t in (*m.parameters(), *m.buffers()))
    except Exception:  # any failure only costs the estimate
        return None


def _size_field(model_cls: type, cfg: Any) -> tuple[str, Any, Any]:
    """``(field, value, default)``: the integer field of ``cfg`` above its default that makes the model largest.

    Each such field is reset to its default in turn and the model's weight bytes counted on the
    meta device; without an estimate, the field furthest above its default (by ratio) is named.
    """
    cands = []
    for f in dataclasses.fields(cfg):
        v, d = getattr(cfg, f.name), f.default
        if isinstance(v, int) and not isinstance(v, bool) and isinstance(d, int) and not isinstance(d, bool) and v > d:
            cands.append((f.name, v, d))
    if not cands:
        return "", None, None
    full = _weight_bytes(model_cls, cfg)
    saved = {}
    if full is not None:
        for name, _, d in cands:
            try:
                smaller = _weight_bytes(model_cls, dataclasses.replace(cfg, **{name: d}))
            except (TypeError, ValueError):
                smaller = None
            if smaller is not None:
                saved[name] = full - smaller
    if saved and max(saved.values()) > 0:
        return max(cands, key=lambda c: saved.get(c[0], -1))
    return max(cands, key=lambda c: c[1] / max(c[2], 1))


def _available_bytes() -> int | None:
    """Memory this machine can still give (``MemAvailable``, else the physical memory), bytes; None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def _too_large(model_cls: type, cfg: Any, reason: str, size: int | None) -> ConfigError:
    name, value, default = _size_field(model_cls, cfg)
    owner = type(cfg).__name__
    what = f"{owner}.{name}: {value!r} (default {default!r})" if name else f"{owner}: this configuration"
    about = f"about {size / 2**30:.3g} GiB of weights; " if size is not None else ""
    return ConfigError(
        f"{what} builds a {model_cls.__name__} too large for this machine's memory ({about}{reason}); "
        f"give a smaller {name or 'model'}"
    )


def build_network(model_cls: type, cfg: Any) -> torch.nn.Module:
    """``model_cls(cfg)``; a configuration too large for the memory is a one-line ConfigError naming the field.

    The weights are first counted on the meta device (no memory), so a model larger than the
    memory available is refused before any allocation; an allocator error while building is
    reported the same way.

    Args:
        model_cls: a network class of :data:`MODELS` (any ``nn.Module`` built from a config).
        cfg: its configuration dataclass.

    Raises:
        ConfigError: ``"<Config>.<field>: <value> (default <d>) builds a <Model> too large for
            this machine's memory (about N GiB of weights; ...); give a smaller <field>"``.
    """
    size, avail = _weight_bytes(model_cls, cfg), _available_bytes()
    if size is not None and avail is not None and size > avail:
        raise _too_large(model_cls, cfg, f"{avail / 2**30:.3g} GiB available", size)
    try:
        return model_cls(cfg)
    except (MemoryError, RuntimeError) as exc:
        if not _is_allocation_error(exc):
            raise
        asked = re.search(r"allocate (\d+) bytes", str(exc))
        reason = (
            f"the allocator could not give {int(asked.group(1)) / 2**30:.3g} GiB"
            if asked
            else " ".join(str(exc).split())[:120]
        )
    raise _too_large(model_cls, cfg, reason, size) from None


def rebuild_model(
    ckpt: Mapping[str, Any],
    path: str | os.PathLike[str],
    device: str | torch.device = "cpu",
    expect: str | tuple[str, ...] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> LoadedModel:
    """Rebuild the network of an already read checkpoint dict (see :func:`load_model`).

    Args:
        ckpt: the dict ``torch.load(path, weights_only=True)`` gave.
        path: the file it came from (named in every error).
        device, expect, overrides: as :func:`load_model`.
    """
    p = Path(path)
    names = _expected(expect)
    if ckpt.get("format") == TRAIN_CHECKPOINT_FORMAT and ckpt.get("format_version") not in _TRAIN_CHECKPOINT_VERSIONS:
        raise CheckpointError(
            f"{p}: format_version {ckpt.get('format_version')!r} is not supported "
            f"(this epidiff reads {list(_TRAIN_CHECKPOINT_VERSIONS)})"
        )
    name, stored, holds = _identify(ckpt, p)
    if names is not None and name not in names:
        raise CheckpointError(f"{p}: holds {holds}, expected {' or '.join(map(repr, names))}")
    state = ckpt.get("model")
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{p}: 'model' is not a state_dict of tensors")
    spec = MODELS[name]
    try:
        cfg = from_dict(spec.config_cls, {**stored, **spec.on_load})
    except (ConfigError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{p}: bad {spec.config_cls.__name__} in the checkpoint ({exc})") from exc
    if overrides:
        try:
            cfg = dataclasses.replace(cfg, **{**dict(overrides), **spec.on_load})
        except (ConfigError, TypeError, ValueError) as exc:
            raise ConfigError(f"{p}: bad override of {spec.config_cls.__name__} ({exc})") from exc
    check_finite_weights(state, p)
    try:
        with weights_follow():  # every weight is loaded strictly below
            model = build_network(spec.model_cls, cfg)
    except ConfigError as exc:
        raise CheckpointError(f"{p}: {exc}") from None
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{p}: weights do not fit {spec.model_cls.__name__}({name!r}): {exc}") from exc
    return LoadedModel(model=model.to(torch.device(device)).eval(), config=cfg, name=name, path=p)


def load_model(
    path: str | os.PathLike[str],
    device: str | torch.device = "cpu",
    expect: str | tuple[str, ...] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> LoadedModel:
    """Rebuild a trained network from its checkpoint, strictly.

    The file is read with ``torch.load(..., weights_only=True)``; the model name it stores is
    looked up in :data:`MODELS`, the configuration rebuilt from the stored fields and the weights
    loaded with ``strict=True``.

    Args:
        path: the checkpoint file.
        device: where the model goes.
        expect: a model name, or a tuple of them, the checkpoint must hold.
        overrides: configuration fields replacing the stored ones (inference-only fields such
            as a sampling seed; fields that change weight shapes make loading fail).

    Returns:
        A :class:`LoadedModel` (the model in ``eval()`` mode on ``device``).

    Raises:
        CheckpointError: naming the file: missing or unreadable, no or an unknown model name
            (with the known names), not what ``expect`` asks for (what it holds and what was
            expected), a bad stored configuration or one too large to build (naming the field,
            see :func:`build_network`), weights holding NaN or inf, or weights that do not fit.
        ConfigError: a bad ``expect`` or override.
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: checkpoint file not found")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, EOFError, UnpicklingError, ...
        raise CheckpointError(
            f"{p}: cannot be read as a checkpoint ({type(exc).__name__}: {exc}); the file is "
            "truncated, corrupt or not a torch.save file"
        ) from exc
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{p}: expected a checkpoint dict, got {type(ckpt).__name__}")
    return rebuild_model(ckpt, p, device=device, expect=expect, overrides=overrides)
