"""One way in for data: :func:`open_root` opens the sequences of a root and their depth.

A root is described by a :class:`RootSpec`: its ``layout`` names the reader
(:mod:`epidiff.data.readers`; built in: ``"kitti"`` and ``"render"`` in :mod:`epidiff.data.kitti`,
``"tartanair"`` in :mod:`epidiff.data.tartanair`), the other fields which sequences, which frames
and which depth. Data preparation (:mod:`epidiff.data.prep`), training (the matcher task's roots,
the matched-pair tasks' data) and evaluation (notebooks 05 and 06) all open their data here.

Depth sources (``RootSpec.depth``), :func:`depth_provider`:

- ``"auto"``: the dataset's depth where it exists (TartanAir ``depth_left/``, rendered
  KITTI-layout ``depth_0/``), none otherwise (real KITTI: the matcher loss then uses its
  depth-free Sampson mask);
- ``"dataset"``: that depth, required;
- ``"sgbm"``: StereoSGBM depth of the stereo pair (:class:`epidiff.data.depth.DepthProvider`, the
  paper's Sec. III), cached under ``depth_cache`` when given;
- ``"dataset_or_sgbm"``: the dataset's depth where it exists, else that SGBM depth;
- ``"none"``: never.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..config import from_dict
from ..errors import ConfigError, DatasetError
from ..paths import resolve
from . import kitti as _kitti  # noqa: F401  (registers the "kitti" and "render" readers)
from . import tartanair as _tartanair  # noqa: F401  (registers the "tartanair" reader)
from .ranges import apply_frame_range, parse_frame_range
from .readers import get_reader
from .types import StereoSequence

__all__ = [
    "RootSpec",
    "root_spec",
    "DepthFn",
    "OpenedRoot",
    "open_root",
    "open_roots",
    "depth_provider",
    "DEPTH_SOURCES",
]

DEPTH_SOURCES = ("auto", "dataset", "sgbm", "dataset_or_sgbm", "none")
#: Depth sources that compute StereoSGBM depth (and use ``depth_cache`` / ``sgbm``).
_SGBM_SOURCES = ("sgbm", "dataset_or_sgbm")

DepthFn = Callable[[int], np.ndarray]
"""``depth(i) -> float32 (H, W)`` metres of left frame ``i`` at the original resolution, NaN unknown."""


@dataclass(frozen=True)
class RootSpec:
    """One data root (build with ``epidiff.config.from_dict``; unknown keys raise).

    Attributes:
        layout: the reader (:mod:`epidiff.data.readers`): ``"kitti"`` (KITTI odometry layout,
            real or rendered), ``"render"`` (a KITTI-layout root written by
            :func:`epidiff.data.render.render_kitti_layout`, its exact ``depth_0/`` required; a
            notebook-01 root holding ``kitti/`` is accepted), ``"tartanair"`` or any registered one.
        root: the folder (relative paths are under the repository root).
        seqs: sequence ids of the root; KITTI / render: ``"00"`` or ``0``, ``None``: those of
            00-08 present.
        env, difficulty, traj: TartanAir: the trajectory below ``root``; all ``None`` when
            ``root`` is itself a trajectory folder (holding ``image_left/``).
        n_frames: keep the first ``n_frames`` frames of every sequence (``None``: all).
        frames: frame range ``"start:stop"`` / ``[start, stop]`` of every sequence, applied after
            ``n_frames`` (:mod:`epidiff.data.ranges`; ``None``: all), e.g. the training frames of
            a sequence whose other frames are test frames.
        depth: one of :data:`DEPTH_SOURCES` (module docstring).
        depth_cache: ``"sgbm"`` / ``"dataset_or_sgbm"``: cache folder root of the SGBM depth
            (``None``: no cache).
        sgbm: ``"sgbm"`` / ``"dataset_or_sgbm"``: :class:`epidiff.geometry.stereo.SGBMConfig` fields.
    """

    layout: str
    root: str
    seqs: tuple[str, ...] | None = None
    env: str | None = None
    difficulty: str | None = None
    traj: str | int | None = None
    n_frames: int | None = None
    frames: Any = None
    depth: str = "auto"
    depth_cache: str | None = None
    sgbm: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        reader = get_reader(self.layout, "RootSpec.layout")
        if not isinstance(self.root, (str, Path)) or str(self.root) == "":
            raise ConfigError(f"RootSpec.root: expected a folder path, got {self.root!r}")
        object.__setattr__(self, "root", str(self.root))
        if self.depth not in DEPTH_SOURCES:
            raise ConfigError(f"RootSpec.depth: expected one of {DEPTH_SOURCES}, got {self.depth!r}")
        if self.seqs is not None:
            if isinstance(self.seqs, (str, int)) or not isinstance(self.seqs, Sequence):
                raise ConfigError(f"RootSpec.seqs: expected a list of sequence ids, got {self.seqs!r}")
            object.__setattr__(self, "seqs", tuple(self.seqs))
        if self.n_frames is not None and (
            isinstance(self.n_frames, bool) or not isinstance(self.n_frames, int) or self.n_frames < 2
        ):
            raise ConfigError(f"RootSpec.n_frames: expected None or an integer >= 2, got {self.n_frames!r}")
        r = parse_frame_range(self.frames, "RootSpec.frames")
        object.__setattr__(self, "frames", None if r is None else [r[0], r[1]])
        if not isinstance(self.sgbm, Mapping):
            raise ConfigError(f"RootSpec.sgbm: expected a mapping of SGBMConfig fields, got {self.sgbm!r}")
        if reader.normalize is not None:
            for key, value in reader.normalize(self).items():
                object.__setattr__(self, key, value)


def root_spec(
    layout: str,
    root: str,
    seqs: str | Sequence[str] = "",
    depth: str = "auto",
    depth_cache: str | None = None,
    n_frames: int | None = None,
    frames: Any = None,
    sgbm: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """A :class:`RootSpec` mapping from notebook-style scalars (checked, JSON-able).

    Args:
        layout: a registered layout (``"kitti"``, ``"render"``, ``"tartanair"``, ...).
        root: the folder.
        seqs: sequence ids separated by ``;`` (or a list); ``""``: the layout's default (KITTI /
            render: 00-08 present). TartanAir: ``""`` when ``root`` is a trajectory folder, else
            ``"env/difficulty/traj"``.
        depth, depth_cache, n_frames, frames, sgbm: as in :class:`RootSpec` (``depth_cache`` and
            ``sgbm`` are kept only for the SGBM sources; ``n_frames`` 0 or -1: all; ``frames``
            ``""``: all).

    Returns:
        A dict of :class:`RootSpec` fields.
    """
    d: dict[str, Any] = {"layout": layout, "root": str(root), "depth": depth}
    if depth_cache and depth in _SGBM_SOURCES:
        d["depth_cache"] = str(depth_cache)
    if sgbm and depth in _SGBM_SOURCES:
        d["sgbm"] = dict(sgbm)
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
        d["seqs"] = items
    spec = from_dict(RootSpec, d)
    if spec.seqs is not None:
        d["seqs"] = list(spec.seqs)  # as the layout spells them ("9" -> "09")
    return d


def depth_provider(seq: StereoSequence, spec: RootSpec | Mapping[str, Any]) -> DepthFn | None:
    """The depth of ``seq``'s left frames as ``spec.depth`` says (module docstring).

    Args:
        seq: a sequence of the root (after any ``subset``: the provider indexes its frames).
        spec: the root's :class:`RootSpec` (or a mapping of its fields): ``depth``,
            ``depth_cache``, ``sgbm``.

    Returns:
        ``depth(i) -> float32 (H, W)`` metres, or ``None`` (``"none"``, or ``"auto"`` without
        dataset depth).

    Raises:
        DatasetError: ``"dataset"`` without depth files, or an SGBM source without right images
            (the message names the sequence folder and what is missing).
    """
    if not isinstance(spec, RootSpec):
        spec = from_dict(RootSpec, spec)
    mode = spec.depth
    if mode == "auto":
        mode = "dataset" if seq.depth_paths is not None else "none"
    if mode == "none":
        return None
    if mode == "dataset":
        if seq.depth_paths is None:
            raise DatasetError(f"{seq.root}: RootSpec.depth='dataset' but sequence {seq.name!r} has no depth files")
        return seq.load_depth
    from ..geometry.stereo import SGBMConfig
    from .depth import DepthProvider, depth_cache_dir

    sgbm = from_dict(SGBMConfig, dict(spec.sgbm))
    cache = None if spec.depth_cache is None else depth_cache_dir(resolve(spec.depth_cache), seq, sgbm)
    return DepthProvider(seq, "sgbm" if mode == "sgbm" else "auto", cache, sgbm)


class OpenedRoot(NamedTuple):
    """What :func:`open_root` returns (unpacks as ``sequences, depth``)."""

    #: the root's sequences, in the reader's order, each with ground-truth poses.
    sequences: list[StereoSequence]
    #: per sequence, its :data:`DepthFn` or ``None``.
    depth: list[DepthFn | None]


def _first_frames(seq: StereoSequence, n_frames: int | None) -> StereoSequence:
    if n_frames is None:
        return seq
    if n_frames > len(seq):
        raise ConfigError(
            f"RootSpec.n_frames: expected at most the {len(seq)} frames of sequence {seq.name!r} ({seq.root}), "
            f"got {n_frames}"
        )
    return seq.subset(0, n_frames)


def open_root(spec: RootSpec | Mapping[str, Any]) -> OpenedRoot:
    """Open the sequences of one root and their depth: the reader of ``spec.layout``, then the
    first ``n_frames`` frames, the ``frames`` range and :func:`depth_provider` of every sequence.

    Args:
        spec: a :class:`RootSpec` or a mapping of its fields.

    Returns:
        :class:`OpenedRoot` ``(sequences, depth)``.

    Raises:
        ConfigError: a bad spec, or frames the sequences do not have. DatasetError: a missing
            folder or file, a sequence without poses, no sequence found, or depth required but
            absent.
    """
    if not isinstance(spec, RootSpec):
        spec = from_dict(RootSpec, spec)
    seqs = get_reader(spec.layout, "RootSpec.layout").open(spec)
    if not seqs:
        raise DatasetError(f"{resolve(spec.root)}: no sequence found for layout {spec.layout!r}")
    seqs = [apply_frame_range(_first_frames(s, spec.n_frames), spec.frames, "RootSpec.frames") for s in seqs]
    for seq in seqs:
        if seq.T_w_c is None:
            raise DatasetError(
                f"{seq.root}: sequence {seq.name!r} has no ground-truth poses; training and evaluation need them"
            )
    return OpenedRoot(seqs, [depth_provider(seq, spec) for seq in seqs])


def open_roots(specs: Sequence[RootSpec | Mapping[str, Any]]) -> OpenedRoot:
    """:func:`open_root` over several roots, concatenated in order (``seq_idx`` order).

    Raises:
        ConfigError: ``specs`` is empty or not a list.
    """
    if isinstance(specs, (str, Mapping)) or not isinstance(specs, Sequence) or len(specs) == 0:
        raise ConfigError(f"roots: expected a non-empty list of root specs, got {specs!r}")
    seqs: list[StereoSequence] = []
    depth: list[DepthFn | None] = []
    for spec in specs:
        s, d = open_root(spec)
        seqs += s
        depth += d
    return OpenedRoot(seqs, depth)
