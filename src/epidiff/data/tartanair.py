"""TartanAir v1 reader (format-exact; docs/CONVENTIONS.md).

Layout of one trajectory folder ``ENV/Easy|Hard/PXXX/``::

    image_left/NNNNNN_left.png          RGB 640x480, left camera
    image_right/NNNNNN_right.png        optional when depth_left/ exists
    depth_left/NNNNNN_left_depth.npy    float32 (480, 640) depth in metres (z along the axis);
                                        optional when image_right/ exists
    pose_left.txt                       'tx ty tz qx qy qz qw' per frame, NED

Depth (:func:`tartanair_depth`): the dataset's ``depth_left/`` when present, else StereoSGBM of
the rectified pair ``image_left/`` + ``image_right/`` (the KITTI path,
:class:`epidiff.data.depth.DepthProvider`): ``z = fx b / d`` with the rig's ``fx = 320`` px and
baseline ``b = 0.25`` m (right camera at ``+b`` along x), which the sequence exposes as ``K``,
``baseline_m`` and ``right_paths`` like a KITTI sequence. A trajectory with neither folder is
refused when it is loaded.

NED -> camera frame (docs/CONVENTIONS.md): TartanAir's body and world axes are NED (x forward, y right,
z down); the camera frame is x right, y down, z forward, i.e. camera axes are
``(y_ned, z_ned, x_ned)``. With the permutation ``A`` (rows: camera axes in NED
coordinates, ``A = [[0,1,0],[0,0,1],[1,0,0]]``, a proper rotation) the camera-frame pose is
``T_cam = A4 T_ned A4^T`` (world axes permuted the same way), which is exactly reordering
each pose line's columns as ``[1, 2, 0, 4, 5, 3, 6]`` before building ``T_w_c`` from
``(t, quat_xyzw)`` (tartanair_tools, DROID-SLAM).

The dataset has no timestamps: ``times = i / TARTANAIR_FRAME_RATE_HZ`` (nominal 10 Hz).
Intrinsics, baseline and image size are the dataset's fixed values; an image of another size
is an error (the fixed K would be wrong for it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from epidiff.checks import is_int
from epidiff.data.depth import DepthProvider
from epidiff.data.readers import register_reader
from epidiff.data.reading import check_listed_file, first_poses, frame_count, link_problem, pose_rows
from epidiff.data.types import StereoSequence, read_image
from epidiff.errors import ConfigError, DatasetError
from epidiff.geometry.stereo import SGBMConfig
from epidiff.geometry.se3 import quat_xyzw_to_R
from epidiff.paths import resolve

__all__ = [
    "read_tartanair_poses",
    "load_tartanair_trajectory",
    "resolve_tartanair_trajectory",
    "tartanair_depth",
    "open_tartanair_root",
    "NED_TO_CAM_COLUMNS",
    "TARTANAIR_K",
    "TARTANAIR_BASELINE_M",
    "TARTANAIR_IMAGE_SIZE",
    "TARTANAIR_FRAME_RATE_HZ",
]

NED_TO_CAM_COLUMNS = (1, 2, 0, 4, 5, 3, 6)
TARTANAIR_K = np.array([[320.0, 0.0, 320.0], [0.0, 320.0, 240.0], [0.0, 0.0, 1.0]])
TARTANAIR_BASELINE_M = 0.25
TARTANAIR_IMAGE_SIZE = (480, 640)  # (H, W)
TARTANAIR_FRAME_RATE_HZ = 10.0  # nominal; the dataset ships no timestamps
_QUAT_NORM_TOL = 1e-3


def read_tartanair_poses(path: str | Path) -> np.ndarray:
    """Read ``pose_left.txt`` (NED) and return camera-frame poses.

    Args:
        path: file with one line ``tx ty tz qx qy qz qw`` per frame (NED world and body).

    Returns:
        ``T_w_c`` ``(N, 4, 4)`` float64, camera-to-world in the camera convention
        (x right, y down, z forward), world axes permuted the same way; metres.

    Raises:
        DatasetError: missing file, no poses, a line without 7 numbers, non-numeric or
            non-finite values, or a quaternion whose norm is not 1 (to 1e-3).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: pose file not found (expected 'tx ty tz qx qy qz qw' per line, NED)")
    ned = pose_rows(path, 7, "7 (tx ty tz qx qy qz qw)", "'tx ty tz qx qy qz qw' per line")
    cam = ned[:, list(NED_TO_CAM_COLUMNS)]
    q = cam[:, 3:]
    norm = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norm - 1.0) > _QUAT_NORM_TOL):
        bad = int(np.argmax(np.abs(norm - 1.0) > _QUAT_NORM_TOL))
        raise DatasetError(f"{path}: pose {bad} has quaternion norm {norm[bad]:.6g}, expected 1")
    T = np.tile(np.eye(4), (len(cam), 1, 1))
    T[:, :3, :3] = quat_xyzw_to_R(q / norm[:, None])
    T[:, :3, 3] = cam[:, :3]
    return T


