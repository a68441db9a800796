"""KITTI odometry reader (format-exact; docs/CONVENTIONS.md).

Layout::

    ROOT/sequences/SS/image_0/NNNNNN.png   grey left      image_2/  colour left
    ROOT/sequences/SS/image_1/NNNNNN.png   grey right     image_3/  colour right
    ROOT/sequences/SS/calib.txt            'P0: 12 numbers' .. 'P3:', 'Tr:' (P2, P3, Tr optional)
    ROOT/sequences/SS/times.txt            optional, one time in seconds per frame
    ROOT/sequences/SS/depth_0/NNNNNN.npy   optional, float32 z-depth of camera 0 (metres);
                                           not in the real dataset, written by the renderer
    ROOT/poses/SS.txt                      12 numbers per line: row-major 3x4 T_w_c of camera 0

Choices, documented here and in docs/CONVENTIONS.md:

- Rectified projection matrices are ``P_k = K [I | t_k]`` (all cameras share the rectified
  orientation of camera 0), so ``t_k = K^-1 P_k[:, 3]`` and camera k's centre is ``-t_k`` in
  camera-0 coordinates. The baseline is ``b = t_left[0] - t_right[0]``; for the grey pair
  (``P0`` has zero translation, ``P1[1:, 3] = 0``) this is exactly the
  ``b = -P1[0, 3] / P1[0, 0]``. For the colour pair both ``P2`` and ``P3`` have translations
  (and a small z part), hence the full ``K^-1`` form relative to the left camera.
- The ground-truth poses are those of camera 0. For ``color=True`` they are moved to camera 2
  by conjugation, ``T_w2_c2(k) = inv(T_c0_c2) @ T_w_c0(k) @ T_c0_c2`` with
  ``T_c0_c2 = [I | -t_2]``: relative poses are camera 2's own and the first pose stays the
  identity. For the grey pair ``t_0 = 0`` and the poses are the file's, unchanged.
- A poses file with more lines than images (e.g. an image excerpt of a full sequence) is
  accepted and its first N poses used; fewer lines than images is an error.
- Test sequences 11-21 have no public ground truth: their ``T_w_c`` is ``None``. For 00-10 a
  missing poses file is an error.
- Without ``times.txt`` the times are ``0.1 * i`` s (KITTI's nominal 10 Hz).
- Depth maps (``depth_0/``) are read only when asked for (``depth=True``): KITTI's depth is
  StereoSGBM by default (the paper's Sec. III), the rendered depth is an opt-in exact alternative.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from epidiff.checks import is_int
from epidiff.data.reading import (
    check_listed_file,
    first_poses,
    frame_count,
    link_problem,
    numeric_rows,
    parse_numbers,
    pose_rows,
)
from epidiff.data.readers import register_reader
from epidiff.data.types import StereoSequence, read_image
from epidiff.errors import ConfigError, DatasetError
from epidiff.paths import resolve

__all__ = [
    "read_kitti_calib",
    "read_kitti_poses",
    "read_kitti_times",
    "normalize_seq_id",
    "load_kitti_sequence",
    "present_kitti_seqs",
    "open_kitti_root",
    "open_render_root",
    "KITTI_TRAIN_SEQS",
    "KITTI_FRAME_RATE_HZ",
    "FIRST_TEST_SEQUENCE",
]

KITTI_FRAME_RATE_HZ = 10.0  # nominal rate used when times.txt is absent
FIRST_TEST_SEQUENCE = 11  # sequences >= 11 have no public ground-truth poses
#: KITTI sequences used for training when a root names none (the paper: 00-08; 09 is the test).
KITTI_TRAIN_SEQS = tuple(f"{i:02d}" for i in range(9))
_MATRIX_KEYS = ("P0", "P1", "P2", "P3", "Tr")
_ORTHO_TOL = 1e-3  # KITTI poses are printed with 7 significant digits


def read_kitti_calib(path: str | Path) -> dict[str, np.ndarray]:
    """Read a KITTI odometry ``calib.txt``.

    Args:
        path: the file; lines ``KEY: v1 v2 ...``.

    Returns:
        ``{key: array}``; ``P0..P3`` and ``Tr`` as ``(3, 4)`` float64 (projection matrices in
        pixels; ``Tr`` velodyne->camera 0, metres), any other key as a flat float64 array.

    Raises:
        DatasetError: missing file, a line without ``KEY:``, a non-numeric value, a
            repeated key, or a matrix key without exactly 12 numbers (message names the
            file, the line and what was expected).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: calibration file not found (expected KITTI calib.txt with P0..P3 lines)")
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep or not key or " " in key:
            raise DatasetError(f"{path}: line {lineno} {line[:30]!r} is not 'KEY: numbers'")
        if key in out:
            raise DatasetError(f"{path}: line {lineno} repeats key {key!r}")
        values = parse_numbers(path, lineno, f"'{key}:' ", rest.split())
        if key in _MATRIX_KEYS:
            if values.size != 12:
                raise DatasetError(f"{path}: line {lineno} '{key}:' has {values.size} numbers, expected 12")
            values = values.reshape(3, 4)
        if not np.all(np.isfinite(values)):
            raise DatasetError(f"{path}: line {lineno} '{key}:' has non-finite values")
        out[key] = values
    return out


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file: one row-major 3x4 ``T_w_c`` (12 numbers) per line.

    Args:
        path: e.g. ``ROOT/poses/06.txt``.

    Returns:
        ``(N, 4, 4)`` float64 camera-to-world poses (metres), bottom row ``[0, 0, 0, 1]``.

    Raises:
        DatasetError: missing file, no poses, a line without 12 numbers, non-numeric or
            non-finite values, or a rotation block that is not orthonormal (to 1e-3).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: pose file not found (expected 12 numbers per line, row-major 3x4 T_w_c)")
    M = pose_rows(path, 12, "12 (row-major 3x4 pose)", "12 numbers per line")
    T = np.zeros((len(M), 4, 4))
    T[:, :3, :] = M.reshape(-1, 3, 4)
    T[:, 3, 3] = 1.0
    R = T[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    if np.any(err > _ORTHO_TOL):
        bad = int(np.argmax(err > _ORTHO_TOL))
        raise DatasetError(f"{path}: pose {bad} has a non-orthonormal rotation (max |R^T R - I| = {err[bad]:.3g})")
    return T


def read_kitti_times(path: str | Path) -> np.ndarray:
    """Read ``times.txt``: one time in seconds per line -> ``(N,)`` float64."""
    path = Path(path)
    values = [row[0] for row in numeric_rows(path, 1, "1 time in seconds", noun="values")]
    return np.asarray(values, dtype=np.float64)


def normalize_seq_id(seq: str | int) -> str:
    """``9``, ``"9"`` or ``"09"`` -> ``"09"`` (papermill turns ``-p seq 09`` into the int 9)."""
    if is_int(seq):
        value = int(seq)
    elif isinstance(seq, str) and seq.strip().isdigit():
        value = int(seq.strip())
    else:
        raise ConfigError(f"seq: expected a sequence number like 9 or '09', got {seq!r}")
    if value < 0:
        raise ConfigError(f"seq: expected a non-negative sequence number, got {seq!r}")
    return f"{value:02d}"


def _list_pngs(folder: Path) -> list[Path]:
    """The ``.png`` files of ``folder``, sorted; a listed symbolic link that reaches no file is
    named here, before the left and right lists are compared."""
    if not folder.is_dir():
        problem = link_problem(folder)
        if problem is not None:
            raise DatasetError(f"{folder}: this image folder {problem}; point it at the images or replace it")
        raise DatasetError(f"{folder}: image folder not found (expected NNNNNN.png files)")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".png" and not p.name.startswith("."))
    for p in files:
        check_listed_file(p, "image")
    if not files:
        raise DatasetError(f"{folder}: no .png images found")
    return files


