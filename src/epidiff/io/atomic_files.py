"""Atomic file writes: a reader never sees a half-written file.

Every writer of the suite (pose files, checkpoints, ``metrics.json``) goes through
:func:`atomic_write`: the bytes go to a temporary file in the target's own folder (same
file system, so the final ``os.replace`` is an atomic rename on POSIX and Windows), the
file is flushed and ``fsync``-ed, and only then renamed over the target. If the body of
the ``with`` block raises, the temporary file is removed and the target is left as it was.
:func:`remove_stale_temps` deletes the temporary files of writers that died.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from epidiff.errors import ConfigError

__all__ = ["atomic_write", "atomic_save_npy", "atomic_save_json", "remove_stale_temps"]

_MODES = {"w": "w", "wt": "w", "wb": "wb"}


def fsync_dir(folder: Path) -> None:
    """Best-effort fsync of a folder so that the rename itself is durable (POSIX only)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "w", encoding: str = "utf-8") -> Iterator[IO[Any]]:
    """Open ``path`` for writing so that it appears complete or not at all.

    Args:
        path: target file; its folder must exist.
        mode: ``"w"``/``"wt"`` (text, ``encoding``, ``"\\n"`` line ends) or ``"wb"`` (binary).
        encoding: text encoding (ignored in binary mode).

    Yields:
        The open file object of a temporary file ``.<name>.<random>.tmp`` beside ``path``.

    Raises:
        ConfigError: ``mode`` is not a write mode listed above.
        FileNotFoundError: the target's folder does not exist.

    The temporary file is created with permissions ``0o666`` minus the umask (what a plain
    ``open`` would give), then flushed, fsync-ed and renamed over ``path`` with
    ``os.replace``. On an exception inside the block it is deleted and ``path`` is untouched.
    """
    if mode not in _MODES:
        raise ConfigError(f"mode: expected one of {sorted(_MODES)}, got {mode!r}")
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: folder of {target.name!r} does not exist")
    tmp = folder / f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        if _MODES[mode] == "wb":
            fh: IO[Any] = os.fdopen(fd, "wb")
        else:
            fh = os.fdopen(fd, "w", encoding=encoding, newline="\n")
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    try:
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(folder)


def atomic_save_npy(path: str | os.PathLike[str], array: np.ndarray) -> None:
    """Save one array in ``.npy`` format atomically (no pickles; the name is kept as given)."""
    arr = np.asarray(array)
    if arr.dtype == object:
        raise ConfigError("array: expected a numeric array, got dtype object (would need pickle)")
    with atomic_write(path, "wb") as fh:
        np.save(fh, arr, allow_pickle=False)


def _json_default(obj: Any) -> Any:
    """Turn numpy scalars/arrays and paths into plain JSON values."""
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def atomic_save_json(path: str | os.PathLike[str], obj: Any, indent: int | None = 2, allow_nan: bool = True) -> None:
    """Write ``obj`` as JSON atomically (numpy scalars/arrays and paths are converted).

    Args:
        path: target ``.json`` file.
        obj: JSON-able object (dicts, lists, numbers, strings, numpy values, paths).
        indent: pretty-print indent; ``None`` for one line.
        allow_nan: write NaN/Infinity as the non-standard tokens Python's ``json`` reads back
            (``False`` raises ``ValueError`` on them instead).
    """
    text = json.dumps(obj, indent=indent, allow_nan=allow_nan, default=_json_default)
    with atomic_write(path, "w") as fh:
        fh.write(text + "\n")


_ATOMIC_TMP = re.compile(r"^\..+\.(\d+)\.[0-9a-f]{8}\.tmp$")  # atomic_write's temporary files


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine (a zombie counts as alive)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return True
    return True


def remove_stale_temps(folder: str | os.PathLike[str], recursive: bool = False) -> list[Path]:
    """Delete :func:`atomic_write` temporary files left in ``folder`` by processes that died.

    Only files whose writer's pid no longer exists are removed (a live writer's file stays).
    Returns the removed paths.
    """
    root = Path(folder)
    if not root.is_dir():
        return []
    removed = []
    walker = os.walk(root) if recursive else [(str(root), [], os.listdir(root))]
    for d, _, files in walker:
        for name in files:
            m = _ATOMIC_TMP.match(name)
            if m and int(m.group(1)) != os.getpid() and not pid_alive(int(m.group(1))):
                p = Path(d) / name
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    removed.append(p)
    return removed
