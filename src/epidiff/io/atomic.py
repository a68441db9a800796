"""Import path of the atomic file writes and the atomic run folders (one name for both).

The writes live in :mod:`epidiff.io.atomic_files`, the run folders in
:mod:`epidiff.io.run_folders`.
"""

from .atomic_files import atomic_save_json, atomic_save_npy, atomic_write, remove_stale_temps
from .run_folders import RunFolder, recover_run_folders, run_folder

__all__ = [
    "atomic_write",
    "atomic_save_npy",
    "atomic_save_json",
    "run_folder",
    "RunFolder",
    "recover_run_folders",
    "remove_stale_temps",
]
