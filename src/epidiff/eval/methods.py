"""Row names of the paper's tables and their parts (the paper's Sec. III).

A row is ``matcher [+ refiner] + estimator`` joined by ``" + "``; the evaluation builds a row
from its name, so a new method is one new part.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from ..errors import ConfigError
from ..refiners import REFINERS as _REFINER_REGISTRY

#: Refiner names of the rows, in the order of the refiner registry (DDPM, Consensus).
REFINERS: tuple[str, ...] = tuple(_REFINER_REGISTRY)

#: Rows whose label is not the parts joined by " + " (the paper's Sec. III).
ALIASES: dict[str, tuple[str, str | None, str]] = {"Deep Fundamental Matrix": ("Sparse Epi Matcher", None, "DFM")}

_EST = ("RANSAC", "MAGSAC", "MAGSAC++", "DSAC")
TABLE_I_ROWS: tuple[str, ...] = tuple(
    [f"Sparse Epi Matcher + {e}" for e in _EST]
    + [f"Sparse Epi Matcher + DDPM + {e}" for e in _EST]
    + ["Deep Fundamental Matrix", "Sparse Epi Matcher + DDPM + GraphDiffSVD"]
)
TABLE_II_ROWS: tuple[str, ...] = tuple(r for r in TABLE_I_ROWS if r != "Deep Fundamental Matrix")
#: Reference rows beyond the paper: classical SIFT rows (no trained checkpoint), and the DDPM's
#: non-learned prior alone ("Consensus", :mod:`epidiff.refiners.consensus_refiner`) before MAGSAC++.
REFERENCE_ROWS: tuple[str, ...] = (
    "SIFT + RANSAC",
    "SIFT + MAGSAC",
    "SIFT + MAGSAC++",
    "Sparse Epi Matcher + Consensus + MAGSAC++",
)


@dataclass(frozen=True)
class MethodSpec:
    """The three parts of one table row."""

    name: str  #: the row label, exactly as in the paper's table
    matcher: str  #: a key of ``epidiff.matchers.MATCHERS``
    refiner: str | None  #: ``"DDPM"``, ``"Consensus"`` (the DDPM's prior alone) or ``None``
    estimator: str  #: a key of ``epidiff.estimators.ESTIMATORS`` or a learned estimator

    @property
    def slug(self) -> str:
        """File-name form of the row, e.g. ``sift__magsacpp``."""
        return slugify(self.name)


def parse_method(name: str) -> MethodSpec:
    """Split a row label into its parts.

    Raises:
        ConfigError: the label has fewer than two parts or more than one refiner.
    """
    if name in ALIASES:
        m, r, e = ALIASES[name]
        return MethodSpec(name, m, r, e)
    parts = [p.strip() for p in name.split(" + ")]
    if len(parts) == 2:
        return MethodSpec(name, parts[0], None, parts[1])
    if len(parts) == 3 and parts[1] in REFINERS:
        return MethodSpec(name, parts[0], parts[1], parts[2])
    raise ConfigError(
        f"methods: cannot parse row {name!r}; expected 'MATCHER + ESTIMATOR' or "
        f"'MATCHER + {'|'.join(REFINERS)} + ESTIMATOR' (or one of {sorted(ALIASES)})"
    )


def slugify(name: str) -> str:
    """``"Sparse Epi Matcher + DDPM + MAGSAC++"`` -> ``"sparse_epi_matcher__ddpm__magsacpp"``."""
    s = name.replace("++", "pp").lower()
    s = " + ".join(re.sub(r"[^a-z0-9]+", "_", p).strip("_") for p in s.split(" + "))
    return s.replace(" + ", "__")
