"""Command-line error reporting shared by the suite's entry points.

A bad argument or an :class:`~epidiff.errors.EpidiffError` (bad parameter, data or checkpoint)
ends a command with ONE line ``PROG: error: MESSAGE`` on stderr and exit status 2, never a
traceback; any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Callable
from typing import TypeVar

from .errors import EpidiffError

__all__ = ["ArgumentParser", "one_line", "reports_errors"]

F = TypeVar("F", bound=Callable[..., int])


def one_line(message: object) -> str:
    """``message`` as one line (runs of whitespace, newlines included, become one space)."""
    return " ".join(str(message).split())


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors are one line (no usage block), exit status 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {one_line(message)} (--help for usage)\n")


def reports_errors(prog: str) -> Callable[[F], F]:
    """Decorate a ``main(argv) -> int``: an EpidiffError prints ``PROG: error: MESSAGE`` and returns 2."""

    def wrap(main: F) -> F:
        @functools.wraps(main)
        def run(*args, **kwargs) -> int:
            try:
                return main(*args, **kwargs)
            except EpidiffError as exc:
                print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
                return 2

        return run  # type: ignore[return-value]

    return wrap
