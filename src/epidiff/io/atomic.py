"""Atomic file writes (a reader never sees a half-written file) and atomic run folders.

Every writer of the suite (pose files, checkpoints, ``metrics.json``) goes through
:func:`atomic_write`: the bytes go to a temporary file in the target's own folder (same
file system, so the final ``os.replace`` is an atomic rename on POSIX and Windows), the
file is flushed and ``fsync``-ed, and only then renamed over the target. If the body of
the ``with`` block raises, the temporary file is removed and the target is left as it was.

A notebook run's outputs are one unit: :func:`run_folder` gives a temporary folder beside
``out_dir`` that replaces ``out_dir`` in one step when the run finishes (:class:`RunFolder`).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import re
import secrets
import shutil
import sys
import weakref
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from epidiff.errors import ConfigError

__all__ = ["atomic_write", "atomic_save_npy", "atomic_save_json", "run_folder", "RunFolder", "recover_run_folders",
           "remove_stale_temps"]

_MODES = {"w": "w", "wt": "w", "wb": "wb"}


def _fsync_dir(folder: Path) -> None:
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
    _fsync_dir(folder)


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


def atomic_save_json(
    path: str | os.PathLike[str], obj: Any, indent: int | None = 2, allow_nan: bool = True
) -> None:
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


# --------------------------------------------------------------------------------------------
# A notebook run's outputs as one unit
# --------------------------------------------------------------------------------------------

_ATOMIC_TMP = re.compile(r"^\..+\.(\d+)\.[0-9a-f]{8}\.tmp$")  # atomic_write's temporary files
_ACTIVE: set[str] = set()  # temporary folders of uncommitted RunFolder objects of this process


def _pid_alive(pid: int) -> bool:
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


def _rmtree(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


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
            if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
                p = Path(d) / name
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    removed.append(p)
    return removed


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic step (Linux ``renameat2``); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(a), None, str(b))


class RunFolder:
    """The outputs of one notebook run, written aside and swapped in as one unit.

    Rule: everything a run writes goes under :attr:`path`, a temporary folder
    ``<out_dir>.tmp-<pid>-<random>`` beside ``out_dir``; :meth:`commit` swaps it in place of
    ``out_dir`` (``renameat2(RENAME_EXCHANGE)`` on Linux, else rename the old folder aside,
    rename the new one in), then deletes the old one. So ``out_dir`` holds either the complete
    previous run or the complete new one, and no file of an earlier run survives a commit.
    Paths recorded in a run's files should name the final location (:meth:`final_path`).

    The exception are the files named in ``keep`` that lie under ``out_dir``: they are written
    in place, at their final path, during the run (training checkpoints and their ``.last.pt``:
    atomic per file, and where ``resume`` looks for them after a kill). The commit carries them
    over into the new folder (hard links, copies where links fail); a killed run leaves them in
    ``out_dir``. Any other file written directly into ``out_dir`` is dropped by the commit.

    Starting a run first cleans up after killed runs of the same ``out_dir``: temporary and
    old folders whose pid is dead are removed (a commit cut short between its two renames is
    finished first), as are :func:`atomic_write` temporary files of dead processes in
    ``out_dir``. Folders of a live process (a concurrent run) are never touched, and other
    ``out_dir`` names are never looked at. An uncommitted folder of this process is removed
    when its object is collected or the process exits normally, and by :meth:`abort`.
    """

    def __init__(self, out_dir: str | os.PathLike[str], keep: Iterable[str | os.PathLike[str]] = ()) -> None:
        final = Path(os.path.abspath(os.fspath(out_dir)))
        if final.name in ("", ".", ".."):
            raise ConfigError(f"out_dir: expected a folder path with a name, got {out_dir!r}")
        self.final = final
        self.keep = [Path(os.path.abspath(os.fspath(k))) for k in keep]
        final.parent.mkdir(parents=True, exist_ok=True)
        recover_run_folders(final)
        if final.exists() and not final.is_dir():
            raise ConfigError(f"out_dir: {final} exists and is not a folder")
        while True:
            tmp = final.parent / f"{final.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
            try:
                tmp.mkdir()
                break
            except FileExistsError:
                continue
        self.path = tmp
        self.committed = False
        _ACTIVE.add(str(tmp))
        self._finalizer = weakref.finalize(self, _discard, str(tmp))

    def __repr__(self) -> str:
        return f"RunFolder({str(self.final)!r}, path={str(self.path)!r}, committed={self.committed})"

    def __enter__(self) -> "RunFolder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def redirect(self, p: str | os.PathLike[str]) -> Path:
        """``p`` under ``out_dir`` -> the same path under :attr:`path`; any other path unchanged."""
        q = Path(os.path.abspath(os.fspath(p)))
        try:
            return self.path / q.relative_to(self.final)
        except ValueError:
            return q

    def final_path(self, p: str | os.PathLike[str]) -> Path:
        """``p`` under :attr:`path` -> where it will be once committed; any other path unchanged."""
        q = Path(os.path.abspath(os.fspath(p)))
        try:
            return self.final / q.relative_to(self.path)
        except ValueError:
            return q

    def _carry_kept(self) -> None:
        for k in self.keep:
            try:
                rel = k.relative_to(self.final)
            except ValueError:
                continue  # outside out_dir: never moved
            if not rel.parts or not k.exists():
                continue
            dst = self.path / rel
            if dst.exists():
                continue  # the run wrote this path itself
            dst.parent.mkdir(parents=True, exist_ok=True)
            if k.is_dir():
                shutil.copytree(k, dst, copy_function=_link_or_copy)
            else:
                _link_or_copy(k, dst)

    def commit(self) -> Path:
        """Swap the new outputs in place of ``out_dir``; returns ``out_dir``."""
        if self.committed:
            return self.final
        if not self.path.is_dir():
            raise FileNotFoundError(f"{self.path}: temporary folder of this run is gone")
        self._carry_kept()
        _fsync_dir(self.path)
        for _ in range(100):
            if self.final.exists():
                if _exchange(self.path, self.final):
                    _rmtree(self.path)  # now the previous run
                    break
                old = self.final.parent / f"{self.final.name}.old-{self.path.name.split('.tmp-', 1)[1]}"
                try:
                    os.rename(self.final, old)
                except FileNotFoundError:
                    continue  # a concurrent commit of the same out_dir is between its renames
                try:
                    os.rename(self.path, self.final)
                except OSError:
                    os.rename(old, self.final)
                    raise
                _rmtree(old)
                break
            try:
                os.rename(self.path, self.final)
                break
            except OSError as exc:  # out_dir appeared meanwhile (a concurrent commit)
                if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY, errno.EISDIR):
                    raise
        else:
            raise OSError(f"{self.final}: could not swap the new outputs in")
        _fsync_dir(self.final.parent)
        self.committed = True
        self._finalizer.detach()
        _ACTIVE.discard(str(self.path))
        return self.final

    def abort(self) -> None:
        """Drop this run's outputs; ``out_dir`` stays as it was (kept files included)."""
        if not self.committed:
            self._finalizer()