def _traj_name(traj: str | int) -> str:
    if is_int(traj):
        if traj < 0:
            raise ConfigError(f"traj: expected a non-negative trajectory number, got {traj}")
        return f"P{int(traj):03d}"
    if isinstance(traj, str):
        s = traj.strip()
        digits = s[1:] if s[:1] in ("P", "p") else s
        if digits.isdigit():
            return f"P{int(digits):03d}"
    raise ConfigError(f"traj: expected 'P000' or an int like 0, got {traj!r}")


def _child_ci(folder: Path, name: str) -> Path:
    """``folder/name`` matched case-insensitively when the exact spelling does not exist."""
    exact = folder / name
    if exact.exists() or not folder.is_dir():
        return exact
    for child in folder.iterdir():
        if child.name.lower() == name.lower():
            return child
    return exact


def resolve_tartanair_trajectory(
    root: str | Path, env: str | None = None, difficulty: str | None = None, traj: str | int | None = None
) -> Path:
    """Folder of one trajectory: ``root`` itself if it holds ``image_left/`` and no
    ``env/difficulty/traj`` is given, else ``root/env/Difficulty/PXXX`` (also accepted:
    ``root/env/env/Difficulty/PXXX`` as the official zips unpack).

    Raises:
        ConfigError: only some of ``env``, ``difficulty``, ``traj`` given, or bad values.
        DatasetError: the trajectory folder does not exist.
    """
    root = Path(root)
    if (root / "image_left").is_dir():
        # docs/CONVENTIONS.md: a root that itself holds image_left/ is one trajectory folder (env, difficulty
        # and traj, which notebooks always pass, do not apply to it).
        return root
    given = [v is not None for v in (env, difficulty, traj)]
    if not any(given):
        raise DatasetError(
            f"{root}: no image_left/ folder; give env, difficulty and traj to select ROOT/ENV/Easy|Hard/PXXX"
        )
    if not all(given):
        raise ConfigError(
            f"env, difficulty, traj: give all three or none, got env={env!r}, difficulty={difficulty!r}, traj={traj!r}"
        )
    if not isinstance(difficulty, str) or difficulty.strip().lower() not in ("easy", "hard"):
        raise ConfigError(f"difficulty: expected 'Easy' or 'Hard' (any case), got {difficulty!r}")
    if not isinstance(env, str) or not env.strip():
        raise ConfigError(f"env: expected an environment name like 'neighborhood', got {env!r}")
    diff_name = difficulty.strip().capitalize()
    tname = _traj_name(traj)
    env_dir = _child_ci(root, env.strip())
    candidates = [env_dir, _child_ci(env_dir, env_dir.name)]
    for base in candidates:
        folder = _child_ci(_child_ci(base, diff_name), tname)
        if folder.is_dir():
            return folder
    raise DatasetError(f"{env_dir / diff_name / tname}: trajectory folder not found")


