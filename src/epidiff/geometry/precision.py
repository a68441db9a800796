"""Exact geometry under mixed precision.

``torch.autocast`` runs matrix products (``@``, ``einsum``, ``bmm``) in bfloat16 / float16. That
is what mixed-precision training wants for the network layers, and wrong for geometry: pixel
coordinates of a few hundred pixels keep 8 significant bits in bfloat16 (about 1-2 px of
resolution at 300 px), and a fundamental matrix built from such products is off by percents,
which turns sub-pixel Sampson distances into several px^2.

:func:`exact_geometry` is a context manager and decorator that switches autocast off, for the
enclosed code only, on every device type where it is on; :func:`exact_float` brings a tensor of
reduced precision to float32 (float32 and float64 stay as they are). Together they make a
geometric computation give the same numbers inside an autocast region as outside it. Every
torch path of :mod:`epidiff.geometry.epipolar` and :mod:`epidiff.geometry.solvers` runs this way,
as do the geometric parts of the models and their losses.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Callable, ParamSpec, TypeVar

import torch

__all__ = ["exact_geometry", "exact_float", "REDUCED_DTYPES"]

P = ParamSpec("P")
R = TypeVar("R")

#: Floating dtypes that autocast produces and geometry must not run in.
REDUCED_DTYPES = (torch.float16, torch.bfloat16)

#: Device types whose autocast state is switched off inside :func:`exact_geometry`.
_AUTOCAST_DEVICES = ("cpu", "cuda")


def _autocast_devices() -> list[str]:
    return [dev for dev in _AUTOCAST_DEVICES if torch.is_autocast_enabled(dev)]


class exact_geometry:
    """Autocast off inside the block (or the decorated function), on every device type where it is on.

    Outside autocast this does nothing (a decorated function is called directly). Use it as
    ``with exact_geometry(): ...`` or as the decorator ``@exact_geometry()``; combine it with
    :func:`exact_float` on the inputs, whose dtype autocast may already have lowered. One
    instance serves one ``with`` block at a time (write ``exact_geometry()`` at each use).
    """

    __slots__ = ("_stack",)

    def __init__(self) -> None:
        self._stack: contextlib.ExitStack | None = None

    def __enter__(self) -> "exact_geometry":
        devices = _autocast_devices()
        if devices:
            stack = contextlib.ExitStack()
            for dev in devices:
                stack.enter_context(torch.autocast(device_type=dev, enabled=False))
            self._stack = stack
        return self

    def __exit__(self, *exc: object) -> bool:
        stack, self._stack = self._stack, None
        return bool(stack.__exit__(*exc)) if stack is not None else False

    def __call__(self, fn: Callable[P, R]) -> Callable[P, R]:
        @functools.wraps(fn)
        def exact(*args: P.args, **kwargs: P.kwargs) -> R:
            if not _autocast_devices():
                return fn(*args, **kwargs)
            with exact_geometry():
                return fn(*args, **kwargs)

        return exact


def exact_float(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32 when its dtype is float16 / bfloat16, else ``x`` itself (float64 stays)."""
    return x.float() if isinstance(x, torch.Tensor) and x.dtype in REDUCED_DTYPES else x