def _discard(tmp: str) -> None:
    _ACTIVE.discard(tmp)
    shutil.rmtree(tmp, ignore_errors=True)


def _link_or_copy(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


_RUN_TMP = re.compile(r"^(?P<name>.+)\.(?P<kind>tmp|old)-(?P<pid>\d+)-(?P<tok>[0-9a-f]{8})$")


def recover_run_folders(out_dir: str | os.PathLike[str]) -> list[Path]:
    """Clean up after killed runs of ``out_dir`` (see :class:`RunFolder`); returns removed paths.

    A commit killed between its two renames (``out_dir`` missing, an ``.old-`` folder left) is
    finished from its complete ``.tmp-`` folder, or else rolled back. Then every ``.tmp-`` and
    ``.old-`` folder of ``out_dir`` whose pid is dead (or, for this process, that belongs to no
    open run) is removed, as are dead processes' :func:`atomic_write` temporaries in ``out_dir``.
    """
    final = Path(os.path.abspath(os.fspath(out_dir)))
    parent = final.parent
    if not parent.is_dir():
        return []
    mine = []
    for entry in os.listdir(parent):
        m = _RUN_TMP.match(entry)
        if not m or m.group("name") != final.name:
            continue
        pid = int(m.group("pid"))
        if pid == os.getpid():  # this process: stale unless an open run owns it
            dead = str(parent / f"{final.name}.tmp-{pid}-{m.group('tok')}") not in _ACTIVE
        else:
            dead = not _pid_alive(pid)
        if dead:
            mine.append((m.group("kind"), pid, m.group("tok"), parent / entry))
    for kind, pid, tok, p in mine:
        if kind == "old" and not final.exists():
            new = parent / f"{final.name}.tmp-{pid}-{tok}"
            os.rename(new if new.is_dir() else p, final)
    removed = []
    for _, _, _, p in mine:
        if p.exists():
            _rmtree(p)
            removed.append(p)
    removed += remove_stale_temps(final, recursive=True)
    return removed


def run_folder(out_dir: str | os.PathLike[str], keep: Iterable[str | os.PathLike[str]] = ()) -> RunFolder:
    """Start a run writing to ``out_dir`` as one unit: write under ``.path``, then ``.commit()``.

    See :class:`RunFolder` for the rule (``keep``: files written in place under ``out_dir``,
    such as training checkpoints, which the commit carries over).
    """
    return RunFolder(out_dir, keep)
