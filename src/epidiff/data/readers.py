"""The layout -> reader table: how each dataset layout on disk becomes :class:`StereoSequence` objects.

A reader is one function ``open(spec) -> [StereoSequence]`` that reads the sequences of one root
described by a :class:`epidiff.data.roots.RootSpec` (``spec.root`` not yet resolved: use
:func:`epidiff.paths.resolve`), registered under its layout name by one line::

    @register_reader("euroc")
    def open_euroc_root(spec): ...

:func:`epidiff.data.roots.open_root` looks the layout up here, applies the spec's ``n_frames``
and ``frames``, checks the poses and attaches the depth of every sequence, so a reader only lists
files and reads calibration and poses. ``normalize`` (optional) checks the spec's fields for the
layout when the spec is built and returns the normalised values of the fields it rewrites (e.g.
sequence ids ``9`` -> ``"09"``); ``missing`` names, for error messages, where the layout keeps a
sequence's dataset depth and its right images.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from ..errors import ConfigError

__all__ = ["Reader", "READERS", "register_reader", "get_reader", "import_readers"]

F = TypeVar("F", bound=Callable[..., Any])


@dataclass(frozen=True)
class Reader:
    """One registered layout.

    Attributes:
        layout: the layout name (``RootSpec.layout``).
        open: ``open(spec) -> [StereoSequence]``, the sequences of the root (all frames).
        normalize: ``normalize(spec) -> {field: value}``: raises ConfigError for fields that do not
            apply to the layout, returns the normalised values of the fields it rewrites; None:
            every field is taken as given.
        missing: ``(depth, right)``: where a sequence of this layout keeps its dataset depth and
            its right images, as error messages name them.
    """

    layout: str
    open: Callable[[Any], list]
    normalize: Callable[[Any], Mapping[str, Any]] | None = None
    missing: tuple[str, str] = ("depth files", "right images")


#: Every registered layout, in registration order (the built-in readers: ``epidiff.data.roots``).
READERS: dict[str, Reader] = {}


def register_reader(
    layout: str,
    normalize: Callable[[Any], Mapping[str, Any]] | None = None,
    missing: tuple[str, str] = ("depth files", "right images"),
) -> Callable[[F], F]:
    """Decorator registering ``open(spec) -> [StereoSequence]`` as the reader of ``layout``.

    Args:
        layout: the layout name specs give as ``layout``.
        normalize, missing: as in :class:`Reader`.

    Raises (from the decorator):
        ConfigError: ``layout`` is already registered to another function (the same function
            imported again is accepted).
    """
    if not isinstance(layout, str) or not layout:
        raise ConfigError(f"register_reader: expected a layout name, got {layout!r}")

    def deco(fn: F) -> F:
        old = READERS.get(layout)
        same = old is not None and (old.open.__module__, old.open.__qualname__) == (fn.__module__, fn.__qualname__)
        if old is not None and not same:
            raise ConfigError(f"reader layout {layout!r} is already registered to {old.open!r}")
        READERS[layout] = Reader(layout, fn, normalize, tuple(missing))  # type: ignore[arg-type]
        return fn

    return deco


def get_reader(layout: str, name: str = "layout") -> Reader:
    """The reader registered for ``layout``.

    Raises:
        ConfigError: no reader has that layout (the message names ``name`` and the layouts known).
    """
    reader = READERS.get(layout) if isinstance(layout, str) else None
    if reader is None:
        raise ConfigError(
            f"{name}: expected one of {sorted(READERS)} (or a layout registered with "
            f"epidiff.data.readers.register_reader), got {layout!r}"
        )
    return reader


def import_readers(modules: str, name: str = "readers") -> list[str]:
    """Import the modules named in ``modules`` (separated by ``;``), each registering its readers.

    A reader outside the package (a module on ``PYTHONPATH``) becomes a layout this way, e.g. the
    ``readers`` parameter of notebook 05.

    Args:
        modules: module names such as ``"my_readers"`` or ``"pkg.euroc"``; ``""``: none.
        name: the parameter named in a message.

    Returns:
        The module names imported, in order.

    Raises:
        ConfigError: ``modules`` is not text, or a module cannot be imported (names it and why).
    """
    if not isinstance(modules, str):
        raise ConfigError(f"{name}: expected module names separated by ';', got {modules!r}")
    names = [m.strip() for m in modules.split(";") if m.strip()]
    for module in names:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ConfigError(
                f"{name}: cannot import reader module {module!r} ({exc}); put its folder on PYTHONPATH"
            ) from exc
    return names
