"""One registry type for every kind: row parts (matchers, refiners, estimators), networks, tasks.

Each kind keeps its own :class:`Registry` in its own layer (``MATCHERS``, ``REFINERS``,
``ESTIMATORS``, ``epidiff.models.MODELS``, the training tasks of
``epidiff.train.task_registry``); :meth:`Registry.register` is the decorator that fills one,
refusing a name taken by another entry. A name read from a file is only ever looked up in one.
A row part is built from one spec ``{"name": ..., "checkpoint": ..., **options}`` by
:meth:`Registry.build`, which asks the class it names what it needs:

- ``trained`` (a :class:`Trained`, default None): it is built from a trained checkpoint; the
  spec's ``checkpoint`` (or the file a ``checkpoints`` mapping gives for ``trained.param``) goes
  to it as ``checkpoint``; a part without it takes no checkpoint.
- ``uses_device`` (default False): it runs a network, and gets the ``device`` given.
- ``config_cls`` (optional): a configuration dataclass built strictly from the options
  (:func:`epidiff.config.from_dict`); without it the options are keyword arguments of the class.

An option given as None is left to the part's default; for a learned part that is the value
stored in its checkpoint (the one it was trained with).
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable, TypeVar

from .config import from_dict
from .errors import ConfigError

__all__ = ["Trained", "Registry"]

T = TypeVar("T")


@dataclass(frozen=True)
class Trained:
    """What a part built from a trained checkpoint declares (its class attribute ``trained``).

    Attributes:
        param: the parameter naming its checkpoint in the evaluation notebooks 05 / 06 and in
            ``PartsConfig.checkpoints`` (``"ddpm_ckpt"``).
        notebook: the notebook that trains it (named when the checkpoint is missing).
    """

    param: str
    notebook: str


class Registry(dict):
    """The entries of one kind by name, in registration order (a ``dict``; for a row part, of
    classes by row-name part).

    Args:
        kind: its name in error messages (``"matcher"``, ``"refiner"``, ``"estimator"``, ``"model"``, ``"task"``).
    """

    def __init__(self, kind: str) -> None:
        super().__init__()
        self.kind = kind

    def register(self, name: str) -> Callable[[T], T]:
        """Decorator adding an entry (a part class, a task factory, a network's spec) under ``name``.

        Registering the same class or function again (the same module and qualified name, as
        after a reload of its module) replaces it.

        Raises (from the decorator):
            ConfigError: ``name`` is already registered to another entry.
        """

        def ident(obj: Any) -> tuple[Any, Any] | None:
            mod, qual = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
            return (mod, qual) if mod and qual else None

        def deco(entry: T) -> T:
            old = self.get(name)
            if old is not None and old is not entry and (ident(old) is None or ident(old) != ident(entry)):
                raise ConfigError(f"{self.kind} name {name!r} is already registered to {old!r}")
            self[name] = entry
            return entry

        return deco

    def part(self, name: str) -> type:
        """The class registered as ``name``; ConfigError listing the known names otherwise."""
        if name not in self:
            raise ConfigError(f"{self.kind}: unknown name {name!r}; known {self.kind}s are {sorted(self)}")
        return self[name]

    def trained(self, name: str) -> Trained | None:
        """The checkpoint declaration of part ``name`` (None: it takes no checkpoint)."""
        return getattr(self.part(name), "trained", None)

    def options(self, name: str) -> list[str]:
        """The option names part ``name`` accepts (``checkpoint`` and ``device`` not included)."""
        cls = self.part(name)
        config_cls = getattr(cls, "config_cls", None)
        if config_cls is not None and dataclasses.is_dataclass(config_cls):
            names = [f.name for f in dataclasses.fields(config_cls)]
        else:
            names = [p for p in inspect.signature(cls).parameters if p not in ("self", "args", "kwargs")]
        return [n for n in names if n not in ("checkpoint", "device")]

    def check_options(self, name: str, options: Mapping[str, Any], where: str) -> None:
        """ConfigError starting with ``where`` unless every key of ``options`` is an option of ``name``."""
        if not isinstance(options, Mapping):
            raise ConfigError(f"{where}: expected a mapping of options, got {type(options).__name__}")
        known = self.options(name)
        unknown = sorted(str(k) for k in options if k not in known)
        if unknown:
            raise ConfigError(f"{where}: unknown option(s) {unknown} of {self.kind} {name!r}; its options: {known}")

    def build(
        self, spec: str | Mapping[str, Any], device: str = "cpu", checkpoints: Mapping[str, str | None] | None = None
    ) -> Any:
        """Build the part a spec ``{"name": ..., "checkpoint": ..., **options}`` (or a name) names.

        Args:
            spec: the part's name and options; ``checkpoint`` only for a part that declares
                ``trained``; an option given as None is left to the part's default.
            device: given to a part that declares ``uses_device`` (unless the spec sets one).
            checkpoints: checkpoint files by parameter name (``{"ddpm_ckpt": path}``); a trained
                part whose spec gives no ``checkpoint`` gets ``checkpoints[trained.param]``.

        Raises:
            ConfigError: an unknown name (listing the known ones), a checkpoint given to a part
                that takes none, or a bad option (naming the part and its options).
        """
        opts = {"name": spec} if isinstance(spec, str) else dict(spec)
        name = opts.pop("name", None)
        if not isinstance(name, str):
            raise ConfigError(f"{self.kind}: a part spec needs a 'name', got {spec!r}")
        cls = self.part(name)
        opts = {k: v for k, v in opts.items() if v is not None}
        trained = getattr(cls, "trained", None)
        if trained is None and "checkpoint" in opts:
            raise ConfigError(f"{self.kind} {name!r}: takes no checkpoint, got {opts['checkpoint']!r}")
        if trained is not None and "checkpoint" not in opts and (checkpoints or {}).get(trained.param):
            opts["checkpoint"] = str((checkpoints or {})[trained.param])
        if getattr(cls, "uses_device", False):
            opts.setdefault("device", device)
        self.check_options(name, {k: v for k, v in opts.items() if k not in ("checkpoint", "device")}, self.kind)
        config_cls = getattr(cls, "config_cls", None)
        if config_cls is not None and dataclasses.is_dataclass(config_cls):
            return cls(from_dict(config_cls, opts))
        return cls(**opts)
