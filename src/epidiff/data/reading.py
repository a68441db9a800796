"""What the dataset readers share: numeric text rows, pose rows, the pose count and the ``n_frames`` choice.

Every message names the file (and the line) and what was expected; a malformed file raises
:class:`epidiff.errors.DatasetError`, a bad ``n_frames`` :class:`epidiff.errors.ConfigError`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from epidiff.checks import is_int
from epidiff.errors import ConfigError, DatasetError

__all__ = ["parse_numbers", "numeric_rows", "pose_rows", "first_poses", "frame_count"]


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def parse_numbers(path: Path, lineno: int, label: str, fields: list[str]) -> np.ndarray:
    """The text ``fields`` of line ``lineno`` of ``path`` as float64 numbers.

    Raises:
        DatasetError: a field is not a number (``label``, e.g. ``"'P0:' "``, follows the line number).
    """
    try:
        return np.array([float(f) for f in fields], dtype=np.float64)
    except ValueError:
        bad = next(f for f in fields if not _is_float(f))
        raise DatasetError(f"{path}: line {lineno} {label}has a non-numeric value {bad!r}") from None


def numeric_rows(
    path: Path, n_fields: int, expected: str, noun: str = "numbers", comments: bool = False
) -> list[np.ndarray]:
    """The rows of a text file of ``n_fields`` numbers per line (blank lines skipped).

    Args:
        path: the file (it must exist).
        n_fields: numbers per line.
        expected: what a line holds, after "expected" in the message (e.g. ``"12 (row-major 3x4 pose)"``).
        noun: what the fields are called in the message (``"numbers"``, ``"values"``).
        comments: also skip lines whose first field starts with ``#``.

    Raises:
        DatasetError: a line with another number of fields, or a non-numeric field.
    """
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields or (comments and fields[0].startswith("#")):
            continue
        if len(fields) != n_fields:
            raise DatasetError(f"{path}: line {lineno} has {len(fields)} {noun}, expected {expected}")
        rows.append(parse_numbers(path, lineno, "", fields))
    return rows


def pose_rows(path: Path, n_fields: int, expected: str, line_text: str) -> np.ndarray:
    """The ``(N, n_fields)`` float64 rows of a pose file (one pose per line), all finite.

    Args:
        expected: what a line holds (see :func:`numeric_rows`).
        line_text: the layout in the "no poses" message (e.g. ``"12 numbers per line"``).

    Raises:
        DatasetError: a malformed line, no poses, or a pose with non-finite values.
    """
    rows = numeric_rows(path, n_fields, expected)
    if not rows:
        raise DatasetError(f"{path}: no poses found (expected {line_text})")
    M = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(M)):
        raise DatasetError(f"{path}: pose {int(np.flatnonzero(~np.isfinite(M).all(axis=1))[0])} has non-finite values")
    return M


def first_poses(T_w_c: np.ndarray, n: int, pose_path: Path, image_dir: Path) -> np.ndarray:
    """The first ``n`` poses (one per image of ``image_dir``); a pose file may hold more.

    Raises:
        DatasetError: fewer than ``n`` poses.
    """
    if len(T_w_c) < n:
        raise DatasetError(f"{pose_path}: {len(T_w_c)} poses, expected at least {n} (one per image in {image_dir})")
    return T_w_c[:n]


def frame_count(n_frames: int | None, n_all: int, image_dir: Path) -> int:
    """Frames to keep: ``n_frames`` (an int in ``1..n_all``) or all ``n_all`` when None.

    Raises:
        ConfigError: any other ``n_frames`` (the message names ``image_dir``).
    """
    if n_frames is None:
        return n_all
    if not is_int(n_frames) or not 1 <= n_frames <= n_all:
        raise ConfigError(f"n_frames: expected an int in 1..{n_all} (images in {image_dir}) or None, got {n_frames!r}")
    return int(n_frames)
