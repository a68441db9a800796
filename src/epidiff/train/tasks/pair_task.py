"""The shared skeleton of the matched-pair tasks (``"ddpm"``, ``"graph"``, ``"dsac"``, ``"dfm"``): configuration, model, the seeded split built once, padding of variable-size items.

A task derives from :class:`MatchedPairsTask`, names its configuration (``config_cls``, a
:class:`~epidiff.train.tasks.matched_pairs.MatchedPairsConfig`), its model (``model_cls``
built from ``model_config_cls`` of the ``model`` field) and implements ``_records`` (the
records of every usable pair: matched, or synthetic) and ``_dataset(train)``. Records are
built on first use, so rebuilding the model from a checkpoint never runs the matcher.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch.utils.data import Dataset

from epidiff.config import from_dict, to_dict
from epidiff.models.registry import build_network

from ..task_registry import TaskBase
from .matched_pairs import MatchedPairsConfig, matches_sha256, split_records

__all__ = ["MatchedPairsTask", "pad_stack", "length_mask"]


def pad_stack(items: list[dict[str, torch.Tensor]], key: str, n: int) -> torch.Tensor:
    """``items[k][key]`` zero-padded along their first dimension to ``n`` rows, stacked."""
    pad = torch.nn.functional.pad
    return torch.stack([pad(it[key], (0, 0) * (it[key].dim() - 1) + (0, n - it[key].shape[0])) for it in items])


def length_mask(items: list[dict[str, torch.Tensor]], key: str, n: int) -> torch.Tensor:
    """``(B, n)`` bool, True on the first ``len(items[k][key])`` entries of row ``k``."""
    return torch.stack([torch.arange(n) < it[key].shape[0] for it in items])


class MatchedPairsTask(TaskBase):
    """Shared data handling of the matched-pair tasks (module docstring)."""

    config_cls: ClassVar[type[MatchedPairsConfig]] = MatchedPairsConfig
    model_config_cls: ClassVar[type]
    model_cls: ClassVar[type[torch.nn.Module]]
    #: What, besides ``>= min_corr`` matches, makes a pair usable (the message of a too-small set).
    usable: ClassVar[str] = ""

    def __init__(self, params: dict[str, Any] | None = None) -> None:
        self.cfg = from_dict(self.config_cls, params)
        self.mcfg = from_dict(self.model_config_cls, self.cfg.model)
        self.params = to_dict(self.cfg)
        self._split: tuple[list, list] | None = None
        self._desc: dict = {}

    def build_model(self) -> torch.nn.Module:
        """``model_cls`` with the task's ``model`` configuration.

        Raises:
            ConfigError: a configuration too large for the memory, naming its field
                (:func:`epidiff.models.registry.build_network`).
        """
        return build_network(self.model_cls, self.mcfg)

    def _records(self) -> list:  # pragma: no cover - overridden
        raise NotImplementedError

    def _dataset(self, train: bool) -> Dataset:  # pragma: no cover - overridden
        raise NotImplementedError

    def split(self) -> tuple[list, list]:
        """``(train, val)`` records (built once, seeded permutation)."""
        if self._split is None:
            c = self.cfg
            self._split = split_records(
                self._records(),
                c.val_fraction,
                c.data_seed,
                f"{self.name} task: {{n}} usable pair(s) (>= {c.min_corr} matches{self.usable})",
            )
        return self._split

    def train_dataset(self) -> Dataset:
        """Training pairs, fresh noise / corruption at every access."""
        return self._dataset(True)

    def val_dataset(self) -> Dataset:
        """Held-out pairs, fixed noise / corruption."""
        return self._dataset(False)

    @staticmethod
    def unwrapped(model: torch.nn.Module) -> torch.nn.Module:
        """The model inside a DDP wrapper (``model.module``), else ``model``."""
        return model.module if hasattr(model, "module") else model

    def _describe_split(self, kind: str, **fields: Any) -> dict:
        """``kind``, data source, matcher, ``fields``, the build description, the pair names of
        both splits and a SHA-256 of the matches."""
        tr, va = self.split()
        c = self.cfg
        return {
            "kind": kind,
            "root": c.root,
            "matcher": c.matcher,
            "max_baseline": c.max_baseline,
            "sigma_px": c.sigma_px,
            **fields,
            **self._desc,
            "train_pairs": [r.name for r in tr],
            "val_pairs": [r.name for r in va],
            "sha256": matches_sha256(tr + va),
        }
