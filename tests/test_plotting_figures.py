"""Figures of notebooks 05 / 06: every table row gets its own colour (Tables I / II have 14 rows)."""

from __future__ import annotations

import numpy as np
import matplotlib.pyplot as plt

from epidiff.eval.methods import REFERENCE_ROWS, TABLE_I_ROWS
from epidiff.plotting.figures import plot_per_pair_errors, plot_trajectories


def test_every_row_has_its_own_colour():
    rows = list(TABLE_I_ROWS) + list(REFERENCE_ROWS)
    assert len(rows) > 10  # more than the default colour cycle
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, 2, 3] = np.arange(5)
    fig = plot_trajectories(T, {r: T.copy() for r in rows})
    lines = fig.axes[0].get_lines()
    assert [ln.get_label() for ln in lines] == ["ground truth", *rows]
    colours = {tuple(np.round(plt.matplotlib.colors.to_rgba(ln.get_color()), 6)) for ln in lines}
    assert len(colours) == len(rows) + 1
    per_pair = [
        {"method": r, "i": i, "ok": i != 2, "RRE_deg": 0.1, "RTE_m": 0.2, "Sampson_gt_px2": None if i == 2 else 0.5}
        for r in rows
        for i in range(3)
    ]
    fig2 = plot_per_pair_errors(per_pair)
    curves = [ln for ln in fig2.axes[0].get_lines() if ln.get_linestyle() == "-"]
    assert len({tuple(np.round(plt.matplotlib.colors.to_rgba(ln.get_color()), 6)) for ln in curves}) == len(rows)
    plt.close("all")
