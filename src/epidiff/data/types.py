"""The one in-memory description of a stereo sequence that every reader returns.

Conventions (docs/CONVENTIONS.md): camera frame x right / y down / z forward, poses ``T_w_c``
camera-to-world, relative pose ``T_i_j = inv(T_w_ci) @ T_w_cj`` (camera j in camera i).
Images are read lazily with OpenCV; only paths, calibration and poses live in memory.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from epidiff.errors import ConfigError, DatasetError

__all__ = ["StereoSequence", "read_image", "MIN_VALID_DEPTH_FRACTION"]

#: A dataset depth map with fewer finite, positive values than this fraction is refused.
MIN_VALID_DEPTH_FRACTION = 0.01


def read_image(path: Path, color: bool = False, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode one image file with OpenCV and check its size.

    Args:
        path: image file (PNG for both datasets).
        color: ``True`` gives RGB ``(H, W, 3)`` uint8 (a grey file is replicated to 3
            channels); ``False`` gives grey ``(H, W)`` uint8 (OpenCV's BGR->grey weights).
        expected_size: ``(H, W)`` the image must have, or ``None`` to skip the check.

    Returns:
        uint8 array ``(H, W)`` or ``(H, W, 3)`` (RGB order).

    Raises:
        DatasetError: the file does not decode, or its size differs from ``expected_size``
            (the message names the file and both sizes).
    """
    flag = cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE
    img = cv2.imread(str(path), flag)
    if img is None:
        raise DatasetError(f"{path}: could not be read as an image (missing, empty or not an image file)")
    size = (int(img.shape[0]), int(img.shape[1]))
    if expected_size is not None and size != tuple(expected_size):
        raise DatasetError(
            f"{path}: image size (H, W) = {size}, expected {tuple(expected_size)} like the other images of the sequence"
        )
    if color:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(img)