def _camera_translation(P: np.ndarray) -> np.ndarray:
    """``t = K^-1 P[:, 3]`` for a rectified ``P = K [I | t]`` (metres, camera-0 axes)."""
    return np.linalg.solve(P[:, :3], P[:, 3])


def load_kitti_sequence(
    root: str | Path, seq: str | int, color: bool = False, n_frames: int | None = None, depth: bool | str = False
) -> StereoSequence:
    """Load one KITTI odometry sequence (images lazily, calibration and poses eagerly).

    Args:
        root: dataset root holding ``sequences/`` and ``poses/``.
        seq: sequence id, int ``9`` or string ``"09"``.
        color: ``False``: grey pair ``image_0/1`` with ``P0/P1``; ``True``: colour pair
            ``image_2/3`` with ``P2/P3`` (poses moved to camera 2, see module docstring).
        n_frames: keep only the first ``n_frames`` frames (``None``: all).
        depth: also expose ``depth_0/NNNNNN.npy`` (camera-0 depth, rendered datasets only) as
            ``depth_paths``; only with ``color=False``. ``"auto"``: when ``depth_0/`` exists
            (rendered sequences), not otherwise (real KITTI).

    Returns:
        StereoSequence with ``layout="kitti"``, ``K = P_left[:, :3]`` (contiguous float64),
        ``baseline_m`` in metres, ``T_w_c`` ``(N, 4, 4)`` or ``None`` (test sequences 11-21
        without a poses file), ``times`` ``(N,)`` seconds, ``image_size`` ``(H, W)``.

    Raises:
        ConfigError: bad ``seq`` or ``n_frames``, or ``depth=True`` with ``color=True``.
        DatasetError: a missing folder or file, malformed calibration/poses/times, fewer
            poses or times than images, left/right image lists that differ, or first
            left/right images that do not decode or differ in size (names the path).
    """
    sid = normalize_seq_id(seq)
    if depth == "auto":
        depth = not color and (Path(root) / "sequences" / sid / "depth_0").is_dir()
    elif not isinstance(depth, bool):
        raise ConfigError(f"depth: expected True, False or 'auto', got {depth!r}")
    if depth and color:
        raise ConfigError("depth: depth_0/ is camera 0's depth; it cannot be used with color=True")
    root = Path(root)
    seq_dir = root / "sequences" / sid
    if not seq_dir.is_dir():
        raise DatasetError(
            f"{seq_dir}: sequence folder not found (expected ROOT/sequences/{sid}/ with image_0, image_1, calib.txt)"
        )
    left_name, right_name, kl, kr = ("image_2", "image_3", "P2", "P3") if color else ("image_0", "image_1", "P0", "P1")
    left = _list_pngs(seq_dir / left_name)
    right = _list_pngs(seq_dir / right_name)
    if len(right) != len(left):
        raise DatasetError(
            f"{seq_dir / right_name}: {len(right)} images, expected {len(left)} like {seq_dir / left_name}"
        )
    for pl, pr in zip(left, right):
        if pl.name != pr.name:
            raise DatasetError(f"{pr}: right image name differs from left image {pl.name!r} at the same position")

    calib_path = seq_dir / "calib.txt"
    calib = read_kitti_calib(calib_path)
    for key in (kl, kr):
        if key not in calib:
            raise DatasetError(
                f"{calib_path}: no '{key}:' line (found {sorted(calib)}), needed for {left_name}/{right_name}"
            )
    P_l, P_r = calib[kl], calib[kr]
    K = np.ascontiguousarray(P_l[:, :3], dtype=np.float64)
    if not np.allclose(P_r[:, :3], K, rtol=1e-6, atol=1e-9):
        raise DatasetError(f"{calib_path}: '{kl}:' and '{kr}:' have different K = P[:, :3]; expected a rectified pair")
    t_l, t_r = _camera_translation(P_l), _camera_translation(P_r)
    baseline = float(t_l[0] - t_r[0])
    if not baseline > 0:
        raise DatasetError(
            f"{calib_path}: baseline from '{kl}:'/'{kr}:' is {baseline} m, expected > 0 (right camera at +x)"
        )

    n_all = len(left)
    pose_path = root / "poses" / f"{sid}.txt"
    T_w_c: np.ndarray | None
    if pose_path.is_file():
        T_w_c = first_poses(read_kitti_poses(pose_path), n_all, pose_path, seq_dir / left_name)
        T_c0_cl = np.eye(4)
        T_c0_cl[:3, 3] = -t_l
        if np.any(t_l != 0):
            T_w_c = np.linalg.inv(T_c0_cl) @ T_w_c @ T_c0_cl
    elif int(sid) >= FIRST_TEST_SEQUENCE:
        T_w_c = None
    else:
        raise DatasetError(f"{pose_path}: pose file not found (sequences 00-10 have ground truth)")

    times_path = seq_dir / "times.txt"
    if times_path.is_file():
        times = read_kitti_times(times_path)
        if len(times) < n_all:
            raise DatasetError(f"{times_path}: {len(times)} times, expected at least {n_all} (one per image)")
        times = times[:n_all]
    else:
        times = np.arange(n_all, dtype=np.float64) / KITTI_FRAME_RATE_HZ

    depth_paths = None
    if depth:
        depth_dir = seq_dir / "depth_0"
        if not depth_dir.is_dir():
            raise DatasetError(f"{depth_dir}: depth folder not found (depth=True expects NNNNNN.npy per image)")
        depth_paths = [depth_dir / (p.stem + ".npy") for p in left]
        for p in depth_paths:
            if not p.is_file():
                raise DatasetError(f"{p}: depth map not found (expected one per image in {seq_dir / left_name})")

    img_l = read_image(left[0], color=False)
    read_image(right[0], color=False, expected_size=img_l.shape[:2])
    image_size = (int(img_l.shape[0]), int(img_l.shape[1]))

    n = frame_count(n_frames, n_all, seq_dir / left_name)
    return StereoSequence(
        name=f"kitti/{sid}" + ("/color" if color else ""),
        root=seq_dir,
        left_paths=left[:n],
        right_paths=right[:n],
        depth_paths=None if depth_paths is None else depth_paths[:n],
        K=K,
        baseline_m=baseline,
        T_w_c=None if T_w_c is None else T_w_c[:n],
        times=times[:n],
        image_size=image_size,
        layout="kitti",
    )


