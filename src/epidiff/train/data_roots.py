"""Training data roots of the Sparse Epi Matcher task: the :class:`RootSpec` of a root and the opening of its sequences and depth sources.

A root is described by a :class:`RootSpec` (``layout`` ``"kitti"`` / ``"render"`` /
``"tartanair"``); :func:`load_root_sequences` opens its sequences and their depth sources,
:func:`load_roots` those of several roots in order.

Depth sources (``RootSpec.depth``):

- ``"auto"``: the dataset's depth where it exists (TartanAir ``depth_left/``, rendered
  KITTI-layout ``depth_0/``), none otherwise (real KITTI: the loss then uses its depth-free
  Sampson mask);
- ``"dataset"``: that depth, required; ``"sgbm"``: cached StereoSGBM depth of the stereo pair
  (:class:`epidiff.data.depth.DepthProvider`, the paper's Sec. III); ``"none"``: never.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import from_dict
from ..data.kitti import load_kitti_sequence, normalize_seq_id
from ..data.ranges import apply_frame_range, parse_frame_range
from ..data.tartanair import load_tartanair_trajectory
from ..data.types import StereoSequence
from ..errors import ConfigError, DatasetError
from ..paths import resolve

__all__ = [
    "RootSpec",
    "root_spec",
    "DepthFn",
    "load_root_sequences",
    "load_roots",
    "present_kitti_seqs",
    "LAYOUTS",
    "DEPTH_SOURCES",
    "KITTI_TRAIN_SEQS",
]

LAYOUTS = ("kitti", "render", "tartanair")
DEPTH_SOURCES = ("auto", "dataset", "sgbm", "none")
#: KITTI sequences used for training when a root names none (the paper: 00-08; 09 is the test).
KITTI_TRAIN_SEQS = tuple(f"{i:02d}" for i in range(9))

DepthFn = Callable[[int], np.ndarray]
"""``depth(i) -> float32 (H, W)`` metres of left frame ``i`` at the original resolution, NaN unknown."""


@dataclass(frozen=True)
class RootSpec:
    """One training data root (build with ``epidiff.config.from_dict``; unknown keys raise).

    Attributes:
        layout: ``"kitti"`` (KITTI odometry layout, real or rendered), ``"render"`` (a
            KITTI-layout root written by :func:`epidiff.data.render.render_kitti_layout`, its
            exact ``depth_0/`` required; a notebook-01 root holding ``kitti/`` is accepted) or
            ``"tartanair"``.
        root: the folder (relative paths are under the repository root).
        seqs: KITTI / render: sequence ids (``"00"`` or ``0``); ``None``: those of 00-08 present.
        env, difficulty, traj: TartanAir: the trajectory below ``root``; all ``None`` when
            ``root`` is itself a trajectory folder (holding ``image_left/``).
        n_frames: keep the first ``n_frames`` frames of every sequence (``None``: all).
        frames: frame range ``"start:stop"`` / ``[start, stop]`` of every sequence, applied after
            ``n_frames`` (:mod:`epidiff.data.ranges`; ``None``: all), e.g. the training frames of
            a sequence whose other frames are test frames.
        depth: ``"auto"``, ``"dataset"``, ``"sgbm"`` or ``"none"`` (module docstring).
        depth_cache: ``"sgbm"``: cache folder root of the SGBM depth (``None``: no cache).
        sgbm: ``"sgbm"``: :class:`epidiff.geometry.stereo.SGBMConfig` fields.
    """

    layout: str
    root: str
    seqs: tuple[str, ...] | None = None
    env: str | None = None
    difficulty: str | None = None
    traj: str | None = None
    n_frames: int | None = None
    frames: Any = None
    depth: str = "auto"
    depth_cache: str | None = None
    sgbm: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ConfigError(f"RootSpec.layout: expected one of {LAYOUTS}, got {self.layout!r}")
        if not isinstance(self.root, (str, Path)) or str(self.root) == "":
            raise ConfigError(f"RootSpec.root: expected a folder path, got {self.root!r}")
        object.__setattr__(self, "root", str(self.root))
        if self.depth not in DEPTH_SOURCES:
            raise ConfigError(f"RootSpec.depth: expected one of {DEPTH_SOURCES}, got {self.depth!r}")
        if self.layout == "render" and self.depth not in ("auto", "dataset"):
            raise ConfigError(
                f"RootSpec.depth: layout 'render' uses its exact depth ('auto' or 'dataset'), "
                f"got {self.depth!r} (use layout 'kitti' for other depth sources)"
            )
        if self.seqs is not None:
            if isinstance(self.seqs, (str, int)):
                raise ConfigError(f"RootSpec.seqs: expected a list of sequence ids, got {self.seqs!r}")
            if self.layout == "tartanair":
                raise ConfigError("RootSpec.seqs: TartanAir roots name one trajectory with env, difficulty, traj")
            object.__setattr__(self, "seqs", tuple(normalize_seq_id(s) for s in self.seqs))
        if self.layout != "tartanair" and any(v is not None for v in (self.env, self.difficulty, self.traj)):
            raise ConfigError(f"RootSpec: env / difficulty / traj apply to layout 'tartanair', not {self.layout!r}")
        if self.n_frames is not None and (
            isinstance(self.n_frames, bool) or not isinstance(self.n_frames, int) or self.n_frames < 2
        ):
            raise ConfigError(f"RootSpec.n_frames: expected None or an integer >= 2, got {self.n_frames!r}")
        r = parse_frame_range(self.frames, "RootSpec.frames")
        object.__setattr__(self, "frames", None if r is None else [r[0], r[1]])
        if not isinstance(self.sgbm, Mapping):
            raise ConfigError(f"RootSpec.sgbm: expected a mapping of SGBMConfig fields, got {self.sgbm!r}")


def root_spec(
    layout: str,
    root: str,
    seqs: str | Sequence[str] = "",
    depth: str = "auto",
    depth_cache: str | None = None,
    n_frames: int | None = None,
    frames: Any = None,
) -> dict[str, Any]:
    """A :class:`RootSpec` mapping from notebook-style scalars (checked, JSON-able).

    Args:
        layout: ``"kitti"``, ``"render"`` or ``"tartanair"``.
        root: the folder.
        seqs: KITTI / render: sequence ids separated by ``;`` (or a list); ``""``: 00-08 present.
            TartanAir: ``""`` when ``root`` is a trajectory folder, else ``"env/difficulty/traj"``.
        depth, depth_cache, n_frames, frames: as in :class:`RootSpec` (``depth_cache`` is kept
            only for ``depth="sgbm"``; ``n_frames`` 0 or -1: all; ``frames`` ``""``: all).

    Returns:
        A dict of :class:`RootSpec` fields.
    """
    d: dict[str, Any] = {"layout": layout, "root": str(root), "depth": depth}
    if depth_cache and depth == "sgbm":
        d["depth_cache"] = str(depth_cache)
    if n_frames not in (None, 0, -1):
        d["n_frames"] = int(n_frames)  # type: ignore[arg-type]
    r = parse_frame_range(frames, "frames")
    if r is not None:
        d["frames"] = [r[0], r[1]]
    items = [str(s).strip() for s in (seqs.split(";") if isinstance(seqs, str) else seqs) if str(s).strip()]
    if layout == "tartanair":
        if len(items) > 1:
            raise ConfigError(f"seqs: a TartanAir root names one trajectory 'env/difficulty/traj', got {seqs!r}")
        if items:
            parts = items[0].split("/")
            if len(parts) != 3:
                raise ConfigError(f"seqs: expected 'env/difficulty/traj' for TartanAir, got {items[0]!r}")
            d.update(env=parts[0], difficulty=parts[1], traj=parts[2])
    elif items:
        d["seqs"] = [normalize_seq_id(s) for s in items]
    from_dict(RootSpec, d)
    return d


def present_kitti_seqs(root: Path) -> tuple[str, ...]:
    """The sequences of :data:`KITTI_TRAIN_SEQS` that a KITTI-layout ``root`` holds
    (``sequences/SS/`` with ``poses/SS.txt``), in order."""
    return tuple(
        s for s in KITTI_TRAIN_SEQS if (root / "sequences" / s).is_dir() and (root / "poses" / f"{s}.txt").is_file()
    )


def _kitti_root(spec: RootSpec) -> Path:
    root = resolve(spec.root)
    if spec.layout == "render" and not (root / "sequences").is_dir() and (root / "kitti" / "sequences").is_dir():
        return root / "kitti"
    return root


def _depth_fn(seq: StereoSequence, spec: RootSpec) -> DepthFn | None:
    mode = spec.depth
    if mode == "auto":
        mode = "dataset" if seq.depth_paths is not None else "none"
    if mode == "none":
        return None
    if mode == "dataset":
        if seq.depth_paths is None:
            raise DatasetError(f"{seq.root}: RootSpec.depth='dataset' but sequence {seq.name!r} has no depth files")
        return seq.load_depth
    from ..data.depth import DepthProvider, depth_cache_dir
    from ..geometry.stereo import SGBMConfig

    sgbm = from_dict(SGBMConfig, dict(spec.sgbm))
    cache = None if spec.depth_cache is None else depth_cache_dir(resolve(spec.depth_cache), seq, sgbm)
    return DepthProvider(seq, "sgbm", cache, sgbm)


def load_root_sequences(spec: RootSpec | Mapping[str, Any]) -> tuple[list[StereoSequence], list[DepthFn | None]]:
    """Open the sequences of one root and their depth sources.

    Args:
        spec: a :class:`RootSpec` or a mapping of its fields.

    Returns:
        ``(sequences, depth)``: the :class:`StereoSequence` list (each with ground-truth poses)
        and, per sequence, a :data:`DepthFn` or ``None``.

    Raises:
        ConfigError: a bad spec. DatasetError: a missing folder or file, a sequence without
            poses, no sequence found, or depth required but absent.
    """
    if not isinstance(spec, RootSpec):
        spec = from_dict(RootSpec, spec)
    seqs: list[StereoSequence] = []
    if spec.layout == "tartanair":
        seqs.append(
            load_tartanair_trajectory(resolve(spec.root), spec.env, spec.difficulty, spec.traj, n_frames=spec.n_frames)
        )
    else:
        root = _kitti_root(spec)
        ids = spec.seqs
        if ids is None:
            ids = present_kitti_seqs(root)
            if not ids:
                raise DatasetError(
                    f"{root}: no KITTI-layout sequence among {list(KITTI_TRAIN_SEQS)} (sequences/SS with poses/SS.txt)"
                )
        want_depth = spec.layout == "render" or spec.depth in ("auto", "dataset")
        for s in ids:
            has_d = (root / "sequences" / s / "depth_0").is_dir()
            if spec.layout == "render" and not has_d:
                raise DatasetError(f"{root / 'sequences' / s}: layout 'render' needs the rendered depth_0/ folder")
            seqs.append(load_kitti_sequence(root, s, n_frames=spec.n_frames, depth=want_depth and has_d))
    seqs = [apply_frame_range(seq, spec.frames, "RootSpec.frames") for seq in seqs]
    for seq in seqs:
        if seq.T_w_c is None:
            raise DatasetError(f"{seq.root}: sequence {seq.name!r} has no ground-truth poses; training needs them")
    return seqs, [_depth_fn(seq, spec) for seq in seqs]


def load_roots(specs: Sequence[RootSpec | Mapping[str, Any]]) -> tuple[list[StereoSequence], list[DepthFn | None]]:
    """:func:`load_root_sequences` over several roots, concatenated in order (``seq_idx`` order).

    Raises:
        ConfigError: ``specs`` is empty or not a list.
    """
    if isinstance(specs, (str, Mapping)) or not isinstance(specs, Sequence) or len(specs) == 0:
        raise ConfigError(f"roots: expected a non-empty list of root specs, got {specs!r}")
    seqs: list[StereoSequence] = []
    depth: list[DepthFn | None] = []
    for spec in specs:
        s, d = load_root_sequences(spec)
        seqs += s
        depth += d
    return seqs, depth
