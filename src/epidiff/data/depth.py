"""Per-frame depth of the left camera: the dataset's own depth, or cached StereoSGBM depth.

the paper's Sec. III: TartanAir and the rendered data carry depth; for KITTI the depth is StereoSGBM on the
rectified pair with hole filling, ``z = f b / d``. SGBM depth is cached as float32 ``.npy``
files (one per frame, written atomically) so notebooks 01-06 compute it once. A frame's entry
is named by the content identity of its input images (size and modification time of the left
and the right file) and the SGBM settings, so new images give new depth; an entry that does not
load is named in a :class:`DepthCacheWarning`, removed and recomputed. A TartanAir
trajectory without ``depth_left/`` but with ``image_right/`` gets the same SGBM depth
(``fx = 320`` px, ``b = 0.25`` m) under ``source="auto"``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import warnings
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..errors import DatasetError
from ..geometry.stereo import SGBMConfig, depth_from_disparity, sgbm_disparity
from ..io.atomic import atomic_save_npy
from .types import StereoSequence


class DepthCacheWarning(UserWarning):
    """A cached depth entry could not be used (it is named, removed and recomputed)."""


#: Depth sources of :class:`DepthProvider`.
DEPTH_SOURCES = ("auto", "dataset", "sgbm")

#: Per layout, where a sequence's dataset depth and its right images live (for error messages).
_FOLDERS = {"tartanair": ("depth_left/", "image_right/"), "kitti": ("depth_0/", "a right image folder")}


def _missing(seq: StereoSequence, what: str) -> str:
    depth_dir, right_dir = _FOLDERS.get(seq.layout, ("depth files", "right images"))
    return {"depth": depth_dir, "right": right_dir}[what]


class DepthProvider:
    """``provider(i) -> float32 (H, W)`` depth in metres of frame ``i`` (NaN where unknown).

    Args:
        seq: the sequence.
        source: ``"auto"`` (dataset depth when present, else SGBM of the stereo pair),
            ``"dataset"`` or ``"sgbm"``; :attr:`source` is the one chosen.
        cache_dir: folder for cached SGBM depth (``None``: no cache). Frame ``i``'s entry is
            ``STEM-KEY.npy``, ``KEY`` hashing the size and ``mtime_ns`` of its left and right image
            files, ``fx``, the baseline and ``sgbm``: changed images are recomputed (and their
            old entry removed); an entry that does not load as float32 ``image_size`` is named in
            a :class:`DepthCacheWarning`, removed and recomputed.
        sgbm: StereoSGBM parameters.

    Raises:
        DatasetError: an unknown source, or the source's files are absent: the message names
            the sequence folder and what is missing (for TartanAir ``depth_left/`` and / or
            ``image_right/``).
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

    def _entry_key(self, i: int) -> str:
        """Content identity of frame ``i``'s SGBM inputs: both image files (size, mtime_ns),
        the focal length, the baseline and the SGBM settings."""
        ident = []
        for path in (self.seq.left_paths[i], self.seq.right_paths[i]):
            try:
                st = os.stat(path)
            except OSError as exc:
                raise DatasetError(f"{path}: cannot read the image for SGBM depth ({exc.strerror})") from exc
            ident.append([str(Path(path).name), st.st_size, st.st_mtime_ns])
        key = json.dumps(
            {
                "images": ident,
                "fx": float(self.seq.K[0, 0]),
                "baseline_m": self.seq.baseline_m,
                "sgbm": dataclasses.asdict(self.sgbm),
            },
            sort_keys=True,
            default=str,
        )
        return hashlib.sha1(key.encode()).hexdigest()[:12]

    def _cache_path(self, i: int) -> Path | None:
        if self.cache_dir is None:
            return None
        return self.cache_dir / f"{Path(self.seq.left_paths[i]).stem}-{self._entry_key(i)}.npy"

    def _load_cached(self, path: Path) -> np.ndarray | None:
        """The cached depth, or None after warning about, and removing, an entry that does not load."""
        try:
            depth = np.load(path, allow_pickle=False)
            if depth.dtype != np.float32 or depth.shape != tuple(self.seq.image_size):
                raise ValueError(f"holds {depth.dtype} {depth.shape}, expected float32 {tuple(self.seq.image_size)}")
            return depth
        except FileNotFoundError:
            return None
        except (OSError, ValueError, EOFError) as exc:
            warnings.warn(
                f"{path}: unreadable SGBM depth cache entry ({exc}); removed, recomputing it",
                DepthCacheWarning,
                stacklevel=3,
            )
            path.unlink(missing_ok=True)
            return None

    def _remove_stale(self, path: Path, stem: str) -> None:
        """Remove the other entries of the same frame (older images or the unkeyed name)."""
        pattern = re.compile(re.escape(stem) + r"(-[0-9a-f]{12})?\.npy")
        for old in path.parent.glob(f"{_glob_escape(stem)}*.npy"):
            if old != path and pattern.fullmatch(old.name):
                old.unlink(missing_ok=True)

    def __call__(self, i: int) -> np.ndarray:
        if self.source == "dataset":
            return self.seq.load_depth(i)
        path = self._cache_path(i)
        if path is not None and path.is_file():
            depth = self._load_cached(path)
            if depth is not None:
                return depth
        disp = sgbm_disparity(self.seq.load_left(i), self.seq.load_right(i), self.sgbm)
        depth = depth_from_disparity(disp, float(self.seq.K[0, 0]), self.seq.baseline_m).astype(np.float32)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_save_npy(path, depth)
            self._remove_stale(path, Path(self.seq.left_paths[i]).stem)
        return depth

    def warm(self, n: int | None = None, progress: bool = True) -> None:
        """Compute and cache the depth of frames ``0..n-1`` (all by default); no-op for dataset depth."""
        if self.source == "dataset" or self.cache_dir is None:
            return
        for i in tqdm(
            range(len(self.seq) if n is None else n), desc=f"{self.seq.name}: SGBM depth", disable=not progress
        ):
            p = self._cache_path(i)
            if p is None or not p.is_file():
                self(i)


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
