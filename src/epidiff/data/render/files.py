"""Writing of the rendered files: atomic images, depth maps and text, number formatting."""

from __future__ import annotations

import io
import os
from pathlib import Path

import cv2
import numpy as np

from epidiff.io.atomic_files import atomic_write

__all__ = ["write_png", "write_npy", "write_text", "fmt"]


def _write_bytes(path: Path, data: bytes) -> None:
    """Write bulk data (images, depth) atomically: temporary file in the same folder, then
    ``os.replace``; no fsync per file (7 ms each here): the fsync-ed ``render_config.json``,
    written last, marks a finished sequence."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_png(path: Path, img: np.ndarray) -> None:
    """An RGB ``(H, W, 3)`` or grey ``(H, W)`` uint8 image as PNG, atomically."""
    bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    _write_bytes(path, buf.tobytes())


def write_npy(path: Path, arr: np.ndarray) -> None:
    """An array as ``.npy`` (no pickle), atomically."""
    bio = io.BytesIO()
    np.save(bio, np.ascontiguousarray(arr), allow_pickle=False)
    _write_bytes(path, bio.getvalue())


def write_text(path: Path, text: str) -> None:
    """Metadata files: :func:`epidiff.io.atomic_files.atomic_write` (fsync-ed, then renamed)."""
    with atomic_write(path, "w") as fh:
        fh.write(text)


def fmt(values: np.ndarray, spec: str) -> str:
    """The values, flattened, as one line of ``spec``-formatted numbers."""
    return " ".join(spec % v for v in np.asarray(values, dtype=np.float64).ravel())
