"""File I/O: atomic writes and trajectory files (KITTI, TUM)."""

from epidiff.io.atomic import atomic_save_json, atomic_save_npy, atomic_write
from epidiff.io.poses import read_kitti_poses, read_tum_poses, write_kitti_poses, write_tum_poses

__all__ = [
    "atomic_write",
    "atomic_save_npy",
    "atomic_save_json",
    "write_kitti_poses",
    "read_kitti_poses",
    "write_tum_poses",
    "read_tum_poses",
]
