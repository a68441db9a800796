"""The library's docstrings and comments speak to users: no development history (sessions, issue
numbers) and no paths outside the repository."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "epidiff"
HISTORY = re.compile(
    r"[Ss]ession \d|\b[Ii]ssue #?\d|\(issue|\bSPEC\b|/work/|/root/|/home/|\.\./shared|\b20\d\d-\d\d-\d\d\b"
)


@pytest.mark.parametrize("path", sorted(SRC.rglob("*.py")), ids=lambda p: str(p.relative_to(SRC)))
def test_module_holds_no_development_history(path):
    hits = [f"{k + 1}: {ln.strip()}" for k, ln in enumerate(path.read_text().splitlines()) if HISTORY.search(ln)]
    assert not hits, hits
