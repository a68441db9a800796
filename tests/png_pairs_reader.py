"""A dataset reader outside the package: what adding a layout takes (one module, one registration line).

Layout ``"png_pairs"`` of a root holding one folder per sequence::

    ROOT/SS/left/NAME.png     left images (sorted by name)
    ROOT/SS/right/NAME.png    right images, the same names
    ROOT/SS/poses.txt         one row-major 3x4 T_w_c of the left camera per line (12 numbers)
    ROOT/SS/camera.txt        'fx fy cx cy baseline_m' of the rectified pair

Imported by tests/test_data_readers.py, and by notebook 05 through its ``readers`` parameter
(with this folder on ``PYTHONPATH``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from epidiff.data.readers import register_reader
from epidiff.data.types import StereoSequence, read_image
from epidiff.errors import DatasetError
from epidiff.paths import resolve

LAYOUT = "png_pairs"


def _pngs(folder: Path) -> list[Path]:
    files = sorted(folder.glob("*.png")) if folder.is_dir() else []
    if not files:
        raise DatasetError(f"{folder}: no .png images found (layout {LAYOUT!r})")
    return files


def _read_sequence(folder: Path) -> StereoSequence:
    """One sequence folder of the layout (module docstring)."""
    left, right = _pngs(folder / "left"), _pngs(folder / "right")
    if [p.name for p in left] != [p.name for p in right]:
        raise DatasetError(f"{folder / 'right'}: expected the image names of {folder / 'left'}")
    fx, fy, cx, cy, baseline = np.loadtxt(folder / "camera.txt", dtype=np.float64).reshape(5)
    rows = np.loadtxt(folder / "poses.txt", dtype=np.float64, ndmin=2)
    if rows.shape != (len(left), 12):
        raise DatasetError(f"{folder / 'poses.txt'}: shape {rows.shape}, expected ({len(left)}, 12)")
    T_w_c = np.tile(np.eye(4), (len(left), 1, 1))
    T_w_c[:, :3, :] = rows.reshape(-1, 3, 4)
    size = read_image(left[0]).shape[:2]
    return StereoSequence(
        name=f"{LAYOUT}/{folder.name}",
        root=folder,
        left_paths=left,
        right_paths=right,
        depth_paths=None,
        K=np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
        baseline_m=baseline,
        T_w_c=T_w_c,
        times=np.arange(len(left), dtype=np.float64),
        image_size=size,
        layout=LAYOUT,
    )


@register_reader(LAYOUT, missing=("no depth files in this layout", "right/"))
def open_png_pairs(spec) -> list[StereoSequence]:
    """The sequences ``spec.seqs`` (None: every sequence folder) of a ``png_pairs`` root."""
    root = resolve(spec.root)
    ids = spec.seqs if spec.seqs is not None else sorted(p.name for p in root.iterdir() if p.is_dir())
    return [_read_sequence(root / sid) for sid in ids]


def write_png_pairs(seq: StereoSequence, out: Path, sid: str) -> Path:
    """Copy ``seq`` (grey pair, poses, K and baseline) into ``out/sid`` in this layout; returns ``out``."""
    folder = out / sid
    for side, paths in (("left", seq.left_paths), ("right", seq.right_paths)):
        (folder / side).mkdir(parents=True, exist_ok=True)
        for p in paths:
            (folder / side / p.name).write_bytes(Path(p).read_bytes())
    np.savetxt(folder / "poses.txt", seq.T_w_c[:, :3, :].reshape(-1, 12), fmt="%.17g")
    K = seq.K
    np.savetxt(folder / "camera.txt", [[K[0, 0], K[1, 1], K[0, 2], K[1, 2], seq.baseline_m]], fmt="%.17g")
    return out
