"""Atomic run folders: a notebook run's outputs replace the previous run's in one step.

:func:`run_folder` checks ``out_dir`` (:mod:`epidiff.io.run_checks`: only an empty folder or a
previous run of the same notebook is ever replaced) and gives a temporary folder beside it that
replaces ``out_dir`` in one step when the run finishes (:class:`RunFolder`);
:func:`recover_run_folders` cleans up after killed runs.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import json
import os
import re
import secrets
import shutil
import sys
import weakref
from pathlib import Path

from epidiff.errors import ConfigError
from epidiff.paths import repo_root

from .atomic_files import atomic_save_json, atomic_write, fsync_dir, pid_alive, remove_stale_temps
from .run_checks import MARKER, check_notebook, check_replaceable, resolve_file_prefix, resolve_out_dir, run_files

__all__ = ["run_folder", "RunFolder", "recover_run_folders", "published_files", "sha256_file"]

_ACTIVE: set[str] = set()  # temporary folders of uncommitted RunFolder objects of this process
_PUBLISHED = ".{}.epidiff-published.json"  # beside files published outside out_dir: their hashes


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


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_record(path: Path) -> dict[str, list[str]]:
    """``{file name: [accepted sha256, ...]}`` of a publish record (empty when absent or unreadable)."""
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return {}
    files = rec.get("files") if isinstance(rec, dict) else None
    return {k: list(v) for k, v in files.items() if isinstance(v, list)} if isinstance(files, dict) else {}


def _check_overwritable(dest: Path, param: str) -> None:
    """An existing ``dest`` may be replaced only when a run of the suite wrote it, as it is now."""
    if not dest.exists() and not dest.is_symlink():
        return
    record = dest.parent / _PUBLISHED.format(dest.stem)
    if dest.is_file() and not dest.is_symlink() and sha256_file(dest) in _read_record(record).get(dest.name, []):
        return
    raise ConfigError(
        f"{param}: {dest} exists and no run of this suite wrote it as it is now (no matching hash in "
        f"{record}); move it away or give another {param}"
    )


class RunFolder:
    """The outputs of one notebook run, written aside and swapped in as one unit.

    Rule: everything a run writes goes under :attr:`path`, a temporary folder
    ``<out_dir>.tmp-<pid>-<random>`` beside ``out_dir``; :meth:`commit` swaps it in place of
    ``out_dir`` (``renameat2(RENAME_EXCHANGE)`` on Linux, else rename the old folder aside,
    rename the new one in), then deletes the old one. So ``out_dir`` holds either the complete
    previous run or the complete new one, and no file of an earlier run survives a commit.
    Paths recorded in a run's files should name the final location (:meth:`final_path`).

    Only a folder that is empty or holds a previous run of the same notebook is ever replaced
    (:mod:`epidiff.io.run_checks`); ``out_dir`` is checked when the run starts and again just
    before the swap. Every commit writes the marker ``.epidiff-run.json`` into the new folder:
    the notebook and every file of the run.

    Training writes its checkpoints beside the run folder, in :attr:`resume_dir`
    (``<out_dir>.resume/``, :meth:`train_path`), where a killed run's ``.last.pt`` waits for
    ``resume``; :meth:`adopt` links the best checkpoint into the run folder. Files that belong
    outside ``out_dir`` (a ``table_out`` elsewhere, :meth:`place`) are written inside the run
    folder, under ``<param>/``, and copied out after the swap, from the committed folder; their
    SHA-256 is recorded in the marker and in ``metrics.json`` (``published``) before the swap,
    and in a record beside them, so a copy another run overwrote is detected.

    Starting a run first cleans up after killed runs of the same ``out_dir``: temporary and
    old folders whose pid is dead are removed (a commit cut short between its two renames is
    finished first), as are :func:`atomic_write` temporary files of dead processes in
    ``out_dir``. Folders of a live process (a concurrent run) are never touched, and other
    ``out_dir`` names are never looked at. An uncommitted folder of this process is removed
    when its object is collected or the process exits normally, and by :meth:`abort`.

    Args:
        out_dir: the run's folder; relative paths are under ``base``.
        notebook: the notebook whose run this is (e.g. ``"05_eval_kitti"``), named in the marker.
        base: folder relative paths are under and that is never replaced (default: the
            repository root).
        param: the parameter name the errors give.

    Raises:
        ConfigError: ``out_dir`` is refused (see :mod:`epidiff.io.run_checks`).
    """

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        notebook: str,
        *,
        base: str | os.PathLike[str] | None = None,
        param: str = "out_dir",
    ) -> None:
        self.notebook = check_notebook(notebook)
        self.base = Path(os.path.abspath(base)) if base is not None else repo_root()
        self.param = param
        self._shown = os.fspath(out_dir) if isinstance(out_dir, (str, os.PathLike)) else str(out_dir)
        final = resolve_out_dir(out_dir, self.base, param)
        self.final = final
        check_replaceable(final, self.notebook, param, self._shown)  # before anything is touched
        final.parent.mkdir(parents=True, exist_ok=True)
        recover_run_folders(final)
        check_replaceable(final, self.notebook, param, self._shown)  # a commit cut short is finished
        while True:
            tmp = final.parent / f"{final.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
            try:
                tmp.mkdir()
                break
            except FileExistsError:
                continue
        self.path = tmp
        self.committed = False
        self._staged: dict[str, Path] = {}  # param -> destination prefix outside out_dir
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

    @property
    def resume_dir(self) -> Path:
        """``<out_dir>.resume/`` beside ``out_dir``: where training keeps its checkpoints."""
        return self.final.parent / f"{self.final.name}.resume"

    def _abs(self, p: str | os.PathLike[str]) -> Path:
        q = Path(os.fspath(p)).expanduser()
        q = q if q.is_absolute() else self.base / q
        return Path(os.path.realpath(q.parent)) / q.name

    def redirect(self, p: str | os.PathLike[str]) -> Path:
        """``p`` under ``out_dir`` -> the same path under :attr:`path`; any other path unchanged."""
        return _rebase(p, self.final, self.path)

    def final_path(self, p: str | os.PathLike[str]) -> Path:
        """``p`` under :attr:`path` -> where it will be once committed; any other path unchanged."""
        return _rebase(p, self.path, self.final)

    def train_path(self, ckpt: str | os.PathLike[str], resume: bool, param: str = "train.ckpt_out") -> Path:
        """Where training writes the checkpoint ``ckpt`` (its ``<stem>.last.pt`` beside it).

        Args:
            ckpt: the checkpoint parameter (relative: under ``base``).
            resume: the run resumes (``train.resume``); when False, this checkpoint's files left
                in :attr:`resume_dir` by an earlier run are removed first, so the run starts afresh.
            param: the parameter name the errors give.

        Returns:
            For ``ckpt`` under ``out_dir``: the same place under :attr:`resume_dir`, beside the run
            folder, so a killed run leaves ``out_dir`` as it was and its ``.last.pt`` for resume;
            :meth:`adopt` then puts the best one into the run folder. Any other ``ckpt``: itself
            (written in place, outside the run's unit).
        """
        if not isinstance(resume, bool):
            raise ConfigError(f"train.resume: expected true or false, got {resume!r}")
        expect = "expected a checkpoint file path such as outputs/default/02_train_matcher/matcher.pt"
        p = resolve_file_prefix(ckpt, self.base, param, expect)
        try:
            rel = p.relative_to(self.final)
        except ValueError:
            return p
        if not rel.parts:
            raise ConfigError(f"{param}: {p} is out_dir itself; {expect}")
        work = self.resume_dir / rel
        last = work.with_name(f"{work.stem}.last.pt")  # epidiff.train.checkpoint.last_path_for
        work.parent.mkdir(parents=True, exist_ok=True)
        if not resume:
            for f in (work, last):
                f.unlink(missing_ok=True)
        elif not last.exists():  # an earlier version kept the .last.pt inside out_dir
            legacy = p.with_name(f"{p.stem}.last.pt")
            if legacy.is_file():
                _link_or_copy(legacy, last)
        return work

    def adopt(self, src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> Path:
        """Put the file ``src`` (a checkpoint of :meth:`train_path`) into the run at ``dst``'s place.

        Args:
            src: the file to take over (a hard link, a copy where links fail).
            dst: its path under ``out_dir`` (the checkpoint parameter, relative: under ``base``).

        Returns:
            Its path under :attr:`path`; ``src`` itself when ``dst`` is not under ``out_dir``.
        """
        src_p, dst_p = Path(src), self._abs(dst)
        target = self.redirect(dst_p)
        if target == dst_p:
            return src_p
        if not src_p.is_file():
            raise FileNotFoundError(f"{src_p}: no such checkpoint (no epoch improved the validation loss?)")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.unlink(missing_ok=True)
        _link_or_copy(src_p, target)
        return target

    def place(
        self,
        p: str | os.PathLike[str],
        param: str = "table_out",
        suffixes: tuple[str, ...] = (".json", ".csv", ".md", ".tex"),
    ) -> Path:
        """Where the run writes the files of prefix ``p`` (``p.with_suffix(s)`` for ``suffixes``).

        Under ``out_dir``: the same place under :attr:`path`. Elsewhere: ``<path>/<param>/<name>``,
        copied to ``p``'s folder after the swap (see the class docstring); an existing file there
        that no run of the suite wrote is refused now, before any work.

        Raises:
            ConfigError: ``p`` names a folder (``/``, an existing folder, ...), a second prefix
                for the same ``param``, or would overwrite a file the suite did not write.
        """
        dest = resolve_file_prefix(p, self.base, param)
        if dest == self.final or dest in self.final.parents:
            raise ConfigError(
                f"{param}: {dest} is out_dir or a folder above it; expected a file prefix such as "
                f"{self.final / 'table1_kitti'}"
            )
        target = self.redirect(dest)
        if target != dest:
            return target
        if param in self._staged:
            raise ConfigError(f"{param}: placed twice in one run ({self._staged[param]} and {dest})")
        for s in suffixes:
            _check_overwritable(dest.with_suffix(s), param)
        self._staged[param] = dest
        return self.path / param / dest.name

    def _published(self) -> dict[str, dict[str, str]]:
        """``{param: {destination: sha256}}`` of the staged files of :meth:`place`."""
        out: dict[str, dict[str, str]] = {}
        for param, dest in self._staged.items():
            d = self.path / param
            names = sorted(f.name for f in d.iterdir() if f.is_file()) if d.is_dir() else []
            out[param] = {str(dest.parent / n): sha256_file(d / n) for n in names}
        return out

    def _record(self, published: dict[str, dict[str, str]]) -> None:
        """The marker, and ``published`` in ``metrics.json``, written into the run before the swap."""
        metrics = self.path / "metrics.json"
        if published and metrics.is_file():
            m = json.loads(metrics.read_text(encoding="utf-8"))
            if isinstance(m, dict):
                atomic_save_json(metrics, {**m, "published": published})
        files = [f for f in run_files(self.path) if f != MARKER]
        atomic_save_json(self.path / MARKER, {"notebook": self.notebook, "files": files, "published": published})

    def _publish(self, published: dict[str, dict[str, str]]) -> None:
        """Copy the staged files out of the committed folder, each file atomically; the record
        beside them accepts the old and the new hashes while copying, then the new ones."""
        for param, files in published.items():
            dest = self._staged[param]
            record = dest.parent / _PUBLISHED.format(dest.stem)
            old = _read_record(record)
            new = {Path(d).name: [h] for d, h in files.items()}
            both = {n: sorted(set(old.get(n, [])) | set(h)) for n, h in new.items()}
            dest.parent.mkdir(parents=True, exist_ok=True)
            atomic_save_json(record, {"run": str(self.final), "notebook": self.notebook, "files": both})
            for d in files:
                _copy_atomic(self.final / param / Path(d).name, Path(d))
            atomic_save_json(record, {"run": str(self.final), "notebook": self.notebook, "files": new})

    def commit(self) -> Path:
        """Swap the new outputs in place of ``out_dir``, then publish placed files; returns ``out_dir``.

        Raises:
            ConfigError: ``out_dir`` changed since the start into a folder a run may not replace;
                the new outputs are left in :attr:`path`.
        """
        if self.committed:
            return self.final
        if not self.path.is_dir():
            raise FileNotFoundError(f"{self.path}: temporary folder of this run is gone")
        try:
            check_replaceable(self.final, self.notebook, self.param, self._shown)
        except ConfigError as exc:
            self._finalizer.detach()
            raise ConfigError(f"{exc} (this run's outputs are kept in {self.path})") from None
        published = self._published()
        for param, files in published.items():
            for d in files:
                _check_overwritable(Path(d), param)
        self._record(published)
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
        self._publish(published)
        return self.final

    def abort(self) -> None:
        """Drop this run's outputs; ``out_dir`` stays as it was."""
        if not self.committed:
            self._finalizer()


def _copy_atomic(src: Path, dst: Path) -> None:
    with open(src, "rb") as fin, atomic_write(dst, "wb") as fout:
        shutil.copyfileobj(fin, fout)


def published_files(out_dir: str | os.PathLike[str]) -> dict[str, tuple[str, str | None]]:
    """The files a committed run published outside ``out_dir``: ``{path: (recorded, current)}``.

    ``recorded`` is the SHA-256 the run's marker holds, ``current`` that of the file now (None:
    missing); they differ when the copy was not finished or another run overwrote it.
    """
    marker = Path(out_dir) / MARKER
    try:
        published = json.loads(marker.read_text(encoding="utf-8")).get("published") or {}
    except (OSError, ValueError, AttributeError):
        return {}
    out = {}
    for files in published.values():
        for d, h in files.items():
            out[d] = (h, sha256_file(d) if Path(d).is_file() else None)
    return out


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


def run_folder(
    out_dir: str | os.PathLike[str],
    notebook: str,
    *,
    base: str | os.PathLike[str] | None = None,
    param: str = "out_dir",
) -> RunFolder:
    """Start a run of ``notebook`` writing to ``out_dir`` as one unit: write under ``.path``,
    then ``.commit()``.

    ``out_dir`` is checked first (:mod:`epidiff.io.run_checks`): a folder that is not empty and
    holds no previous run of ``notebook`` is refused with a ConfigError. See :class:`RunFolder`.
    """
    return RunFolder(out_dir, notebook, base=base, param=param)
