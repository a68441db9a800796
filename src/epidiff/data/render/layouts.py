"""Rendered sequences written in the exact KITTI odometry and TartanAir v1 layouts
(docs/CONVENTIONS.md), so that the readers load them; a finished sequence is not rendered again.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from epidiff.config import to_dict
from epidiff.data.kitti import normalize_seq_id
from epidiff.errors import ConfigError
from epidiff.geometry.se3 import R_to_quat_xyzw, invert_T

from .config import RenderConfig
from .files import fmt, write_npy, write_png, write_text
from .frames import SequencePlan, StereoFrame, plan_sequence, render_stereo_frames

__all__ = [
    "render_kitti_layout",
    "render_tartanair_layout",
    "camera_to_ned_lines",
    "CAM_TO_NED_COLUMNS",
    "DEFAULT_KITTI_SEQS",
    "RENDERER_VERSION",
]

DEFAULT_KITTI_SEQS = tuple(f"{i:02d}" for i in range(11))
# inverse of the reader's NED -> camera reorder [1, 2, 0, 4, 5, 3, 6] (docs/CONVENTIONS.md)
CAM_TO_NED_COLUMNS = (2, 0, 1, 5, 3, 4, 6)
RENDERER_VERSION = 1


def _frames(plan: SequencePlan, cfg: RenderConfig, desc: str, progress: bool) -> Iterator[StereoFrame]:
    """The frames of ``plan`` in order, behind a tqdm bar named ``desc``."""
    return tqdm(render_stereo_frames(plan, cfg), total=cfg.n_frames, desc=desc, disable=not progress, leave=False)


def camera_to_ned_lines(T_w_c: np.ndarray) -> np.ndarray:
    """Camera-frame poses ``(N, 4, 4)`` -> TartanAir pose rows ``(N, 7)`` ``tx ty tz qx qy qz qw``
    in NED: ``T_ned = A^T T_cam A`` with camera axes ``(y_ned, z_ned, x_ned)``, i.e. the
    columns of ``(t, quat_xyzw)`` reordered by :data:`CAM_TO_NED_COLUMNS`, the exact inverse
    of docs/CONVENTIONS.md's ``[1, 2, 0, 4, 5, 3, 6]``."""
    T = np.asarray(T_w_c, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ConfigError(f"T_w_c: expected shape (N, 4, 4), got {T.shape}")
    cam = np.concatenate([T[:, :3, 3], R_to_quat_xyzw(T[:, :3, :3])], axis=1)
    return cam[:, list(CAM_TO_NED_COLUMNS)]


def _meta(cfg: RenderConfig, layout: str, key: str) -> dict[str, Any]:
    return json.loads(
        json.dumps(
            {
                "renderer": "epidiff.data.render",
                "version": RENDERER_VERSION,
                "layout": layout,
                "key": key,
                "config": to_dict(cfg),
            }
        )
    )


def _is_complete(folder: Path, meta: dict[str, Any], files: Sequence[Path]) -> bool:
    path = folder / "render_config.json"
    try:
        same = json.loads(path.read_text()) == meta
    except (OSError, ValueError):
        return False
    return same and all(p.is_file() for p in files)


def _clear(dirs: Sequence[Path], files: Sequence[Path]) -> None:
    """Remove outputs of an earlier render (only the renderer's own file names)."""
    for d in dirs:
        if d.is_dir():
            for p in d.iterdir():
                stem = p.name.split("_")[0].split(".")[0]
                if p.is_file() and len(stem) == 6 and stem.isdigit() and p.suffix in (".png", ".npy"):
                    p.unlink()
    for p in files:
        p.unlink(missing_ok=True)


def render_kitti_layout(
    out_root: str | Path,
    seqs: Sequence[str | int] = DEFAULT_KITTI_SEQS,
    cfg: RenderConfig | None = None,
    progress: bool = True,
) -> list[Path]:
    """Render KITTI-odometry-layout sequences (car-like motion, grey stereo pair).

    Writes ``out_root/sequences/SS/image_0|image_1/NNNNNN.png`` (grey), optionally
    ``image_2|image_3`` (colour) and ``depth_0/NNNNNN.npy``, ``calib.txt`` (``P0..P3``, ``Tr``,
    ``%.12e``), ``times.txt``, ``render_config.json``, and ``out_root/poses/SS.txt`` (row-major
    3x4 ``T_w_c`` of the left camera relative to frame 0; the first line is the identity).
    Every file is written atomically; a sequence whose ``render_config.json`` matches ``cfg``
    and whose files all exist is skipped, any other is re-rendered.

    Args:
        out_root: dataset root (created if needed).
        seqs: sequence ids (``"00"`` or ``0``); each gets its own seed from ``cfg.seed``.
        cfg: render parameters (defaults: :class:`RenderConfig`).
        progress: show a tqdm progress bar per sequence.

    Returns:
        The sequence folders ``out_root/sequences/SS``, in the order of ``seqs``.
    """
    cfg = RenderConfig() if cfg is None else cfg
    root = Path(out_root)
    out = []
    for seq in seqs:
        sid = normalize_seq_id(seq)
        seq_dir = root / "sequences" / sid
        pose_path = root / "poses" / f"{sid}.txt"
        cams = ["image_0", "image_1"] + (["image_2", "image_3"] if cfg.write_color else [])
        dirs = [seq_dir / c for c in cams] + ([seq_dir / "depth_0"] if cfg.write_depth else [])
        names = [f"{k:06d}" for k in range(cfg.n_frames)]
        files = [d / f"{nm}{'.npy' if d.name == 'depth_0' else '.png'}" for d in dirs for nm in names]
        fixed = [seq_dir / "calib.txt", seq_dir / "times.txt", pose_path]
        meta = _meta(cfg, "kitti", sid)
        out.append(seq_dir)
        if _is_complete(seq_dir, meta, files + fixed):
            continue
        _clear(
            [seq_dir / c for c in ("image_0", "image_1", "image_2", "image_3", "depth_0")],
            fixed + [seq_dir / "render_config.json"],
        )
        for d in dirs + [pose_path.parent]:
            d.mkdir(parents=True, exist_ok=True)
        plan = plan_sequence(cfg, "kitti", sid, color=cfg.write_color)
        for fr in _frames(plan, cfg, f"render kitti {sid}", progress):
            nm = names[fr.index]
            write_png(seq_dir / "image_0" / f"{nm}.png", fr.left if fr.left_grey is None else fr.left_grey)
            write_png(seq_dir / "image_1" / f"{nm}.png", fr.right if fr.right_grey is None else fr.right_grey)
            if cfg.write_color:
                write_png(seq_dir / "image_2" / f"{nm}.png", fr.left)
                write_png(seq_dir / "image_3" / f"{nm}.png", fr.right)
            if cfg.write_depth:
                write_npy(seq_dir / "depth_0" / f"{nm}.npy", fr.depth_left)
        K, b = plan.K, plan.baseline_m
        P0 = np.hstack([K, np.zeros((3, 1))])
        P1 = K @ np.hstack([np.eye(3), [[-b], [0.0], [0.0]]])
        Tr = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]])
        mats = (("P0", P0), ("P1", P1), ("P2", P0), ("P3", P1), ("Tr", Tr))
        calib = "".join(f"{k}: {fmt(P, '%.12e')}\n" for k, P in mats)
        write_text(seq_dir / "calib.txt", calib)
        times = np.arange(cfg.n_frames) / cfg.fps
        write_text(seq_dir / "times.txt", "".join(f"{t:.6e}\n" for t in times))
        T_rel = invert_T(plan.T_w_c[0]) @ plan.T_w_c
        T_rel[0] = np.eye(4)
        write_text(pose_path, "".join(fmt(T[:3], "%.12e") + "\n" for T in T_rel))
        write_text(seq_dir / "render_config.json", json.dumps(meta, indent=2) + "\n")
    return out


