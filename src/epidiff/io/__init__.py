"""File I/O: atomic writes and atomic run folders (trajectory files: :mod:`epidiff.data.poses`)."""

from epidiff.io.atomic import atomic_save_json, atomic_save_npy, atomic_write

__all__ = ["atomic_write", "atomic_save_npy", "atomic_save_json"]
