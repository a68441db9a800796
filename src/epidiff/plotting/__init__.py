"""Figures of the suite (matplotlib, Agg-safe). Each function returns the Figure it drew."""

from .figures import plot_data_check, plot_per_pair_errors, plot_trajectories, save_figure

__all__ = ["plot_data_check", "plot_per_pair_errors", "plot_trajectories", "save_figure"]