def render_tartanair_layout(
    out_root: str | Path,
    cfg: RenderConfig | None = None,
    env: str = "neighborhood",
    difficulty: str = "Easy",
    traj: str = "P000",
    progress: bool = True,
) -> Path:
    """Render one TartanAir-v1-layout trajectory (6-DoF drone-like motion, RGB stereo).

    Writes ``out_root/env/difficulty/traj/image_left/NNNNNN_left.png``,
    ``image_right/NNNNNN_right.png`` (RGB PNG), ``depth_left/NNNNNN_left_depth.npy`` (float32
    metres), ``pose_left.txt`` and ``pose_right.txt`` (``tx ty tz qx qy qz qw`` in NED, see
    :func:`camera_to_ned_lines`, ``%.18e`` like the dataset) and ``render_config.json``;
    atomic per file, skipped when already rendered with the same ``cfg``. The written poses
    are the renderer's world-frame poses (the first is not the identity, as in TartanAir).

    Returns:
        The trajectory folder.
    """
    cfg = RenderConfig() if cfg is None else cfg
    for name, value in (("env", env), ("difficulty", difficulty), ("traj", traj)):
        if not isinstance(value, str) or not value or "/" in value or value in (".", ".."):
            raise ConfigError(f"{name}: expected a folder name, got {value!r}")
    folder = Path(out_root) / env / difficulty / traj
    key = f"{env}/{difficulty}/{traj}"
    names = [f"{k:06d}" for k in range(cfg.n_frames)]
    files = (
        [folder / "image_left" / f"{n}_left.png" for n in names]
        + [folder / "image_right" / f"{n}_right.png" for n in names]
        + [folder / "depth_left" / f"{n}_left_depth.npy" for n in names]
    )
    fixed = [folder / "pose_left.txt", folder / "pose_right.txt"]
    meta = _meta(cfg, "tartanair", key)
    if _is_complete(folder, meta, files + fixed):
        return folder
    dirs = [folder / d for d in ("image_left", "image_right", "depth_left")]
    _clear(dirs, fixed + [folder / "render_config.json"])
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
    plan = plan_sequence(cfg, "tartanair", key, color=True)
    for fr in _frames(plan, cfg, f"render tartanair {key}", progress):
        n = names[fr.index]
        write_png(folder / "image_left" / f"{n}_left.png", fr.left)
        write_png(folder / "image_right" / f"{n}_right.png", fr.right)
        write_npy(folder / "depth_left" / f"{n}_left_depth.npy", fr.depth_left)
    T_c0_c1 = np.eye(4)
    T_c0_c1[0, 3] = plan.baseline_m
    for path, T in ((fixed[0], plan.T_w_c), (fixed[1], plan.T_w_c @ T_c0_c1)):
        write_text(path, "".join(fmt(r, "%.18e") + "\n" for r in camera_to_ned_lines(T)))
    write_text(folder / "render_config.json", json.dumps(meta, indent=2) + "\n")
    return folder
