"""File I/O: atomic writes and atomic run folders, the one import path notebooks and scripts use.

The writes live in :mod:`epidiff.io.atomic_files`, the run folders in
:mod:`epidiff.io.run_folders` (the rules of which folder a run may replace in
:mod:`epidiff.io.run_checks`); modules of the package import them from there. Trajectory files:
:mod:`epidiff.data.poses`.
"""

from epidiff.io.atomic_files import atomic_save_json, atomic_save_npy, atomic_write, remove_stale_temps
from epidiff.io.run_folders import RunFolder, published_files, recover_run_folders, run_folder, sha256_file

__all__ = [
    "atomic_write",
    "atomic_save_npy",
    "atomic_save_json",
    "remove_stale_temps",
    "run_folder",
    "RunFolder",
    "recover_run_folders",
    "published_files",
    "sha256_file",
]
