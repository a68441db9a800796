"""Packaged data: the paper's tables and figure values (transcribed from its LaTeX source)."""

from pathlib import Path

RESOURCES = Path(__file__).resolve().parent
PAPER_TABLES_CSV = RESOURCES / "paper_tables.csv"
PAPER_FIG_SAMPSON_CSV = RESOURCES / "paper_fig_sampson_per_frame.csv"