def load_tartanair_trajectory(
    root: str | Path,
    env: str | None = None,
    difficulty: str | None = None,
    traj: str | int | None = None,
    n_frames: int | None = None,
) -> StereoSequence:
    """Load one TartanAir v1 trajectory (images and depth lazily, poses eagerly).

    Args:
        root: a trajectory folder holding ``image_left/``, or the dataset root.
        env: environment folder name (e.g. ``"neighborhood"``); with ``difficulty``, ``traj``.
        difficulty: ``"Easy"`` or ``"Hard"``, any case.
        traj: ``"P000"`` or ``0``.
        n_frames: keep only the first ``n_frames`` frames (``None``: all).

    Returns:
        StereoSequence with ``layout="tartanair"``, ``K`` fx = fy = 320, cx = 320, cy = 240,
        ``baseline_m = 0.25``, ``T_w_c`` ``(N, 4, 4)`` in the camera frame, ``image_size``
        ``(480, 640)``, ``right_paths``/``depth_paths`` ``None`` where the folder is absent.

    Raises:
        ConfigError: bad ``env``/``difficulty``/``traj``/``n_frames``.
        DatasetError: missing folders or files (neither ``image_right/`` nor ``depth_left/``,
            a right image or depth file missing for a left frame, fewer poses than images),
            a malformed pose file, or a first image that does not decode or is not 640x480.
    """
    folder = resolve_tartanair_trajectory(root, env, difficulty, traj)
    left_dir = folder / "image_left"
    if not left_dir.is_dir():
        problem = link_problem(left_dir)
        if problem is not None:
            raise DatasetError(f"{left_dir}: this image folder {problem}; point it at the images or replace it")
        raise DatasetError(f"{left_dir}: image folder not found (expected NNNNNN_left.png files)")
    left = sorted(p for p in left_dir.iterdir() if p.name.endswith("_left.png") and not p.name.startswith("."))
    for p in left:
        check_listed_file(p, "left image")
    if not left:
        raise DatasetError(f"{left_dir}: no NNNNNN_left.png images found")
    stems = [p.name[: -len("_left.png")] for p in left]

    right_dir, depth_dir = folder / "image_right", folder / "depth_left"
    right = depth = None
    if right_dir.is_dir():
        right = [right_dir / f"{s}_right.png" for s in stems]
    if depth_dir.is_dir():
        depth = [depth_dir / f"{s}_left_depth.npy" for s in stems]
    if right is None and depth is None:
        raise DatasetError(
            f"{folder}: neither image_right/ nor depth_left/ found; need one of them for metric "
            "scale (depth_left/: the dataset's depth, image_right/: StereoSGBM depth)"
        )
    for paths, what in ((right, "right image"), (depth, "depth map")):
        for p in paths or ():
            check_listed_file(p, what)
            if not p.is_file():
                raise DatasetError(f"{p}: {what} not found (expected one per left image)")

    pose_path = folder / "pose_left.txt"
    T_w_c = first_poses(read_tartanair_poses(pose_path), len(left), pose_path, left_dir)

    read_image(left[0], color=False, expected_size=TARTANAIR_IMAGE_SIZE)
    if right is not None:
        read_image(right[0], color=False, expected_size=TARTANAIR_IMAGE_SIZE)

    n = frame_count(n_frames, len(left), left_dir)
    root = Path(root)
    rel = folder.relative_to(root).parts if folder != root else (folder.name,)
    name = "tartanair/" + "/".join(rel)
    return StereoSequence(
        name=name,
        root=folder,
        left_paths=left[:n],
        right_paths=None if right is None else right[:n],
        depth_paths=None if depth is None else depth[:n],
        K=TARTANAIR_K.copy(),
        baseline_m=TARTANAIR_BASELINE_M,
        T_w_c=T_w_c[:n],
        times=np.arange(n, dtype=np.float64) / TARTANAIR_FRAME_RATE_HZ,
        image_size=TARTANAIR_IMAGE_SIZE,
        layout="tartanair",
    )


def tartanair_depth(
    seq: StereoSequence, source: str = "auto", cache_dir: str | Path | None = None, sgbm: SGBMConfig | None = None
) -> DepthProvider:
    """Left-frame depth of a TartanAir trajectory, ``provider(i) -> float32 (480, 640)`` metres.

    Args:
        seq: a sequence from :func:`load_tartanair_trajectory`.
        source: ``"auto"``: ``depth_left/`` when the trajectory has it, else StereoSGBM of
            ``image_left/`` + ``image_right/`` (``z = fx b / d``, ``fx = 320`` px, ``b = 0.25`` m;
            NaN where the disparity is unknown); ``"dataset"``: ``depth_left/`` only;
            ``"sgbm"``: StereoSGBM even when ``depth_left/`` exists.
        cache_dir: folder caching the SGBM depth (``None``: computed on each call), e.g.
            :func:`epidiff.data.depth.depth_cache_dir`.
        sgbm: StereoSGBM parameters (``None``: :class:`SGBMConfig` defaults).

    Returns:
        A :class:`epidiff.data.depth.DepthProvider`; its ``source`` is the one chosen.

    Raises:
        ConfigError: ``seq`` is not a TartanAir sequence.
        DatasetError: the source's folder is absent (the message names the trajectory folder and
            ``depth_left/`` / ``image_right/``).
    """
    if not isinstance(seq, StereoSequence) or seq.layout != "tartanair":
        raise ConfigError(
            f"tartanair_depth: expected a TartanAir StereoSequence, got {getattr(seq, 'layout', type(seq).__name__)!r}"
        )
    return DepthProvider(seq, source, cache_dir, sgbm)


def _normalize_tartanair(spec) -> dict:
    """TartanAir specs name one trajectory with ``env``, ``difficulty``, ``traj``, not ``seqs``."""
    if spec.seqs is not None:
        raise ConfigError("RootSpec.seqs: TartanAir roots name one trajectory with env, difficulty, traj")
    return {}


@register_reader("tartanair", normalize=_normalize_tartanair, missing=("depth_left/", "image_right/"))
def open_tartanair_root(spec) -> list[StereoSequence]:
    """Reader of layout ``"tartanair"``: the one trajectory of ``spec.root``
    (:func:`load_tartanair_trajectory` with ``spec.env``, ``difficulty``, ``traj``)."""
    return [load_tartanair_trajectory(resolve(spec.root), spec.env, spec.difficulty, spec.traj)]
