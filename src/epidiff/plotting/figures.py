"""Data-check, per-pair error and trajectory figures."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..data.types import StereoSequence  # noqa: E402
from ..eval.results import RRE, RTE, SAMPSON_GT  # noqa: E402
from ..geometry.graph import steiner_graph  # noqa: E402
from ..geometry.stereo import lift_keypoints  # noqa: E402
from ..io.atomic_files import atomic_write  # noqa: E402


def save_figure(
    fig: plt.Figure, path: str | Path, formats: Sequence[str] = ("png", "pdf"), dpi: int = 130
) -> list[Path]:
    """Save ``fig`` as ``path`` with each suffix in ``formats`` (atomically) and close it."""
    base = Path(path)
    base.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for fmt in formats:
        p = base.with_suffix(f".{fmt}")
        with atomic_write(p, mode="wb") as fh:
            # no creation date in PDF metadata: the same figure gives the same bytes on a rerun
            meta = {"CreationDate": None} if fmt == "pdf" else None
            fig.savefig(fh, format=fmt, dpi=dpi, bbox_inches="tight", metadata=meta)
        out.append(p)
    plt.close(fig)
    return out


def _epiline_segments(lines: np.ndarray, width: int) -> np.ndarray:
    """Endpoints (N, 2, 2) of lines ``a x + b y + c = 0`` across an image of ``width`` pixels."""
    a, b, c = lines[:, 0], lines[:, 1], lines[:, 2]
    b = np.where(np.abs(b) < 1e-12, 1e-12, b)
    xs = np.array([0.0, width - 1.0])
    ys = -(a[:, None] * xs[None] + c[:, None]) / b[:, None]
    return np.stack([np.broadcast_to(xs, ys.shape), ys], axis=-1)


def plot_data_check(
    left: np.ndarray,
    right: np.ndarray,
    depth: np.ndarray | None,
    img_j: np.ndarray,
    x0: np.ndarray,
    x1: np.ndarray,
    F_gt: np.ndarray,
    title: str,
    n_lines: int = 40,
) -> plt.Figure:
    """Stereo pair, depth, and ground-truth epipolar lines (of frame i's matches) over frame j.

    Args:
        left, right: frame i's stereo pair, uint8 (H, W).
        depth: frame i's depth (H, W) in metres, NaN unknown (``None``: panel says so).
        img_j: frame j's left image.
        x0, x1: (N, 2) matches i -> j in pixels.
        F_gt: (3, 3) ground-truth fundamental matrix, ``x1^T F x0 = 0``.
    """
    fig, ax = plt.subplots(2, 2, figsize=(13, 6.5))
    ax[0, 0].imshow(left, cmap="gray")
    ax[0, 0].set_title("left (frame i)")
    ax[0, 1].imshow(right, cmap="gray")
    ax[0, 1].set_title("right (frame i)")
    if depth is not None:
        im = ax[1, 0].imshow(depth, cmap="magma_r", vmin=0, vmax=np.nanpercentile(depth, 95))
        fig.colorbar(im, ax=ax[1, 0], fraction=0.03, label="depth (m)")
        ax[1, 0].set_title(f"depth (valid {np.isfinite(depth).mean():.0%})")
    else:
        ax[1, 0].text(0.5, 0.5, "no depth", ha="center", transform=ax[1, 0].transAxes)
    ax[1, 1].imshow(img_j, cmap="gray")
    rng = np.random.default_rng(0)
    pick = rng.choice(len(x0), size=min(n_lines, len(x0)), replace=False) if len(x0) else np.zeros(0, int)
    if len(pick):
        lines = (F_gt @ np.c_[x0[pick], np.ones(len(pick))].T).T
        for seg in _epiline_segments(lines, img_j.shape[1]):
            ax[1, 1].plot(seg[:, 0], seg[:, 1], "-", lw=0.6, color="lime", alpha=0.8)
        ax[1, 1].plot(x1[pick, 0], x1[pick, 1], "o", ms=3, color="red")
    ax[1, 1].set_xlim(0, img_j.shape[1])
    ax[1, 1].set_ylim(img_j.shape[0], 0)
    ax[1, 1].set_title("frame j: GT epipolar lines of matches (green) and matched points (red)")
    for a in ax.ravel():
        a.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def row_colors(names: Sequence[str]) -> dict[str, tuple]:
    """One distinct colour per table row (tab20: the default 10-colour cycle repeats beyond ten
    rows, and Tables I / II have up to 14)."""
    cmap = plt.get_cmap("tab20")
    return {n: cmap(k % cmap.N) for k, n in enumerate(dict.fromkeys(names))}


def plot_per_pair_errors(
    per_pair: Sequence[Mapping], keys: Sequence[str] = (RRE.key, RTE.key, SAMPSON_GT.key), title: str = ""
) -> plt.Figure:
    """Per-pair error of every row (one panel per metric key; failures marked with x)."""
    methods = list(dict.fromkeys(r["method"] for r in per_pair))
    colors = row_colors(methods)
    fig, ax = plt.subplots(len(keys), 1, figsize=(11, 2.6 * len(keys)), sharex=True, squeeze=False)
    for m in methods:
        rs = [r for r in per_pair if r["method"] == m]
        i = np.array([r["i"] for r in rs])
        for a, k in zip(ax[:, 0], keys):
            v = np.array([np.nan if r[k] is None else r[k] for r in rs], float)
            a.plot(i, v, "-", lw=1, label=m, color=colors[m])
            bad = np.array([not r["ok"] for r in rs])
            if bad.any():
                a.plot(i[bad], np.zeros(bad.sum()), "x", color=colors[m])
    for a, k in zip(ax[:, 0], keys):
        a.set_ylabel(k)
        a.grid(alpha=0.3)
        if k.startswith("Sampson") or k.startswith("RRE"):
            a.set_yscale("log")
    ax[-1, 0].set_xlabel("pair start frame i")
    ax[0, 0].legend(fontsize=7, ncol=2)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_trajectories(T_gt: np.ndarray, trajs: Mapping[str, np.ndarray], title: str = "") -> plt.Figure:
    """(a) X-Z plane (top view, camera frame of the first pose) and (b) 3-D, every row vs GT."""
    fig = plt.figure(figsize=(13, 5.5))
    a2 = fig.add_subplot(1, 2, 1)
    a3 = fig.add_subplot(1, 2, 2, projection="3d")
    colors = row_colors(list(trajs))
    for name, T in [("ground truth", T_gt), *trajs.items()]:
        p = T[:, :3, 3]
        style = dict(lw=2.2, color="k") if name == "ground truth" else dict(lw=1, color=colors[name])
        a2.plot(p[:, 0], p[:, 2], label=name, **style)
        a3.plot(p[:, 0], p[:, 2], -p[:, 1], **style)
    a2.set_xlabel("x (m)")
    a2.set_ylabel("z (m)")
    a2.set_aspect("equal", adjustable="datalim")
    a2.grid(alpha=0.3)
    a2.set_title("(a) X-Z plane")
    a2.legend(fontsize=7)
    a3.set_xlabel("x (m)")
    a3.set_ylabel("z (m)")
    a3.set_zlabel("up = -y (m)")
    a3.set_title("(b) 3-D")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_realigned_keypoints(
    img1: np.ndarray,
    x0: np.ndarray,
    x1: np.ndarray,
    x1_refined: np.ndarray,
    F_gt: np.ndarray,
    title: str = "",
    n: int = 60,
    zoom: int = 4,
) -> plt.Figure:
    """Paper "Result Plots (b)": matched keypoints in image j before (red) and after DDPM
    realignment (cyan) with their ground-truth epipolar lines ``F x0`` (green); the right panel
    zooms into a few keypoints so the sub-pixel moves are visible."""
    fig, ax = plt.subplots(1, 2, figsize=(14, 4.8), gridspec_kw={"width_ratios": [2.2, 1]})
    ax[0].imshow(img1, cmap="gray")
    pick = np.random.default_rng(0).choice(len(x0), size=min(n, len(x0)), replace=False) if len(x0) else []
    lines = (F_gt @ np.c_[x0, np.ones(len(x0))].T).T if len(x0) else np.zeros((0, 3))
    for k in pick:
        seg = _epiline_segments(lines[k : k + 1], img1.shape[1])[0]
        ax[0].plot(seg[:, 0], seg[:, 1], "-", color="lime", lw=0.4, alpha=0.6)
    if len(pick):
        ax[0].plot(x1[pick, 0], x1[pick, 1], "o", ms=3, color="red", label="matched")
        ax[0].plot(x1_refined[pick, 0], x1_refined[pick, 1], "o", ms=3, mfc="none", color="cyan", label="realigned")
        ax[0].legend(fontsize=8, loc="lower right")
    ax[0].set_xlim(0, img1.shape[1])
    ax[0].set_ylim(img1.shape[0], 0)
    ax[0].axis("off")
    ax[0].set_title(title)
    # zoom: the largest moves, each centred, line drawn in local coordinates
    moves = np.linalg.norm(x1_refined - x1, axis=1) if len(x1) else np.zeros(0)
    top = np.argsort(-moves)[:zoom]
    for r, k in enumerate(top):
        c = x1[k]
        a, b, cc = lines[k]
        xs = np.array([-4.0, 4.0])
        ys = -(a * (c[0] + xs) + cc) / (b if abs(b) > 1e-12 else 1e-12) - c[1]
        off = r * 10.0
        ax[1].plot(xs + off, ys, "-", color="green", lw=1)
        ax[1].plot(off, 0, "o", color="red")
        ax[1].plot(x1_refined[k, 0] - c[0] + off, x1_refined[k, 1] - c[1], "o", mfc="none", color="c", ms=9)
    ax[1].set_aspect("equal")
    ax[1].set_ylim(4, -4)
    ax[1].set_title(f"{len(top)} largest moves (px, each centred on its match)")
    ax[1].grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_steiner_graph(
    img: np.ndarray, x: np.ndarray, P: np.ndarray, edges: np.ndarray, is_mst: np.ndarray, title: str = ""
) -> plt.Figure:
    """A Steiner graph over lifted keypoints (paper Sec. III-D): MST edges (orange, thick) and
    kNN edges (blue, thin), (a) on the image and (b) over the 3-D points (camera frame, top view
    x-z and height -y)."""
    fig = plt.figure(figsize=(14, 5))
    a = fig.add_subplot(1, 2, 1)
    a.imshow(img, cmap="gray")
    for mst, style in ((False, dict(color="tab:blue", lw=0.5, alpha=0.6)), (True, dict(color="tab:orange", lw=1.6))):
        for i, j in edges[is_mst == mst]:
            a.plot(x[[i, j], 0], x[[i, j], 1], "-", **style)
    a.plot(x[:, 0], x[:, 1], ".", color="red", ms=3)
    a.plot([], [], "-", color="tab:orange", lw=1.6, label=f"MST ({int(is_mst.sum())} edges)")
    a.plot([], [], "-", color="tab:blue", lw=0.5, label=f"kNN ({int((~is_mst).sum())} edges)")
    a.legend(fontsize=8, loc="lower right")
    a.set_xlim(0, img.shape[1])
    a.set_ylim(img.shape[0], 0)
    a.axis("off")
    a.set_title("(a) on the image")
    b = fig.add_subplot(1, 2, 2, projection="3d")
    for mst, style in ((False, dict(color="tab:blue", lw=0.4, alpha=0.5)), (True, dict(color="tab:orange", lw=1.4))):
        for i, j in edges[is_mst == mst]:
            b.plot(P[[i, j], 0], P[[i, j], 2], -P[[i, j], 1], "-", **style)
    b.scatter(P[:, 0], P[:, 2], -P[:, 1], s=3, c="red")
    b.set_xlabel("x (m)")
    b.set_ylabel("z (m)")
    b.set_zlabel("-y (m)")
    b.set_title("(b) lifted 3-D points")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_pair_steiner_graph(
    seq: StereoSequence,
    depth: Callable[[int], np.ndarray],
    matcher,
    k_knn: int,
    max_depth_m: float,
    i: int = 0,
    j: int = 1,
) -> plt.Figure:
    """:func:`plot_steiner_graph` of the pair ``(i, j)`` of ``seq``: ``matcher``'s keypoints in
    frame ``i`` lifted with its depth, those farther than ``max_depth_m`` (sky, rendered at a
    nominal far depth) left out, joined by their MST and ``k_knn`` nearest neighbours."""
    img0 = seq.load_left(i)
    corr = matcher.match(img0, seq.load_left(j))
    P, valid = lift_keypoints(corr.x0, depth(i), seq.K)
    valid &= P[:, 2] < max_depth_m
    edges, is_mst = steiner_graph(P[valid], k_knn)
    title = f"Steiner graph (MST + {k_knn}-NN) over {int(valid.sum())} lifted keypoints, {seq.name}"
    return plot_steiner_graph(img0, corr.x0[valid], P[valid], edges, is_mst, title=title)
