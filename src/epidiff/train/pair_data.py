"""Training pairs for the Sparse Epi Matcher (Stage 1, the paper's Sec. III): the held-out split of a pair index and the network-ready pair dataset.

The roots are opened by :func:`epidiff.data.roots.open_roots` (:class:`RootSpec` re-exported here);
``epidiff.data.pairs.build_pair_index`` indexes frame pairs ``(seq_idx, i, j)`` over temporal
baselines ``1..B``, :func:`split_pairs` holds out whole sequences (or the last frames of a
single sequence) for validation, and :class:`PairDataset` turns each row into network-ready
tensors: both images resized to ``image_hw`` with ``K`` scaled per axis
(:func:`epidiff.data.resize.resize_image_and_K`), the relative pose ``T_i_j`` of docs/CONVENTIONS.md, the
ground-truth ``F`` at the network resolution, and the depth of both frames where known.

Everything is deterministic: no augmentation, file reads and resizes only.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..data.pairs import PairIndex, sample_pairs
from ..data.resize import resize_image_and_K
from ..data.types import StereoSequence
from ..errors import ConfigError, DatasetError
from ..geometry.epipolar import essential_from_Rt, fundamental_from_essential
from ..geometry.se3 import point_transform
from ..data.kitti import KITTI_TRAIN_SEQS
from ..data.roots import DEPTH_SOURCES, DepthFn, RootSpec, root_spec

__all__ = [
    "RootSpec",
    "root_spec",
    "PairDataset",
    "DepthFn",
    "split_pairs",
    "subsample_pairs",
    "DEPTH_SOURCES",
    "KITTI_TRAIN_SEQS",
]


def _check_index(index: Any) -> np.ndarray:
    a = np.asarray(index)
    if a.ndim != 2 or a.shape[1] != 3 or not (a.size == 0 or np.issubdtype(a.dtype, np.integer)):
        raise ConfigError(f"index: expected an integer (P, 3) pair index (seq_idx, i, j), got {a.dtype} {a.shape}")
    return np.ascontiguousarray(a, dtype=np.int64)


def split_pairs(index: PairIndex, val_fraction: float, seed: int = 0) -> tuple[PairIndex, PairIndex]:
    """Split a pair index into training and validation pairs without near-duplicate leakage.

    Neighbouring frames are near duplicates, so the split is by contiguous blocks, never by
    random pairs: with several sequences, ``round(val_fraction * S)`` whole sequences (at least
    one, at most ``S - 1``, drawn with ``seed``) are held out; with a single sequence the frames
    from ``cut = round((n + 1) * (1 - val_fraction))`` on (``n`` the largest frame index) are
    validation frames, and pairs that straddle the cut (``i < cut <= j``) are dropped.

    Args:
        index: ``(P, 3)`` int64 rows ``(seq_idx, i, j)``.
        val_fraction: in ``(0, 1)``.
        seed: seed of the choice of held-out sequences.

    Returns:
        ``(train (P_t, 3), val (P_v, 3))`` int64, each in the order of ``index``.

    Raises:
        ConfigError: a bad ``index`` or ``val_fraction``. DatasetError: a split comes out empty.
    """
    a = _check_index(index)
    if isinstance(val_fraction, bool) or not isinstance(val_fraction, (int, float)) or not 0 < val_fraction < 1:
        raise ConfigError(f"val_fraction: expected a number in (0, 1), got {val_fraction!r}")
    if len(a) == 0:
        raise DatasetError("split_pairs: the pair index is empty")
    seqs = np.unique(a[:, 0])
    if len(seqs) >= 2:
        n_val = min(max(int(round(val_fraction * len(seqs))), 1), len(seqs) - 1)
        held = np.random.default_rng(seed).choice(seqs, size=n_val, replace=False)
        is_val = np.isin(a[:, 0], held)
        train, val = a[~is_val], a[is_val]
    else:
        n = int(a[:, 2].max())
        cut = int(round((n + 1) * (1.0 - float(val_fraction))))
        train, val = a[a[:, 2] < cut], a[a[:, 1] >= cut]
    if len(train) == 0 or len(val) == 0:
        raise DatasetError(
            f"split_pairs: val_fraction={val_fraction} leaves {len(train)} training and {len(val)} "
            f"validation pairs from {len(a)} pairs in {len(seqs)} sequence(s); use more frames"
        )
    return np.ascontiguousarray(train), np.ascontiguousarray(val)


def subsample_pairs(index: PairIndex, max_pairs: int | None, seed: int = 0) -> PairIndex:
    """At most ``max_pairs`` rows of ``index``, drawn without replacement with ``seed``, kept in
    index order (``None`` or ``len(index) <= max_pairs``: ``index`` unchanged)."""
    a = _check_index(index)
    if max_pairs is None or len(a) <= max_pairs:
        return a
    rows = sample_pairs(a, int(max_pairs), np.random.default_rng(seed))
    order = np.lexsort((rows[:, 2], rows[:, 1], rows[:, 0]))
    return np.ascontiguousarray(rows[order])


class PairDataset(Dataset):
    """Frame pairs ``(i, j)`` of stereo sequences as network-resolution tensors.

    Args:
        seqs: the sequences (``seq_idx`` of the index rows refers to this list); poses required.
        index: ``(P, 3)`` rows ``(seq_idx, i, j)`` (e.g. ``build_pair_index`` + :func:`split_pairs`).
        image_hw: network resolution ``(H, W)``.
        depth: per sequence a :data:`DepthFn` or ``None`` (``None`` for the whole argument:
            no depth anywhere).
        channels: 1 (grey, KITTI's grey cameras; colour images are converted) or 3 (RGB).

    Each item is a dict (``S = image_hw``; "net" = network pixels):
        ``image0``, ``image1``: ``(C, H, W)`` float32 in [0, 1] (left images of frames i and j);
        ``K``, ``K0``, ``K1``: ``(3, 3)`` float64 intrinsics at the network resolution
        (``K0 = K1 = K``: one camera; the names the matcher loss reads);
        ``K_orig``: ``(3, 3)`` float64 at the original resolution;
        ``scale_xy``: ``(2,)`` float64 ``(W_net / W, H_net / H)``;
        ``T_i_j``, ``T_0_1``: ``(4, 4)`` float64 ``inv(T_w_ci) T_w_cj`` (docs/CONVENTIONS.md; the point
        transform i -> j is its inverse);
        ``F_gt``: ``(3, 3)`` float64 with ``x_j^T F x_i = 0`` in net pixels
        (``F = K^-T [t]x R K^-1``);
        ``depth0``, ``depth1``: ``(H, W)`` float32 metres at the network resolution (nearest
        neighbour; NaN unknown; all NaN when ``has_depth`` is False);
        ``has_depth``: bool scalar; ``seq_idx``, ``i``, ``j``: int64 scalars.

    Raises:
        ConfigError: a bad argument or an index row outside the sequences.
    """

    def __init__(
        self,
        seqs: Sequence[StereoSequence],
        index: PairIndex,
        image_hw: Sequence[int],
        depth: Sequence[DepthFn | None] | None = None,
        channels: int = 1,
    ) -> None:
        self.seqs = list(seqs)
        if not self.seqs or not all(isinstance(s, StereoSequence) for s in self.seqs):
            raise ConfigError(f"seqs: expected a non-empty list of StereoSequence, got {seqs!r}")
        self.index = _check_index(index)
        try:
            h, w = (int(v) for v in image_hw)
        except (TypeError, ValueError):
            raise ConfigError(f"image_hw: expected (H, W) positive ints, got {image_hw!r}") from None
        if h < 1 or w < 1:
            raise ConfigError(f"image_hw: expected (H, W) positive ints, got {image_hw!r}")
        self.image_hw = (h, w)
        self.depth = list(depth) if depth is not None else [None] * len(self.seqs)
        if len(self.depth) != len(self.seqs):
            raise ConfigError(f"depth: expected one entry per sequence ({len(self.seqs)}), got {len(self.depth)}")
        if channels not in (1, 3):
            raise ConfigError(f"channels: expected 1 (grey) or 3 (RGB), got {channels!r}")
        self.channels = channels
        for k, s in enumerate(self.seqs):
            if s.T_w_c is None:
                raise ConfigError(f"seqs[{k}] ({s.name}): no ground-truth poses")
        if len(self.index):
            si, i, j = self.index[:, 0], self.index[:, 1], self.index[:, 2]
            lens = np.array([len(s) for s in self.seqs])
            bad = (si < 0) | (si >= len(self.seqs))
            bad |= ~bad & (
                (i < 0)
                | (j < 0)
                | (i >= lens[np.clip(si, 0, len(lens) - 1)])
                | (j >= lens[np.clip(si, 0, len(lens) - 1)])
            )
            if bad.any():
                raise ConfigError(
                    f"index: row {self.index[np.argmax(bad)].tolist()} is outside the "
                    f"{len(self.seqs)} sequence(s) of lengths {lens.tolist()}"
                )

    def __len__(self) -> int:
        return int(len(self.index))

    def _image(self, seq: StereoSequence, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        img = seq.load_left(k, color=self.channels == 3)
        img_r, K_r, scale = resize_image_and_K(img, seq.K, self.image_hw)
        return img_r, K_r, scale

    def _depth(self, fn: DepthFn, k: int, seq: StereoSequence) -> np.ndarray:
        d = np.asarray(fn(k), dtype=np.float32)
        if d.shape != seq.image_size:
            raise DatasetError(f"{seq.root}: depth of frame {k} has shape {d.shape}, expected {seq.image_size}")
        d = np.where(np.isfinite(d) & (d > 0), d, np.float32(np.nan))
        h, w = self.image_hw
        return cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        if not 0 <= int(idx) < len(self):
            raise IndexError(f"PairDataset: index {idx} out of range for {len(self)} pairs")
        s, i, j = (int(v) for v in self.index[int(idx)])
        seq = self.seqs[s]
        im0, K_r, scale = self._image(seq, i)
        im1, _, _ = self._image(seq, j)
        T = seq.T_i_j(i, j)
        R, t = point_transform(T)
        F_gt = fundamental_from_essential(essential_from_Rt(R, t), K_r)

        def chw(img: np.ndarray) -> torch.Tensor:
            x = torch.from_numpy(np.ascontiguousarray(img)).float().div_(255.0)
            return x[None] if x.ndim == 2 else x.permute(2, 0, 1).contiguous()

        fn = self.depth[s]
        if fn is not None:
            d0, d1 = self._depth(fn, i, seq), self._depth(fn, j, seq)
        else:
            d0 = d1 = np.full(self.image_hw, np.nan, np.float32)
        K_t = torch.from_numpy(K_r)
        T_t = torch.from_numpy(np.ascontiguousarray(T))
        return {
            "image0": chw(im0),
            "image1": chw(im1),
            "K": K_t,
            "K0": K_t.clone(),
            "K1": K_t.clone(),
            "K_orig": torch.from_numpy(seq.K.copy()),
            "scale_xy": torch.from_numpy(scale),
            "T_i_j": T_t,
            "T_0_1": T_t.clone(),
            "F_gt": torch.from_numpy(np.ascontiguousarray(F_gt)),
            "depth0": torch.from_numpy(np.ascontiguousarray(d0)),
            "depth1": torch.from_numpy(np.ascontiguousarray(d1)),
            "has_depth": torch.tensor(fn is not None),
            "seq_idx": torch.tensor(s),
            "i": torch.tensor(i),
            "j": torch.tensor(j),
        }

    def describe(self) -> dict[str, Any]:
        """JSON-able description: sequences (name, root, frames, depth), pair count, baselines and a
        SHA-256 over the pair index, the poses, the intrinsics and the used image files' sizes."""
        h = hashlib.sha256(self.index.tobytes())
        used = sorted({int(s) for s in self.index[:, 0]}) if len(self.index) else []
        for s in used:
            seq = self.seqs[s]
            h.update(seq.name.encode())
            h.update(np.ascontiguousarray(seq.K).tobytes())
            h.update(np.ascontiguousarray(seq.T_w_c).tobytes())
            frames = np.unique(self.index[self.index[:, 0] == s, 1:])
            for k in frames:
                p = seq.left_paths[int(k)]
                h.update(f"{p.name}:{p.stat().st_size if p.exists() else -1}".encode())
        base = (self.index[:, 2] - self.index[:, 1]) if len(self.index) else np.zeros(0, np.int64)
        return {
            "pairs": len(self),
            "image_hw": list(self.image_hw),
            "baselines": sorted({int(b) for b in base}),
            "sequences": [
                {
                    "name": self.seqs[s].name,
                    "root": str(self.seqs[s].root),
                    "frames": len(self.seqs[s]),
                    "pairs": int((self.index[:, 0] == s).sum()),
                    "depth": self.depth[s] is not None,
                }
                for s in used
            ],
            "sha256": h.hexdigest(),
        }
