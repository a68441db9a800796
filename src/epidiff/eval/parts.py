"""Build the parts of a row (matcher, refiner, estimator) from names and checkpoint paths.

Learned parts come from the training notebooks; a missing checkpoint stops the evaluation with a
message naming the notebook that writes it (docs/CONVENTIONS.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from ..errors import CheckpointError, ConfigError
from ..estimators import make_estimator
from ..matchers.base import make_matcher
from ..refiners import REFINERS as _REFINERS
from ..refiners.guard import GuardedRefiner, check_guard
from .methods import parse_method

#: Learned parts: name -> (checkpoint parameter, notebook that trains it).
LEARNED = {
    "Sparse Epi Matcher": ("matcher_ckpt", "notebooks/02_train_matcher.ipynb"),
    "DDPM": ("ddpm_ckpt", "notebooks/03_train_ddpm.ipynb"),
    "GraphDiffSVD": ("graph_ckpt", "notebooks/04_train_graph_svd.ipynb"),
    "DSAC": ("dsac_ckpt", "notebooks/04_train_graph_svd.ipynb"),
    "DFM": ("dfm_ckpt", "notebooks/04_train_graph_svd.ipynb"),
}


@dataclass(frozen=True)
class PartsConfig:
    """Checkpoint paths (the notebook parameters of the same names), the device, the refiner
    guard (``refiner_guard``: :mod:`epidiff.refiners.guard`, the largest ratio of MSAC costs at
    which a pair keeps its refined matches; None: every refiner output is used, as the paper)
    and the DDPM refiner's sampling (``ddim_steps``, ``refine_samples``: None, the checkpoint's
    ``DDPMConfig`` values; sampling needs no retraining)."""

    matcher_ckpt: str | None = None
    ddpm_ckpt: str | None = None
    graph_ckpt: str | None = None
    dsac_ckpt: str | None = None
    dfm_ckpt: str | None = None
    device: str = "cpu"
    refiner_guard: float | None = None
    ddim_steps: int | None = None
    refine_samples: int | None = None

    def __post_init__(self) -> None:
        check_guard(self.refiner_guard)
        for name in ("ddim_steps", "refine_samples"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ConfigError(f"{name}: expected null (the DDPM checkpoint's) or an integer >= 1, got {v!r}")

    def checkpoint(self, part: str) -> Path:
        """The checkpoint of a learned part; ConfigError naming the notebook when it is missing."""
        param, notebook = LEARNED[part]
        value = getattr(self, param)
        if not value or not Path(value).is_file():
            raise ConfigError(
                f"{param}: checkpoint {value!r} for '{part}' not found; it is written by {notebook} "
                f"(`make reproduce` runs it), or pass -p {param} /path/to/checkpoint.pt"
            )
        return Path(value)


def _registries():
    from .. import matchers  # noqa: F401  (importing the package registers its matchers)
    from ..estimators import learned  # noqa: F401  (importing it registers GraphDiffSVD, DSAC, DFM)
    from ..estimators import ESTIMATORS
    from ..matchers.base import MATCHERS

    return MATCHERS, ESTIMATORS


def implemented(part: str, kind: str) -> bool:
    """Whether this version of the library has the part (``kind``: matcher/refiner/estimator)."""
    matchers, estimators = _registries()
    table = {"matcher": matchers, "estimator": estimators, "refiner": REFINERS}[kind]
    return part in table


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


#: The refiner registry (:mod:`epidiff.refiners.base`; parts not in :data:`LEARNED` take no checkpoint).
REFINERS = _REFINERS


def _from_checkpoint(part: str, build, *args, **kwargs):
    """``build(*args, **kwargs)``; a CheckpointError is raised again with the parameter's name first."""
    try:
        return build(*args, **kwargs)
    except CheckpointError as exc:
        raise CheckpointError(f"{LEARNED[part][0]}: {exc}") from exc


class Parts:
    """Factories handed to :func:`epidiff.eval.pipeline.evaluate_sequence`.

    A learned part's checkpoint error (a missing or unreadable file, a checkpoint of another
    model) starts with the parameter's name: ``ddpm_ckpt: PATH: holds a 'graph_diff_svd'
    model, expected 'ddpm'``.
    """

    def __init__(self, cfg: PartsConfig) -> None:
        self.cfg = cfg
        self._matchers, self._estimators = _registries()
        #: the guarded refiners built so far (``GuardedRefiner.report`` for metrics.json)
        self.guarded: dict[str, GuardedRefiner] = {}

    def matcher(self, name: str):
        if name not in self._matchers:
            raise ConfigError(f"methods: unknown matcher {name!r}; known: {sorted(self._matchers)}")
        kwargs = {"device": self.cfg.device} if name in LEARNED or name == "XFeat" else {}
        if name in LEARNED:
            kwargs["checkpoint"] = str(self.cfg.checkpoint(name))
            return _from_checkpoint(name, make_matcher, name, **kwargs)
        return make_matcher(name, **kwargs)

    def refiner(self, name: str):
        if name not in REFINERS:
            raise ConfigError(f"methods: unknown refiner {name!r}; known: {sorted(REFINERS)}")
        if name in LEARNED:
            sampling = {"steps": self.cfg.ddim_steps, "n_samples": self.cfg.refine_samples} if name == "DDPM" else {}
            refiner = _from_checkpoint(
                name, REFINERS[name], checkpoint=str(self.cfg.checkpoint(name)), device=self.cfg.device, **sampling
            )
        else:
            refiner = REFINERS[name](device=self.cfg.device)
        if self.cfg.refiner_guard is None:
            return refiner
        self.guarded[name] = GuardedRefiner(refiner, self.cfg.refiner_guard)
        return self.guarded[name]

    def estimator(self, name: str):
        if name not in self._estimators:
            raise ConfigError(f"methods: unknown estimator {name!r}; known: {sorted(self._estimators)}")
        if name in LEARNED:
            return _from_checkpoint(
                name, make_estimator, name, checkpoint=str(self.cfg.checkpoint(name)), device=self.cfg.device
            )
        return make_estimator(name)
