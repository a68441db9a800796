"""Shared fixtures: the real dataset excerpts live outside the repository."""

from __future__ import annotations

import os
from pathlib import Path

#: Test processes run at once (``pytest -n N``, what ``make test`` does): each takes its share of
#: the cores, and so do the notebook kernels and subprocesses it starts (they inherit the
#: environment). Set before torch is imported, so its OpenMP pool is that size from the start.
WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if WORKERS > 1:
    _share = str(max(1, (os.cpu_count() or 1) // WORKERS))
    os.environ.update(OMP_NUM_THREADS=_share, MKL_NUM_THREADS=_share)

import pytest  # noqa: E402
import torch  # noqa: E402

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


def _torch_threads(n: int):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    yield
    torch.set_num_threads(old)


@pytest.fixture
def one_thread():
    """One intra-op thread: the test machine is shared (oversubscribed OpenMP stalls), and the
    torchrun subprocesses run with OMP_NUM_THREADS=1, so in-process runs match them."""
    yield from _torch_threads(1)


@pytest.fixture
def two_threads():
    """Two intra-op threads (the CI machine's cores), whatever the caller had set; one process
    of ``pytest -n`` takes its share of them."""
    yield from _torch_threads(2 if WORKERS == 1 else int(os.environ["OMP_NUM_THREADS"]))


#: The modules that take minutes (each runs every notebook): collected first, so that
#: ``pytest -n 2 --dist loadfile`` starts them at once on different workers.
SLOW_FIRST = ("test_notebooks_run.py", "test_notebooks_real.py")


def pytest_collection_modifyitems(items):
    rank = {name: k for k, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
