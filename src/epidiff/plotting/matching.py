"""Sparse-matching figure (paper "Result Plots (a)") and training loss curves (notebook 02)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from ..geometry.epipolar import sampson_distance  # noqa: E402

__all__ = ["plot_sparse_matches", "plot_loss_curves"]


def _grey_rgb(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"image: expected (H, W) or (H, W, 3), got shape {a.shape}")
    return a


def plot_sparse_matches(
    img0: np.ndarray,
    img1: np.ndarray,
    x0: np.ndarray,
    x1: np.ndarray,
    F_gt: np.ndarray,
    title: str = "",
    max_lines: int = 300,
    vmin_px2: float = 1e-2,
    vmax_px2: float = 1e2,
    seed: int = 0,
    layout: str = "horizontal",
) -> plt.Figure:
    """Matches of a pair drawn as lines between the two images, coloured by GT-F Sampson.

    Colour is the ground-truth-F Sampson distance ``d(x0, x1)`` (paper's ``d_S``) on a log scale
    from ``vmin_px2`` to ``vmax_px2`` (green = small, red = large); the title gives the median.

    Args:
        img0, img1: images i and j, uint8 ``(H, W)`` or ``(H, W, 3)``, ORIGINAL resolution.
        x0, x1: ``(N, 2)`` matches in ORIGINAL pixels of image i and image j.
        F_gt: ``(3, 3)`` ground-truth fundamental matrix, ``x1^T F x0 = 0``.
        title: figure title (the median Sampson and N are appended).
        max_lines: draw at most this many matches (a seeded random subset; all are counted).
        vmin_px2, vmax_px2: colour range in px^2.
        seed: seed of the subset.
        layout: ``"horizontal"`` (image j right of image i) or ``"vertical"`` (below it).

    Returns:
        The Figure.
    """
    if layout not in ("horizontal", "vertical"):
        raise ValueError(f"layout: expected 'horizontal' or 'vertical', got {layout!r}")
    x0 = np.asarray(x0, float).reshape(-1, 2)
    x1 = np.asarray(x1, float).reshape(-1, 2)
    if x0.shape != x1.shape:
        raise ValueError(f"x0 {x0.shape} and x1 {x1.shape} must have the same (N, 2) shape")
    a, b = _grey_rgb(img0), _grey_rgb(img1)
    h0, w0 = a.shape[:2]
    h1, w1 = b.shape[:2]
    gap = max(4, min(h0, w0) // 40)
    if layout == "vertical":
        canvas = np.full((h0 + gap + h1, max(w0, w1), 3), 255, a.dtype)
        canvas[:h0, :w0], canvas[h0 + gap :, :w1] = a, b
        off = np.array([0.0, h0 + gap])
        figsize = (11, 11 * canvas.shape[0] / canvas.shape[1] + 0.8)
    else:
        canvas = np.full((max(h0, h1), w0 + gap + w1, 3), 255, a.dtype)
        canvas[:h0, :w0], canvas[:h1, w0 + gap :] = a, b
        off = np.array([w0 + gap, 0.0])
        figsize = (14, 14 * canvas.shape[0] / canvas.shape[1] + 1.0)
    d = sampson_distance(x0, x1, np.asarray(F_gt, float)) if len(x0) else np.zeros(0)
    fig, ax = plt.subplots(figsize=figsize)
    ax.imshow(canvas, cmap="gray")
    norm = LogNorm(vmin=vmin_px2, vmax=vmax_px2)
    cmap = plt.get_cmap("RdYlGn_r")
    if len(x0):
        keep = np.arange(len(x0))
        if len(keep) > max_lines:
            keep = np.sort(np.random.default_rng(seed).choice(len(keep), max_lines, replace=False))
        seg = np.stack([x0[keep], x1[keep] + off], axis=1)
        dc = np.clip(d[keep], vmin_px2, vmax_px2)
        lc = LineCollection(seg, colors=cmap(norm(dc)), linewidths=0.6, alpha=0.8)
        ax.add_collection(lc)
        ax.scatter(seg[:, 0, 0], seg[:, 0, 1], s=4, c=cmap(norm(dc)))
        ax.scatter(seg[:, 1, 0], seg[:, 1, 1], s=4, c=cmap(norm(dc)))
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    if layout == "horizontal":
        fig.colorbar(
            sm, ax=ax, orientation="horizontal", fraction=0.06, pad=0.03, shrink=0.4, label="GT-F Sampson (px$^2$)"
        )
    else:
        fig.colorbar(sm, ax=ax, fraction=0.025, pad=0.01, shrink=0.6, label="GT-F Sampson (px$^2$)")
    med = float(np.median(d)) if len(d) else float("nan")
    ax.set_title(f"{title}{' - ' if title else ''}{len(x0)} matches, median GT-F Sampson {med:.3g} px$^2$")
    ax.set_axis_off()
    return fig


def plot_loss_curves(
    history: Sequence[Mapping[str, float]], keys: Sequence[str] = ("total",), title: str = ""
) -> plt.Figure:
    """Training and validation loss per epoch (``train_<key>`` / ``val_<key>`` of the history).

    Args:
        history: :attr:`epidiff.train.TrainResult.history` (one dict per epoch with ``epoch``).
        keys: loss keys; one panel each.
        title: figure title.

    Returns:
        The Figure (log y axis when every value is positive).
    """
    if not history:
        raise ValueError("history: no epoch to plot")
    ep = [int(r["epoch"]) for r in history]
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.6), squeeze=False)
    for ax, k in zip(axes[0], keys):
        for split, style in (("train", "o-"), ("val", "s--")):
            col = f"{split}_{k}"
            if col in history[0]:
                ax.plot(ep, [r[col] for r in history], style, label=split)
        vals = [r[c] for r in history for c in (f"train_{k}", f"val_{k}") if c in r]
        if vals and min(vals) > 0:
            ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel(k)
        ax.grid(alpha=0.3)
        ax.legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
