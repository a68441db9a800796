"""Shared fixtures: the real dataset excerpts live outside the repository."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("EPIDIFF_SHARED_DATA", REPO.parent / "shared" / "data"))


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(
            f"real dataset excerpt not found at {path}; set EPIDIFF_SHARED_DATA to the folder "
            "holding kitti_odometry_mini/ and tartanair_mini/ to run this test"
        )
    return path


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """Root of the real KITTI odometry excerpt (sequence 06, frames 0-50)."""
    return _require(SHARED_DATA / "kitti_odometry_mini")


@pytest.fixture(scope="session")
def tartanair_root() -> Path:
    """The real TartanAir v1 excerpt: one trajectory folder (10 frames, no right images)."""
    return _require(SHARED_DATA / "tartanair_mini" / "P000")
