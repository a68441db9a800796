"""A tiny real regression task: the smallest complete example of the trainer's ``Task`` protocol.

The training tests' task (checkpoints, resumption, DDP); it lives with the tests, registered
as ``"toy"`` when this module is imported.

Data: ``x ~ N(0, I)`` in ``R^dim_in`` and ``y = tanh(x) W + b + noise * N(0, I)`` in
``R^dim_out`` with ``W, b`` drawn from ``data_seed`` (so the best achievable validation MSE is
about ``noise**2``). Model: a one-hidden-layer MLP with optional dropout. Loss: per-sample
mean squared error over the output dimensions, shape ``(B,)``, so the trainer's batch mean is
the mean over samples and the DDP gradient average equals the combined-batch gradient.

Run it from the command line, with this folder on ``PYTHONPATH``::

    python -m epidiff.train toy --import toy_task --set train.ckpt_out=outputs/toy/toy.pt --set train.epochs=5
    torchrun --nproc_per_node=2 -m epidiff.train toy --import toy_task --set train.ckpt_out=outputs/toy/toy.pt
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, TensorDataset

from epidiff.checks import require_ints
from epidiff.config import from_dict, to_dict
from epidiff.errors import ConfigError

from epidiff.train import TaskBase, register_task

__all__ = ["ToyConfig", "ToyRegressionTask"]


@dataclass(frozen=True)
class ToyConfig:
    """Parameters of the toy task.

    Attributes:
        n_train: training samples.
        n_val: validation samples.
        dim_in: input dimension.
        dim_out: output dimension.
        hidden: hidden units of the MLP.
        noise: standard deviation of the additive target noise.
        dropout: dropout probability after the hidden layer (exercises the RNG in training).
        data_seed: seed of the data and of the true ``W, b``.
    """

    n_train: int = 64
    n_val: int = 16
    dim_in: int = 4
    dim_out: int = 2
    hidden: int = 16
    noise: float = 0.05
    dropout: float = 0.0
    data_seed: int = 0

    def __post_init__(self) -> None:
        require_ints(self, ("n_train", "n_val", "dim_in", "dim_out", "hidden"), "ToyConfig.")
        if not isinstance(self.noise, (int, float)) or self.noise < 0:
            raise ConfigError(f"ToyConfig.noise: expected a number >= 0, got {self.noise!r}")
        if not isinstance(self.dropout, (int, float)) or not 0 <= self.dropout < 1:
            raise ConfigError(f"ToyConfig.dropout: expected a number in [0, 1), got {self.dropout!r}")


class ToyRegressionTask(TaskBase):
    """Synthetic regression ``y = tanh(x) W + b + noise`` learnt by a small MLP (see module doc)."""

    name = "toy"

    def __init__(self, params: dict[str, Any] | None = None) -> None:
        self.cfg = from_dict(ToyConfig, params)
        self.params = to_dict(self.cfg)
        c = self.cfg
        rng = np.random.default_rng(c.data_seed)
        self.W = rng.normal(size=(c.dim_in, c.dim_out))
        self.b = rng.normal(size=c.dim_out)
        self._x = {s: rng.normal(size=(n, c.dim_in)) for s, n in (("train", c.n_train), ("val", c.n_val))}
        self._y = {
            s: np.tanh(x) @ self.W + self.b + c.noise * rng.normal(size=(len(x), c.dim_out)) for s, x in self._x.items()
        }

    def _dataset(self, split: str) -> Dataset:
        return TensorDataset(torch.from_numpy(self._x[split]).float(), torch.from_numpy(self._y[split]).float())

    def build_model(self) -> torch.nn.Module:
        """MLP ``dim_in -> hidden (tanh, dropout) -> dim_out``."""
        c = self.cfg
        return torch.nn.Sequential(
            torch.nn.Linear(c.dim_in, c.hidden),
            torch.nn.Tanh(),
            torch.nn.Dropout(float(c.dropout)),
            torch.nn.Linear(c.hidden, c.dim_out),
        )

    def train_dataset(self) -> Dataset:
        """``n_train`` pairs ``(x (dim_in,), y (dim_out,))`` float32."""
        return self._dataset("train")

    def val_dataset(self) -> Dataset:
        """``n_val`` held-out pairs, same distribution."""
        return self._dataset("val")

    def loss(self, model: torch.nn.Module, batch: Any) -> dict[str, torch.Tensor]:
        """Per-sample losses of a batch ``[x (B, dim_in), y (B, dim_out)]``.

        Returns:
            ``total`` = ``mse`` (B,) mean squared error over outputs, and ``mae`` (B,).
        """
        x, y = batch
        err = model(x) - y
        mse = err.square().mean(dim=1)
        return {"total": mse, "mse": mse, "mae": err.abs().mean(dim=1)}

    def describe_data(self) -> dict:
        """Generator parameters and a SHA-256 of the generated arrays."""
        h = hashlib.sha256()
        for s in ("train", "val"):
            h.update(np.ascontiguousarray(self._x[s]).tobytes())
            h.update(np.ascontiguousarray(self._y[s]).tobytes())
        return {"kind": "synthetic regression y = tanh(x) W + b + noise", **self.params, "sha256": h.hexdigest()}


@register_task("toy")
def make_toy_task(params: dict[str, Any]) -> ToyRegressionTask:
    """Factory registered as ``"toy"``."""
    return ToyRegressionTask(params)