@dataclass
class StereoSequence:
    """A rectified stereo sequence with calibration and (optional) ground-truth poses.

    Attributes:
        name: readable id, e.g. ``"kitti/06"``.
        root: folder the sequence was read from.
        left_paths: N left image files (the camera whose poses are ``T_w_c``).
        right_paths: N right image files, or ``None`` (e.g. TartanAir with depth only).
        depth_paths: N ``.npy`` depth maps of the left camera (float32 metres), or ``None``.
        K: ``(3, 3)`` float64 intrinsics of the left (= right, rectified) camera, pixels.
        baseline_m: stereo baseline in metres (right camera centre at ``+b`` along x).
        T_w_c: ``(N, 4, 4)`` float64 camera-to-world poses of the left camera, or ``None``
            when the dataset has no ground truth (KITTI test sequences 11-21).
        times: ``(N,)`` float64 timestamps in seconds.
        image_size: ``(H, W)`` of every image in the sequence.
        layout: the layout it was read in (``"kitti"``, ``"tartanair"``, or another
            :mod:`epidiff.data.readers` layout; error messages name its folders).
    """

    name: str
    root: Path
    left_paths: list[Path]
    right_paths: list[Path] | None
    depth_paths: list[Path] | None
    K: np.ndarray
    baseline_m: float
    T_w_c: np.ndarray | None
    times: np.ndarray
    image_size: tuple[int, int]
    layout: str
    _n: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        self.left_paths = [Path(p) for p in self.left_paths]
        n = len(self.left_paths)
        where = f"{self.root} ({self.name})"
        if n == 0:
            raise DatasetError(f"{where}: a sequence needs at least one image, got none")
        for label, paths in (("right_paths", self.right_paths), ("depth_paths", self.depth_paths)):
            if paths is not None and len(paths) != n:
                raise DatasetError(f"{where}: {label} has {len(paths)} entries, expected {n} (one per left image)")
        if self.right_paths is not None:
            self.right_paths = [Path(p) for p in self.right_paths]
        if self.depth_paths is not None:
            self.depth_paths = [Path(p) for p in self.depth_paths]
        K = np.ascontiguousarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise DatasetError(f"{where}: K must be a finite (3, 3) matrix, got shape {K.shape}")
        self.K = K
        self.baseline_m = float(self.baseline_m)
        if self.T_w_c is not None:
            T = np.ascontiguousarray(self.T_w_c, dtype=np.float64)
            if T.shape != (n, 4, 4):
                raise DatasetError(f"{where}: T_w_c has shape {T.shape}, expected ({n}, 4, 4)")
            self.T_w_c = T
        times = np.ascontiguousarray(self.times, dtype=np.float64)
        if times.shape != (n,):
            raise DatasetError(f"{where}: times has shape {times.shape}, expected ({n},)")
        self.times = times
        if len(self.image_size) != 2:
            raise DatasetError(f"{where}: image_size must be (H, W), got {self.image_size!r}")
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        if not isinstance(self.layout, str) or not self.layout:
            raise DatasetError(
                f"{where}: layout must be a reader layout name (epidiff.data.readers), got {self.layout!r}"
            )
        self._n = n

    def __len__(self) -> int:
        return self._n

    def _index(self, i: int, label: str = "i") -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"{label}: expected an int frame index, got {type(i).__name__}")
        if not 0 <= int(i) < self._n:
            raise IndexError(f"{label}={int(i)} out of range for {self.name!r} with {self._n} frames")
        return int(i)

    @property
    def has_right(self) -> bool:
        """Whether right images exist."""
        return self.right_paths is not None

    @property
    def has_depth(self) -> bool:
        """Whether dataset depth maps exist."""
        return self.depth_paths is not None

    def load_left(self, i: int, color: bool = False) -> np.ndarray:
        """Left image ``i``: uint8 grey ``(H, W)`` or, with ``color=True``, RGB ``(H, W, 3)``."""
        return read_image(self.left_paths[self._index(i)], color, self.image_size)

    def load_right(self, i: int, color: bool = False) -> np.ndarray:
        """Right image ``i`` (same format as :meth:`load_left`); DatasetError if there are none."""
        k = self._index(i)
        if self.right_paths is None:
            raise DatasetError(f"{self.root}: sequence {self.name!r} has no right images")
        return read_image(self.right_paths[k], color, self.image_size)

    def load_depth(self, i: int) -> np.ndarray:
        """Dataset depth of left frame ``i``: float32 ``(H, W)`` metres along the optical axis.

        Raises:
            DatasetError: no depth in this sequence, or the ``.npy`` file does not load, is not
                float32, is not ``image_size``, or fewer than :data:`MIN_VALID_DEPTH_FRACTION`
                of its values are finite and positive (message names the file).
        """
        k = self._index(i)
        if self.depth_paths is None:
            raise DatasetError(f"{self.root}: sequence {self.name!r} has no depth maps")
        path = self.depth_paths[k]
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise DatasetError(f"{path}: could not be read as a .npy depth map ({exc})") from exc
        if depth.dtype != np.float32 or depth.shape != self.image_size:
            raise DatasetError(f"{path}: depth map is {depth.dtype} {depth.shape}, expected float32 {self.image_size}")
        valid = float(np.count_nonzero(np.isfinite(depth) & (depth > 0))) / max(depth.size, 1)
        if valid < MIN_VALID_DEPTH_FRACTION:
            raise DatasetError(
                f"{path}: only {100 * valid:.3g} % of the depth values are finite and positive "
                f"(at least {100 * MIN_VALID_DEPTH_FRACTION:g} % needed; the rest is NaN, inf or <= 0)"
            )
        return depth

    def T_i_j(self, i: int, j: int) -> np.ndarray:
        """Relative pose ``T_i_j = inv(T_w_ci) @ T_w_cj`` (camera j in camera i), ``(4, 4)``.

        The point transform from camera i to camera j is ``(R, t) = inv(T_i_j)`` (docs/CONVENTIONS.md).

        Raises:
            DatasetError: the sequence has no ground-truth poses.
        """
        a, b = self._index(i, "i"), self._index(j, "j")
        if self.T_w_c is None:
            raise DatasetError(f"{self.root}: sequence {self.name!r} has no ground-truth poses")
        # inv(T_w_ci) @ T_w_cj exactly (file rotations are only orthonormal to ~1e-7)
        out = np.linalg.solve(self.T_w_c[a], self.T_w_c[b])
        out[3] = (0.0, 0.0, 0.0, 1.0)
        return out

    def subset(self, start: int = 0, n: int | None = None, stride: int = 1) -> "StereoSequence":
        """Frames ``start, start + stride, ...`` (``n`` of them; ``None`` or ``-1``: to the end).

        Poses keep the original world frame (they are not re-based to the first frame).

        Raises:
            ConfigError: ``start`` outside ``[0, N)``, ``stride < 1``, ``n`` not positive, or
                more frames asked than the sequence holds from ``start`` with ``stride``.
        """
        for label, v in (("start", start), ("stride", stride)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ConfigError(f"{label}: expected an int, got {v!r}")
        if not 0 <= start < self._n:
            raise ConfigError(f"start: expected 0 <= start < {self._n}, got {start}")
        if stride < 1:
            raise ConfigError(f"stride: expected >= 1, got {stride}")
        available = len(range(start, self._n, stride))
        if n is None or n == -1:
            n = available
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ConfigError(f"n: expected a positive int, None or -1, got {n!r}")
        if n > available:
            raise ConfigError(
                f"n: asked for {n} frames from start={start} with stride={stride}, "
                f"but {self.name!r} has only {available} there ({self._n} frames in all)"
            )
        idx = list(range(start, start + n * stride, stride))

        def pick(paths: list[Path] | None) -> list[Path] | None:
            return None if paths is None else [paths[k] for k in idx]

        return dataclasses.replace(
            self,
            left_paths=pick(self.left_paths),
            right_paths=pick(self.right_paths),
            depth_paths=pick(self.depth_paths),
            K=self.K.copy(),
            T_w_c=None if self.T_w_c is None else self.T_w_c[idx].copy(),
            times=self.times[idx].copy(),
        )