def present_kitti_seqs(root: Path, seqs: tuple[str, ...] = KITTI_TRAIN_SEQS) -> tuple[str, ...]:
    """The sequences of ``seqs`` that a KITTI-layout ``root`` holds (``sequences/SS/`` with
    ``poses/SS.txt``), in order."""
    return tuple(s for s in seqs if (root / "sequences" / s).is_dir() and (root / "poses" / f"{s}.txt").is_file())


#: Where a KITTI-layout sequence keeps its dataset depth and its right images (error messages).
_KITTI_MISSING = ("depth_0/", "a right image folder")


def _normalize_kitti(spec) -> dict:
    """KITTI-layout specs: sequence ids as two digits; no TartanAir fields."""
    if any(v is not None for v in (spec.env, spec.difficulty, spec.traj)):
        raise ConfigError(f"RootSpec: env / difficulty / traj apply to layout 'tartanair', not {spec.layout!r}")
    return {} if spec.seqs is None else {"seqs": tuple(normalize_seq_id(s) for s in spec.seqs)}


def _normalize_render(spec) -> dict:
    """Rendered KITTI-layout specs: as :func:`_normalize_kitti`, and the exact depth only."""
    if spec.depth not in ("auto", "dataset"):
        raise ConfigError(
            f"RootSpec.depth: layout 'render' uses its exact depth ('auto' or 'dataset'), "
            f"got {spec.depth!r} (use layout 'kitti' for other depth sources)"
        )
    return _normalize_kitti(spec)


