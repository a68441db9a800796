"""Where things live: relative paths in notebook parameters are relative to the repository root.

Notebooks run from JupyterLab (cwd = ``notebooks/``) and from papermill (cwd = wherever the user
is), so every path parameter is resolved against the repository root rather than the cwd.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent


def repo_root() -> Path:
    """The repository root: the folder above ``src/epidiff`` (editable install)."""
    root = _PACKAGE_DIR.parents[1]
    if not (root / "pyproject.toml").is_file():
        # Installed non-editable: fall back to the current directory.
        return Path.cwd()
    return root


def resolve(path: str | Path) -> Path:
    """An absolute path: ``path`` itself if absolute (``~`` expanded), else under the repo root."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else repo_root() / p


def seq_id(seq: int | str) -> str:
    """KITTI sequence id as two digits: papermill turns ``-p seq 09`` into the integer 9."""
    s = str(seq).strip()
    if not s.isdigit():
        raise ValueError(f"seq: expected a sequence number such as 9 or '09', got {seq!r}")
    return f"{int(s):02d}"
