"""Per-frame depth of the left camera: the dataset's own depth, or cached StereoSGBM depth.

the paper's Sec. III: TartanAir and the rendered data carry depth; for KITTI the depth is StereoSGBM on the
rectified pair with hole filling, ``z = f b / d``. SGBM depth is cached as float32 ``.npy``
files (one per frame, written atomically) so notebooks 01-06 compute it once. A frame's entry
is named by a SHA-256 of the bytes of its left and right images, the focal length, the
baseline and the SGBM settings, so new image content gives new depth whatever the files' sizes
and times say; the name also carries a checksum of the stored array. An entry that does not
load, is not float32 ``(H, W)``, holds infinite or non-positive depth, or whose array does not
match its checksum (modified or replaced) is named in a :class:`DepthCacheWarning`, removed
and recomputed. A TartanAir trajectory without ``depth_left/`` but with ``image_right/`` gets
the same SGBM depth (``fx = 320`` px, ``b = 0.25`` m) under ``source="auto"``. Dataset depth
that looks like millimetres (:func:`check_metric_depth`) is refused.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..errors import DatasetError
from ..geometry.stereo import SGBMConfig, depth_from_disparity, sgbm_disparity
from ..io.atomic_files import atomic_save_npy
from .readers import READERS
from .reading import file_sha256
from .types import StereoSequence


class DepthCacheWarning(UserWarning):
    """A cached depth entry could not be used (it is named, removed and recomputed)."""


#: Depth sources of :class:`DepthProvider`.
DEPTH_SOURCES = ("auto", "dataset", "sgbm")

#: Dataset depth with a larger median (of its finite, positive values) is taken for millimetres.
MAX_MEDIAN_DEPTH_M = 1000.0

#: Version of the SGBM cache entries' key; a new version never reads an older entry.
_CACHE_VERSION = 2

#: Hex digits of the key and of the array checksum in an entry's name ``STEM-KEY-SUM.npy``.
_KEY_HEX, _SUM_HEX = 16, 12


def _missing(seq: StereoSequence, what: str) -> str:
    """Where ``seq``'s layout keeps its dataset depth / right images (its reader's ``missing``)."""
    reader = READERS.get(seq.layout)
    depth_dir, right_dir = reader.missing if reader is not None else ("depth files", "right images")
    return {"depth": depth_dir, "right": right_dir}[what]


class DepthProvider:
    """``provider(i) -> float32 (H, W)`` depth in metres of frame ``i`` (NaN where unknown).

    Args:
        seq: the sequence.
        source: ``"auto"`` (dataset depth when present, else SGBM of the stereo pair),
            ``"dataset"`` or ``"sgbm"``; :attr:`source` is the one chosen.
        cache_dir: folder for cached SGBM depth (``None``: no cache). Frame ``i``'s entry is
            ``STEM-KEY-SUM.npy``: ``KEY`` hashes the SHA-256 of the bytes of its left and right
            image files, ``fx``, the baseline and ``sgbm``, so changed images are recomputed (and
            their old entry removed); ``SUM`` is a SHA-256 of the stored array. An entry that
            does not load as float32 ``image_size``, holds infinite or non-positive values, or
            does not match ``SUM`` is named in a :class:`DepthCacheWarning`, removed and
            recomputed.
        sgbm: StereoSGBM parameters.

    Raises:
        DatasetError: an unknown source, or the source's files are absent: the message names
            the sequence folder and what is missing (for TartanAir ``depth_left/`` and / or
            ``image_right/``). On a call: dataset depth that looks like millimetres, or a disk
            too full (or a folder not writable) for the cache entry (names the folder).
    """

    def __init__(
        self,
        seq: StereoSequence,
        source: str = "auto",
        cache_dir: str | Path | None = None,
        sgbm: SGBMConfig | None = None,
    ) -> None:
        if source not in DEPTH_SOURCES:
            raise DatasetError(f"depth source: expected one of {DEPTH_SOURCES}, got {source!r}")
        has_depth, has_right = seq.depth_paths is not None, seq.right_paths is not None
        if source == "auto":
            if not (has_depth or has_right):
                raise DatasetError(
                    f"{seq.root}: no depth for sequence {seq.name!r}: neither dataset depth "
                    f"({_missing(seq, 'depth')}) nor right images for StereoSGBM ({_missing(seq, 'right')})"
                )
            source = "dataset" if has_depth else "sgbm"
        if source == "dataset" and not has_depth:
            raise DatasetError(
                f"{seq.root}: depth source 'dataset' requested but sequence {seq.name!r} has no "
                f"depth files ({_missing(seq, 'depth')} not found)"
            )
        if source == "sgbm" and not has_right:
            raise DatasetError(
                f"{seq.root}: SGBM depth needs right images, and sequence {seq.name!r} has none "
                f"({_missing(seq, 'right')} not found)"
            )
        self.seq = seq
        self.source = source
        self.sgbm = sgbm or SGBMConfig()
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self._listing: dict[str, Path] | None = None

    def _entry_key(self, i: int) -> str:
        """Content identity of frame ``i``'s SGBM inputs: the SHA-256 of both image files' bytes,
        the focal length, the baseline and the SGBM settings (hex, :data:`_KEY_HEX` digits)."""
        key = json.dumps(
            {
                "version": _CACHE_VERSION,
                "images": [
                    file_sha256(path, "image for SGBM depth")
                    for path in (self.seq.left_paths[i], self.seq.right_paths[i])  # type: ignore[index]
                ],
                "fx": float(self.seq.K[0, 0]),
                "baseline_m": self.seq.baseline_m,
                "sgbm": dataclasses.asdict(self.sgbm),
            },
            sort_keys=True,
            default=str,
        )
        return hashlib.sha256(key.encode()).hexdigest()[:_KEY_HEX]

    def _entries(self) -> dict[str, Path]:
        """``{"STEM-KEY": path}`` of the cache folder, listed once and kept up to date by this provider."""
        if self._listing is None:
            self._listing = {}
            if self.cache_dir is not None and self.cache_dir.is_dir():
                for path in self.cache_dir.glob("*.npy"):
                    m = _ENTRY.fullmatch(path.name)
                    if m:
                        self._listing[m.group(1)] = path
        return self._listing

    def _load_cached(self, path: Path) -> np.ndarray | None:
        """The cached depth, or None after warning about, and removing, an entry that is not
        float32 ``image_size``, holds infinite or non-positive depth, or does not match the
        checksum in its name."""
        try:
            depth = np.load(path, allow_pickle=False)
            if depth.dtype != np.float32 or depth.shape != tuple(self.seq.image_size):
                raise ValueError(f"holds {depth.dtype} {depth.shape}, expected float32 {tuple(self.seq.image_size)}")
            known = depth[~np.isnan(depth)]
            if not np.all(np.isfinite(known) & (known > 0)):
                raise ValueError("holds infinite or non-positive depth, expected positive metres or NaN")
            m = _ENTRY.fullmatch(path.name)
            if m is None or _array_sum(depth) != m.group(2):
                raise ValueError("its array does not match the checksum in its name (modified or replaced)")
            return depth
        except FileNotFoundError:
            return None
        except (OSError, ValueError, EOFError) as exc:
            warnings.warn(
                f"{path}: unusable SGBM depth cache entry ({exc}); removed, recomputing it",
                DepthCacheWarning,
                stacklevel=3,
            )
            path.unlink(missing_ok=True)
            return None

    def _remove_stale(self, path: Path, stem: str) -> None:
        """Remove the other entries of the same frame (older images, older formats, the unkeyed name)."""
        pattern = re.compile(re.escape(stem) + r"(-[0-9a-f]{12,})*\.npy")
        for old in path.parent.glob(f"{_glob_escape(stem)}*.npy"):
            if old != path and pattern.fullmatch(old.name):
                old.unlink(missing_ok=True)

    def _store(self, folder: Path, prefix: str, stem: str, depth: np.ndarray) -> None:
        """Write ``depth`` as the entry ``folder/prefix-SUM.npy`` (atomic); a full disk or an
        unwritable folder is a DatasetError naming the folder and the space needed."""
        path = folder / f"{prefix}-{_array_sum(depth)}.npy"
        try:
            folder.mkdir(parents=True, exist_ok=True)
            atomic_save_npy(path, depth)
        except OSError as exc:
            raise self._write_error(folder, path, depth, exc) from exc
        self._remove_stale(path, stem)
        self._entries()[prefix] = path

    def _write_error(self, folder: Path, path: Path, depth: np.ndarray, exc: OSError) -> DatasetError:
        """The one-line error of a failed cache write (a full disk: the space needed and free)."""
        entry = depth.nbytes + 128  # the .npy header
        if exc.errno in (errno.ENOSPC, errno.EDQUOT) or " requested and " in str(exc):  # numpy's short write
            try:
                free = f"{shutil.disk_usage(_existing(folder)).free / 1e6:.3g} MB free"
            except OSError:
                free = "free space unknown"
            return DatasetError(
                f"{folder}: disk full while writing the SGBM depth cache entry {path.name} "
                f"({entry / 1e6:.3g} MB; the {len(self.seq)} frames of {self.seq.name!r} need about "
                f"{len(self.seq) * entry / 1e6:.3g} MB, {free}): free space there or set depth_cache "
                "to a folder on a disk with room"
            )
        return DatasetError(
            f"{folder}: cannot write the SGBM depth cache entry {path.name} ({exc.strerror or exc}): "
            "make depth_cache a writable folder"
        )

    def _prefix(self, i: int) -> tuple[str, str]:
        """``(STEM, STEM-KEY)`` of frame ``i``'s entry."""
        stem = Path(self.seq.left_paths[i]).stem
        return stem, f"{stem}-{self._entry_key(i)}"

    def __call__(self, i: int) -> np.ndarray:
        if self.source == "dataset":
            depth = self.seq.load_depth(i)
            check_metric_depth(depth, self.seq.depth_paths[i])  # type: ignore[index]
            return depth
        if self.cache_dir is None:
            return self._sgbm(i)
        stem, prefix = self._prefix(i)
        path = self._entries().get(prefix)
        if path is not None:
            depth = self._load_cached(path)
            if depth is not None:
                return depth
            self._entries().pop(prefix, None)
        depth = self._sgbm(i)
        self._store(self.cache_dir, prefix, stem, depth)
        return depth

    def _sgbm(self, i: int) -> np.ndarray:
        """SGBM depth of frame ``i`` (float32 metres, NaN where unknown), not cached."""
        disp = sgbm_disparity(self.seq.load_left(i), self.seq.load_right(i), self.sgbm)
        return depth_from_disparity(disp, float(self.seq.K[0, 0]), self.seq.baseline_m).astype(np.float32)

    def warm(self, n: int | None = None, progress: bool = True) -> None:
        """Compute and cache the depth of frames ``0..n-1`` (all by default); no-op for dataset depth.

        A frame whose entry exists is not read here (it is checked when it is used)."""
        if self.source == "dataset" or self.cache_dir is None:
            return
        for i in tqdm(
            range(len(self.seq) if n is None else n), desc=f"{self.seq.name}: SGBM depth", disable=not progress
        ):
            path = self._entries().get(self._prefix(i)[1])
            if path is None or not path.is_file():
                self(i)


