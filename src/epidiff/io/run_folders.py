"""Atomic run folders: a notebook run's outputs replace the previous run's in one step.

:func:`run_folder` gives a temporary folder beside ``out_dir`` that replaces ``out_dir`` in
one step when the run finishes (:class:`RunFolder`); :func:`recover_run_folders` cleans up
after killed runs.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import re
import secrets
import shutil
import sys
import weakref
from collections.abc import Iterable
from pathlib import Path

from epidiff.errors import ConfigError

from .atomic_files import fsync_dir, pid_alive, remove_stale_temps

__all__ = ["run_folder", "RunFolder", "recover_run_folders"]

_ACTIVE: set[str] = set()  # temporary folders of uncommitted RunFolder objects of this process


def _rmtree(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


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


def _rebase(p: str | os.PathLike[str], src: Path, dst: Path) -> Path:
    """Absolute ``p`` moved from under ``src`` to the same place under ``dst``; unchanged if not under ``src``."""
    q = Path(os.path.abspath(os.fspath(p)))
    try:
        return dst / q.relative_to(src)
    except ValueError:
        return q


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
        return _rebase(p, self.final, self.path)

    def final_path(self, p: str | os.PathLike[str]) -> Path:
        """``p`` under :attr:`path` -> where it will be once committed; any other path unchanged."""
        return _rebase(p, self.path, self.final)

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
        fsync_dir(self.path)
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
        fsync_dir(self.final.parent)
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
            dead = not pid_alive(pid)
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
