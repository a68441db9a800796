"""Typed evaluation results: the metrics defined once, the row type and its one serializer.

Every table row of notebooks 05 and 06 (and of the held-out evaluation of notebook 04) is a
:class:`ResultRow`: the method, its pairs and failures and one value per :class:`Metric` of
:data:`METRICS`. ``metrics.json`` holds the rows under ``"table"`` (:func:`write_metrics_json`,
:func:`read_metrics_json`); the tables (:mod:`epidiff.eval.tables`), the reproduction report
(:mod:`epidiff.plotting.report`) and the README block (:mod:`epidiff.plotting.readme`) are
written from rows read back from such JSON, never from Markdown.

A metric's key, header, unit and paper column are written only here: a new metric, or a new
header for one, is one line of :data:`METRICS`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from ..errors import DatasetError
from ..io.atomic_files import atomic_save_json

__all__ = [
    "Metric",
    "METRICS",
    "PAPER_METRICS",
    "SUMMARY",
    "RRE",
    "RTE",
    "SAMPSON",
    "SAMPSON_INLIERS",
    "SAMPSON_GT",
    "ATE",
    "APE",
    "APE_R",
    "T_REL",
    "R_REL",
    "COUNTS",
    "ResultRow",
    "metric",
    "fmt_value",
    "summary_markdown",
    "write_metrics_json",
    "read_metrics_json",
]


@dataclass(frozen=True)
class Metric:
    """One metric of a table row.

    Attributes:
        key: its key in ``metrics.json`` and in the table CSV.
        header: its column header in every Markdown / LaTeX table.
        paper: its column in ``paper_tables.csv``; None where the paper reports none.
    """

    key: str
    header: str
    paper: str | None = None


RRE = Metric("RRE_deg", "RRE (deg)", "RRE_deg")  #: mean relative rotation error over solved pairs
RTE = Metric("RTE_m", "RTE (m)", "RTE_m")  #: mean relative translation error over solved pairs
SAMPSON = Metric("Sampson_px2", "Sampson (px^2)", "Sampson")  #: mean Sampson, every match, estimated F
ATE = Metric("ATE_m", "ATE (m)", "ATE_m")  #: evo APE translation RMSE after SE(3) alignment
APE = Metric("APE_m", "APE (m)", "APE_m")  #: evo APE translation RMSE, no alignment
APE_R = Metric("APE_R_deg", "APE-R (deg)", "APE_R_deg")  #: evo APE rotation angle mean, no alignment
SAMPSON_INLIERS = Metric("Sampson_inliers_px2", "Sampson inliers (px^2)")  #: the inliers, estimated F
SAMPSON_GT = Metric("Sampson_gt_px2", "Sampson GT-F (px^2)")  #: the inliers, ground-truth F
T_REL = Metric("t_rel_pct", "KITTI t_rel (%)")  #: KITTI odometry translation drift (None under 100 m)
R_REL = Metric("r_rel_deg_per_100m", "KITTI r_rel (deg/100 m)")  #: KITTI odometry rotation drift

#: Every metric of a row, in the tables' column order (the paper's columns first).
METRICS: tuple[Metric, ...] = (RRE, RTE, SAMPSON, ATE, APE, APE_R, SAMPSON_INLIERS, SAMPSON_GT, T_REL, R_REL)
#: The metrics the paper reports (ours beside the paper's in Tables I and II).
PAPER_METRICS: tuple[Metric, ...] = tuple(m for m in METRICS if m.paper)
#: The metrics of the short summaries (README, held-out rows of notebook 04).
SUMMARY: tuple[Metric, ...] = (RRE, RTE, ATE)
#: The counts of a row after its metrics (the header of each is its key).
COUNTS: tuple[str, ...] = ("pairs", "failures")

_BY_KEY = {m.key: m for m in METRICS}


def metric(key: str) -> Metric:
    """The :class:`Metric` of a ``metrics.json`` key.

    Raises:
        KeyError: naming the key and the known ones.
    """
    try:
        return _BY_KEY[key]
    except KeyError:
        raise KeyError(f"{key!r}: not a metric; expected one of {sorted(_BY_KEY)}") from None


def _finite(v: Any) -> float | None:
    """``v`` as a float, None where it is None or not finite (NaN: undefined, e.g. not alignable)."""
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


@dataclass(frozen=True)
class ResultRow:
    """One table row: a method over the pairs of one sequence.

    Attributes:
        method: the row label (:mod:`epidiff.eval.methods`).
        pairs: pairs evaluated; failures: pairs the row failed on.
        values: ``{metric key: value}`` for every metric of :data:`METRICS`; None where undefined
            (no solved pair, a path too short for the KITTI drift, not alignable). Non-finite
            values are stored as None, so a row reads back from JSON as it was written.
        seconds: matching (+ refinement) and estimation time of the row; None when not timed.
    """

    method: str
    pairs: int
    failures: int
    values: Mapping[str, float | None] = field(default_factory=dict)
    seconds: float | None = None

    def __post_init__(self) -> None:
        unknown = sorted(set(self.values) - set(_BY_KEY))
        if unknown:
            raise ValueError(f"ResultRow {self.method!r}: unknown metrics {unknown}; expected {sorted(_BY_KEY)}")
        object.__setattr__(self, "values", {m.key: _finite(self.values.get(m.key)) for m in METRICS})
        object.__setattr__(self, "seconds", _finite(self.seconds))

    def __getitem__(self, key: str) -> Any:
        """A metric's value by key, or ``"method"``, ``"pairs"``, ``"failures"``, ``"seconds"``."""
        if key in self.values:
            return self.values[key]
        if key in ("method", "seconds", *COUNTS):
            return getattr(self, key)
        raise KeyError(key)

    def get(self, key: str, default: Any = None) -> Any:
        """``self[key]``, ``default`` for a key a row does not have (as ``dict.get``)."""
        try:
            return self[key]
        except KeyError:
            return default

    @property
    def solved_none(self) -> bool:
        """Whether every pair failed (its trajectory stands still)."""
        return self.pairs > 0 and self.failures == self.pairs

    def blanked(self) -> ResultRow:
        """This row with every metric None when it solved no pair (else the row itself).

        A row whose every pair failed has a trajectory that stands still; its APE and APE-R would
        measure only the ground truth's motion, not the method. ``pairs`` and ``failures`` stay.
        """
        if not self.solved_none:
            return self
        return ResultRow(self.method, self.pairs, self.failures, {}, self.seconds)

    def subset(self, metrics: Iterable[Metric]) -> dict[str, float | None]:
        """``{key: value}`` of the given metrics."""
        return {m.key: self.values[m.key] for m in metrics}

    def to_json(self) -> dict[str, Any]:
        """The row as ``metrics.json`` holds it: ``method``, each metric key, the counts, ``seconds``."""
        counts = {k: getattr(self, k) for k in COUNTS}
        return {"method": self.method, **self.values, **counts, "seconds": self.seconds}

    @classmethod
    def from_json(cls, rec: Mapping[str, Any], where: str = "metrics.json") -> ResultRow:
        """A row from its :meth:`to_json` form (a metric missing from an older file reads as None).

        Raises:
            DatasetError: naming ``where``: no method, counts that are not integers, or a metric
                that is not a number.
        """
        if not isinstance(rec, Mapping) or not isinstance(rec.get("method"), str):
            raise DatasetError(f"{where}: a table row needs a 'method' string, got {rec!r}")
        counts = {k: rec.get(k) for k in COUNTS}
        for k, v in counts.items():
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise DatasetError(f"{where}: row {rec['method']!r}: {k!r} must be an integer >= 0, got {v!r}")
        values = {}
        for m in METRICS:
            v = rec.get(m.key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise DatasetError(f"{where}: row {rec['method']!r}: {m.key!r} must be a number or null, got {v!r}")
            values[m.key] = v
        seconds = rec.get("seconds")
        if seconds is not None and not isinstance(seconds, (int, float)):
            raise DatasetError(f"{where}: row {rec['method']!r}: 'seconds' must be a number or null, got {seconds!r}")
        return cls(rec["method"], counts["pairs"], counts["failures"], values, seconds)


def fmt_value(v: float | int | None, spec: str = ".4f") -> str:
    """A table cell: ``-`` for None or NaN, an integer as it is, a float formatted by ``spec``."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, int):
        return str(v)
    return format(v, spec)


def summary_markdown(
    rows: Sequence[ResultRow], spec: str = ".4f", failures_header: str = "failures", label: str = "row"
) -> list[str]:
    """A Markdown table of the :data:`SUMMARY` metrics of ``rows`` and ``failures / pairs``.

    Args:
        rows: the rows, in order.
        spec: format of a metric value (:func:`fmt_value`).
        failures_header: the header of the last column.
        label: the header of the first column (the method).

    Returns:
        The table's lines (header, rule, one line per row).
    """
    head = [label, *[m.header for m in SUMMARY], failures_header]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r.method, *[fmt_value(r.values[m.key], spec) for m in SUMMARY], f"{r.failures} / {r.pairs}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def write_metrics_json(path: str | Path, rows: Sequence[ResultRow], **sections: Any) -> Path:
    """Write ``{"table": [rows], **sections}`` to ``path`` atomically (the one serializer of rows).

    Args:
        path: the JSON file (a notebook's ``metrics.json``, a table's ``.json``).
        rows: the table rows (:meth:`ResultRow.to_json`).
        sections: the file's other top-level entries, JSON-able.
    """
    path = Path(path)
    atomic_save_json(path, {"table": [r.to_json() for r in rows], **sections})
    return path


def read_metrics_json(path: str | Path) -> tuple[list[ResultRow], dict[str, Any]]:
    """The rows of a JSON file written by :func:`write_metrics_json`, and its other entries.

    Raises:
        DatasetError: naming the file: missing, not JSON, no ``"table"`` list or a bad row.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: not found (the notebook that writes it has not run)") from None
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: cannot read it as JSON ({e})") from e
    if not isinstance(data, dict) or not isinstance(data.get("table"), list):
        raise DatasetError(f"{path}: expected a JSON object with a 'table' list of rows")
    rows = [ResultRow.from_json(rec, f"{path}, row {k}") for k, rec in enumerate(data["table"])]
    return rows, {k: v for k, v in data.items() if k != "table"}
