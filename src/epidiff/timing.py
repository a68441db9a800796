"""Named timing sections inside the pipeline, recorded only when asked (``python -m epidiff.bench``).

The library marks its stages with ``with section("fine stage"): ...``; outside :func:`recording`
a section costs one global lookup and times nothing. Inside it, each section's wall-clock seconds
and call count add up per name (a section inside another counts in both)::

    with recording() as times:
        evaluate_sequence(...)
    times["fine stage"].seconds
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TypeVar

__all__ = ["SECTIONS", "Section", "recording", "section", "stage_table", "stages_spent", "timed"]

_F = TypeVar("_F", bound=Callable)

#: The sections the library marks, in pipeline order (what the benchmark's per-stage table lists).
SECTIONS = (
    "features",  # per frame: the trunk of a learned matcher, the detector of SIFT / XFeat
    "matching",  # per pair: token matching (scores, Sinkhorn, mutual test) or nearest neighbours
    "fine stage",  # per pair: the fine keypoints of the matched tokens
    "consensus fit",  # per pair: the robust E of the matches and its polish (refiner condition)
    "refiner network",  # per pair: the DDPM's reverse process
    "estimator",  # per pair: the row's estimator, pose recovery included
    "stereo scale",  # per pair: the depth of frame i (SGBM or the dataset's) and the scale
)


@dataclass
class Section:
    """Seconds and calls of one named section."""

    seconds: float = 0.0
    calls: int = 0


_active: dict[str, Section] | None = None


@contextmanager
def section(name: str) -> Iterator[None]:
    """Time the block under ``name`` while :func:`recording` is active (else a no-op)."""
    if _active is None:
        yield
        return
    rec = _active
    t0 = time.perf_counter()
    try:
        yield
    finally:
        entry = rec.setdefault(name, Section())
        entry.seconds += time.perf_counter() - t0
        entry.calls += 1


def timed(name: str) -> Callable[[_F], _F]:
    """Decorator: every call of the function is a :func:`section` named ``name``."""

    def wrap(fn: _F) -> _F:
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            with section(name):
                return fn(*args, **kwargs)

        return inner  # type: ignore[return-value]

    return wrap


@contextmanager
def recording() -> Iterator[dict[str, Section]]:
    """Record every :func:`section` entered in the block into the yielded ``{name: Section}``."""
    global _active
    outer, _active = _active, {}
    try:
        yield _active
    finally:
        _active = outer


def stages_spent(rows: Iterable[dict[str, Any]]) -> list[str]:
    """The stages (:data:`SECTIONS` and ``other``, in that order) that any of the benchmark's
    ``rows`` spends time in (0.05 ms a pair or more, what a table rounds to a visible figure)."""
    rows = list(rows)
    return [s for s in (*SECTIONS, "other") if any(r["stages_ms"].get(s, 0.0) >= 0.05 for r in rows)]


def stage_table(label: str, rows: dict[str, Any]) -> list[str]:
    """Markdown lines of one data set of ``python -m epidiff.bench``: a row per pipeline row, a
    column per stage that any row spends time in (ms / pair, :func:`stages_spent`)."""
    stages = stages_spent(rows.values())
    head = ["row", "ms / pair", "pairs / s", "speed vs SIFT + MAGSAC++", *stages]
    lines = [f"**{label}** (ms per pair)", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        ratio = r.get("ratio_to_baseline")
        cells = [name, f"{r['ms_per_pair']:.0f}", f"{r['pairs_per_s']:.2f}", "-" if ratio is None else f"{ratio:.2f}x"]
        cells += [f"{r['stages_ms'][s]:.0f}" for s in stages]
        lines.append("| " + " | ".join(cells) + " |")
    return lines
