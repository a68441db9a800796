"""Frame ranges: which frames of a sequence a stage trains or evaluates on.

A range is written as the notebooks and profiles write it, ``"start:stop"`` (Python slice
semantics, ``stop`` exclusive, either side may be empty), or as ``[start, stop]``; ``""`` or
``None`` is the whole sequence. Training and test frames of one sequence are kept apart by
giving each stage its range and checking them with :func:`check_disjoint`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import ConfigError

__all__ = ["FrameRange", "parse_frame_range", "apply_frame_range", "check_disjoint", "check_held_out"]

#: ``(start, stop)``; ``stop`` None is the end of the sequence.
FrameRange = tuple[int, "int | None"]


def _int(v: Any, what: str, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        try:
            if isinstance(v, str) and v.strip().lstrip("-").isdigit():
                return int(v)
        except ValueError:
            pass
        raise ConfigError(f"{name}: expected an integer {what}, got {v!r}")
    return int(v)


def parse_frame_range(value: Any, name: str = "frames") -> FrameRange | None:
    """``"a:b"`` / ``[a, b]`` / ``None`` / ``""`` -> ``(a, b)`` (``b`` None: to the end) or None (all).

    Raises:
        ConfigError: not of that form, a negative start, or ``stop <= start`` (``name`` is the
            parameter named in the message).
    """
    if value is None or (isinstance(value, str) and value.strip() == ""):
        return None
    if isinstance(value, str):
        if value.count(":") != 1:
            raise ConfigError(f"{name}: expected a frame range 'start:stop' (e.g. '0:31'), got {value!r}")
        a, b = (s.strip() for s in value.split(":"))
        start = _int(a, "start", name) if a else 0
        stop = _int(b, "stop", name) if b else None
    elif isinstance(value, (list, tuple)) and len(value) == 2:
        start = 0 if value[0] is None else _int(value[0], "start", name)
        stop = None if value[1] is None else _int(value[1], "stop", name)
    else:
        raise ConfigError(f"{name}: expected a frame range 'start:stop' or [start, stop], got {value!r}")
    if start < 0:
        raise ConfigError(f"{name}: expected start >= 0, got {start}")
    if stop is not None and stop <= start:
        raise ConfigError(f"{name}: expected stop > start, got {start}:{stop}")
    return start, stop


def apply_frame_range(seq: Any, value: Any, name: str = "frames") -> Any:
    """``seq.subset`` over the range (``seq`` unchanged for the whole sequence).

    Raises:
        ConfigError: a bad range, or one that reaches past the sequence's frames.
    """
    r = parse_frame_range(value, name)
    if r is None:
        return seq
    start, stop = r
    n = len(seq)
    if start >= n or (stop is not None and stop > n):
        raise ConfigError(
            f"{name}: range {start}:{'' if stop is None else stop} lies outside {seq.name!r} of {seq.root} ({n} frames)"
        )
    return seq.subset(start, None if stop is None else stop - start)


def check_disjoint(a: Any, b: Any, name_a: str, name_b: str) -> None:
    """Refuse two frame ranges of one sequence that share a frame (e.g. training and test frames).

    Raises:
        ConfigError: they overlap; the message names both parameters and the shared frames.
    """
    ra = parse_frame_range(a, name_a) or (0, None)
    rb = parse_frame_range(b, name_b) or (0, None)
    lo = max(ra[0], rb[0])
    hi_a = float("inf") if ra[1] is None else ra[1]
    hi_b = float("inf") if rb[1] is None else rb[1]
    hi = min(hi_a, hi_b)
    if lo < hi:
        shared = f"{lo}:{'' if hi == float('inf') else int(hi)}"
        raise ConfigError(
            f"{name_a} ({a!r}) and {name_b} ({b!r}) share frames {shared}; training frames must not be test frames"
        )


def check_held_out(train_seqs: Any, eval_seq: Any, what: str = "eval") -> None:
    """Refuse an evaluation sequence that shares image files with the training sequences.

    Frames are compared by their resolved left-image paths, so a sequence split by frame ranges
    (training frames ``0:31``, evaluation from frame 31) passes and an overlap does not.

    Raises:
        ConfigError: shared frames; the message names the sequence, the first shared frame and
            the parameters that move them apart.
    """
    train = {p.resolve() for s in train_seqs for p in map(Path, s.left_paths)}
    shared = [p for p in map(Path, eval_seq.left_paths) if p.resolve() in train]
    if shared:
        raise ConfigError(
            f"{what}: {len(shared)} frame(s) of {eval_seq.name!r} ({eval_seq.root}) are training "
            f"frames too, first {shared[0].name}; choose another sequence or set the training "
            "frame range (train_frames) and the first evaluated frame (eval_first_frame) apart"
        )