def _open_kitti_layout(root: Path, spec, render: bool) -> list[StereoSequence]:
    """The sequences ``spec.seqs`` (None: those of 00-08 present) of a KITTI-layout ``root``; their
    ``depth_0/`` exposed where present and the spec's depth can use it (required for ``render``)."""
    ids = spec.seqs
    if ids is None:
        ids = present_kitti_seqs(root)
        if not ids:
            raise DatasetError(
                f"{root}: no KITTI-layout sequence among {list(KITTI_TRAIN_SEQS)} (sequences/SS with poses/SS.txt)"
            )
    want_depth = render or spec.depth in ("auto", "dataset", "dataset_or_sgbm")
    out = []
    for s in ids:
        has_d = (root / "sequences" / s / "depth_0").is_dir()
        if render and not has_d:
            raise DatasetError(f"{root / 'sequences' / s}: layout 'render' needs the rendered depth_0/ folder")
        out.append(load_kitti_sequence(root, s, depth=want_depth and has_d))
    return out


@register_reader("kitti", normalize=_normalize_kitti, missing=_KITTI_MISSING)
def open_kitti_root(spec) -> list[StereoSequence]:
    """Reader of layout ``"kitti"``: the KITTI odometry sequences of ``spec.root``
    (:func:`load_kitti_sequence`, grey pair)."""
    return _open_kitti_layout(resolve(spec.root), spec, render=False)


@register_reader("render", normalize=_normalize_render, missing=_KITTI_MISSING)
def open_render_root(spec) -> list[StereoSequence]:
    """Reader of layout ``"render"``: the rendered KITTI-layout sequences of ``spec.root`` (or of
    ``spec.root/kitti``, a notebook-01 root) with their exact ``depth_0/``."""
    root = resolve(spec.root)
    if not (root / "sequences").is_dir() and (root / "kitti" / "sequences").is_dir():
        root = root / "kitti"
    return _open_kitti_layout(root, spec, render=True)