def check_metric_depth(depth: np.ndarray, path: str | Path) -> None:
    """Refuse dataset depth in millimetres: the median of its finite, positive values above
    :data:`MAX_MEDIAN_DEPTH_M` and its nearest tenth beyond a tenth of that (a frame in metres
    that is mostly sky still has its near tenth, ground or walls, well inside 100 m).

    Raises:
        DatasetError: naming ``path``, the median and the unit expected.
    """
    known = depth[np.isfinite(depth) & (depth > 0)]
    if not known.size:
        return
    p10, median = (float(v) for v in np.percentile(known, [10, 50]))
    if median > MAX_MEDIAN_DEPTH_M and p10 > MAX_MEDIAN_DEPTH_M / 10:
        raise DatasetError(
            f"{path}: depth looks like millimetres; expected metres (median {median:.6g}, above "
            f"{MAX_MEDIAN_DEPTH_M:g}): divide the depth maps by 1000"
        )


#: An entry's name: ``STEM-KEY-SUM.npy`` (group 1: ``STEM-KEY``, group 2: ``SUM``).
_ENTRY = re.compile(rf"(.+-[0-9a-f]{{{_KEY_HEX}}})-([0-9a-f]{{{_SUM_HEX}}})\.npy")


def _array_sum(depth: np.ndarray) -> str:
    """Checksum of a stored depth array: SHA-256 of its shape, dtype and bytes (hex, :data:`_SUM_HEX` digits)."""
    h = hashlib.sha256(f"{depth.dtype.str}{depth.shape}".encode())
    h.update(np.ascontiguousarray(depth).tobytes())
    return h.hexdigest()[:_SUM_HEX]


def _existing(folder: Path) -> Path:
    """``folder`` or its nearest existing parent (for the free space of a folder not yet created)."""
    while not folder.exists() and folder.parent != folder:
        folder = folder.parent
    return folder


def _glob_escape(text: str) -> str:
    """``text`` with the glob metacharacters ``* ? [`` matched literally."""
    return re.sub(r"([*?[])", r"[\1]", text)


def depth_cache_dir(cache_root: str | Path, seq: StereoSequence, sgbm: SGBMConfig | None = None) -> Path:
    """A cache folder for this sequence and SGBM settings.

    The folder name hashes the sequence's absolute root and the SGBM configuration, so the
    rendered and the real sequence "09", or two SGBM settings, never share a folder; inside it
    each frame's entry is keyed by the content identity of its images (see :class:`DepthProvider`).
    """
    cfg = dataclasses.asdict(sgbm or SGBMConfig())
    key = json.dumps({"root": str(Path(seq.root).resolve()), "sgbm": cfg}, sort_keys=True, default=str)
    return Path(cache_root) / f"{seq.name}-{hashlib.sha1(key.encode()).hexdigest()[:10]}"
