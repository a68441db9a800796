"""Build the parts of a row (matcher, refiner, estimator) from specs.

Every part is built from one spec ``{"name": ..., "checkpoint": ..., **options}`` by the class
its registry holds under that name (:meth:`epidiff.registry.Registry.build`); the class declares
what it needs: a checkpoint (``trained``: the parameter naming the file and the notebook that
writes it) and a device (``uses_device``). The options of a part (``PartsConfig.options``,
notebooks 05 / 06 ``part_options``) are its sampling and inference settings: one left out, or
None, is the part's default, for a learned part the value its checkpoint was trained with, so
changing one needs no retraining. A missing checkpoint stops the evaluation with a message
naming the notebook that writes it (docs/CONVENTIONS.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from ..errors import CheckpointError, ConfigError
from ..refiners import REFINERS as _REFINERS
from ..refiners.guard import GuardedRefiner, check_guard
from ..registry import Registry
from .methods import parse_method

__all__ = ["PartsConfig", "Parts", "registries", "checkpoint_params", "implemented", "split_available", "REFINERS"]

#: The refiner registry (:mod:`epidiff.refiners.base`).
REFINERS = _REFINERS


def registries() -> dict[str, Registry]:
    """The registry of every kind of row part: ``{"matcher": ..., "refiner": ..., "estimator": ...}``."""
    from .. import matchers  # noqa: F401  (importing the package registers its matchers)
    from ..estimators import learned  # noqa: F401  (importing it registers GraphDiffSVD, DSAC, DFM)
    from ..estimators import ESTIMATORS
    from ..matchers.base import MATCHERS

    return {"matcher": MATCHERS, "refiner": REFINERS, "estimator": ESTIMATORS}


def checkpoint_params() -> dict[str, str]:
    """Checkpoint parameter -> the notebook that writes it, over every part declaring ``trained``."""
    return {
        t.param: t.notebook for reg in registries().values() for name in reg if (t := reg.trained(name)) is not None
    }


def _part_kind(name: str) -> tuple[str, Registry]:
    for kind, reg in registries().items():
        if name in reg:
            return kind, reg
    known = {kind: sorted(reg) for kind, reg in registries().items()}
    raise ConfigError(f"part_options: unknown part {name!r}; known parts: {known}")


@dataclass(frozen=True)
class PartsConfig:
    """How the parts of the rows are built.

    Attributes:
        device: where the parts that declare ``uses_device`` run.
        checkpoints: checkpoint files by parameter name (``{"ddpm_ckpt": path, ...}``: the
            notebook parameters of the same names, :func:`checkpoint_params`).
        options: options by part name (``{"DDPM": {"ddim_steps": 5}, "LO-RANSAC":
            {"threshold_px": 1.5}}``: notebooks 05 / 06 ``part_options``); an option left out or
            None is the part's default, for a learned part its checkpoint's value.
        refiner_guard: :mod:`epidiff.refiners.guard`, the largest ratio of MSAC costs at which a
            pair keeps its refined matches; None: every refiner output is used, as the paper.
    """

    device: str = "cpu"
    checkpoints: Mapping[str, str | None] = field(default_factory=dict)
    options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    refiner_guard: float | None = None

    def __post_init__(self) -> None:
        check_guard(self.refiner_guard)
        if not isinstance(self.checkpoints, Mapping):
            raise ConfigError(f"checkpoints: expected a mapping of parameter -> path, got {self.checkpoints!r}")
        known = checkpoint_params()
        unknown = sorted(str(k) for k in self.checkpoints if k not in known)
        if unknown:
            raise ConfigError(f"checkpoints: unknown checkpoint parameter(s) {unknown}; known: {sorted(known)}")
        for param, value in self.checkpoints.items():
            if value is not None and not isinstance(value, (str, Path)):
                raise ConfigError(f"{param}: expected a checkpoint path (text), got {value!r}")
        if not isinstance(self.options, Mapping):
            raise ConfigError(f"part_options: expected a mapping of part name -> options, got {self.options!r}")
        for name, opts in self.options.items():
            _, reg = _part_kind(name)
            reg.check_options(name, opts if opts is not None else {}, f"part_options[{name!r}]")

    def checkpoint(self, param: str, part: str) -> Path:
        """The checkpoint of a learned part; ConfigError naming the notebook when it is missing."""
        value = self.checkpoints.get(param)
        if not value or not Path(value).is_file():
            notebook = checkpoint_params()[param]
            raise ConfigError(
                f"{param}: checkpoint {value!r} for '{part}' not found; it is written by {notebook} "
                f"(`make reproduce` runs it), or pass -p {param} /path/to/checkpoint.pt"
            )
        return Path(value)


def implemented(part: str, kind: str) -> bool:
    """Whether this version of the library has the part (``kind``: matcher/refiner/estimator)."""
    return part in registries()[kind]


def split_available(rows: Iterable[str]) -> tuple[list[str], list[str]]:
    """Rows whose every part exists in this library version, and the rest."""
    ok, missing = [], []
    for name in rows:
        s = parse_method(name)
        has = (
            implemented(s.matcher, "matcher")
            and implemented(s.estimator, "estimator")
            and (s.refiner is None or implemented(s.refiner, "refiner"))
        )
        (ok if has else missing).append(name)
    return ok, missing


class Parts:
    """Factories handed to :func:`epidiff.eval.pipeline.evaluate_sequence`.

    A learned part's checkpoint error (a missing or unreadable file, a checkpoint of another
    model) starts with the parameter's name: ``ddpm_ckpt: PATH: holds a 'graph_diff_svd'
    model, expected 'ddpm'``.
    """

    def __init__(self, cfg: PartsConfig) -> None:
        self.cfg = cfg
        self._registries = registries()
        #: the guarded refiners built so far (``GuardedRefiner.report`` for metrics.json)
        self.guarded: dict[str, GuardedRefiner] = {}

    def spec(self, kind: str, name: str) -> dict[str, Any]:
        """The spec part ``name`` of ``kind`` is built from: its options and, where it declares
        ``trained``, its checkpoint (ConfigError naming the notebook that writes a missing one)."""
        reg = self._registries[kind]
        if name not in reg:
            raise ConfigError(f"methods: unknown {kind} {name!r}; known: {sorted(reg)}")
        spec: dict[str, Any] = {"name": name, **(self.cfg.options.get(name) or {})}
        trained = reg.trained(name)
        if trained is not None:
            spec["checkpoint"] = str(self.cfg.checkpoint(trained.param, name))
        return spec

    def build(self, kind: str, name: str) -> Any:
        """Part ``name`` of ``kind`` built from :meth:`spec`; a CheckpointError is raised again
        with the checkpoint parameter's name first."""
        spec = self.spec(kind, name)
        reg = self._registries[kind]
        try:
            return reg.build(spec, device=self.cfg.device)
        except CheckpointError as exc:
            trained = reg.trained(name)
            if trained is None:
                raise
            raise CheckpointError(f"{trained.param}: {exc}") from exc

    def matcher(self, name: str) -> Any:
        """The matcher ``name``."""
        return self.build("matcher", name)

    def refiner(self, name: str) -> Any:
        """The refiner ``name``, wrapped in the refiner guard when ``refiner_guard`` is set."""
        refiner = self.build("refiner", name)
        if self.cfg.refiner_guard is None:
            return refiner
        self.guarded[name] = GuardedRefiner(refiner, self.cfg.refiner_guard)
        return self.guarded[name]

    def estimator(self, name: str) -> Any:
        """The estimator ``name``."""
        return self.build("estimator", name)
