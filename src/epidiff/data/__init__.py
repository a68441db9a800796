"""Dataset readers (KITTI odometry, TartanAir v1), resizing and pair indexing.

The one way in for data is :func:`open_root` (:mod:`epidiff.data.roots`): a :class:`RootSpec` in,
the sequences of that root and their depth out, read by the reader of the spec's layout
(:func:`register_reader`, :mod:`epidiff.data.readers`).

``render.py`` and ``depth.py`` are imported explicitly (``from epidiff.data.render import ...``).
"""

from epidiff.data.kitti import load_kitti_sequence, normalize_seq_id, read_kitti_calib, read_kitti_poses
from epidiff.data.pairs import PairIndex, build_pair_index, sample_pairs
from epidiff.data.readers import register_reader
from epidiff.data.resize import keypoints_to_network, keypoints_to_original, resize_image_and_K, scale_K
from epidiff.data.roots import RootSpec, depth_provider, open_root, open_roots
from epidiff.data.tartanair import load_tartanair_trajectory, read_tartanair_poses
from epidiff.data.types import StereoSequence, read_image

__all__ = [
    "open_root",
    "open_roots",
    "depth_provider",
    "RootSpec",
    "register_reader",
    "StereoSequence",
    "read_image",
    "read_kitti_calib",
    "read_kitti_poses",
    "normalize_seq_id",
    "load_kitti_sequence",
    "read_tartanair_poses",
    "load_tartanair_trajectory",
    "resize_image_and_K",
    "scale_K",
    "keypoints_to_network",
    "keypoints_to_original",
    "PairIndex",
    "build_pair_index",
    "sample_pairs",
]
