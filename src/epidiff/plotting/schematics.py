"""Schematics for the paper's figures that carry no data: block diagram and noise illustration."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch


def plot_block_diagram() -> plt.Figure:
    """The pipeline of paper Sec. IV as boxes and arrows (the paper's block-diagram figure)."""
    fig, ax = plt.subplots(figsize=(15, 3.8))
    boxes = [
        ("Stereo pair\n$I_t$, $I_{t+1}$", "#dddddd"),
        ("Sparse Epipolar\nMatcher\n(ResNet-34, Sinkhorn,\npatch projection)", "#cfe2f3"),
        ("DDPM keypoint\nrealignment\n(transformer denoiser)", "#d9ead3"),
        ("Steiner graph\n(MST ∪ kNN on\nSGBM-lifted 3-D)", "#fff2cc"),
        ("Graph Propagation\nTransformer\n(M = 5 weightings)", "#fce5cd"),
        ("Weighted diff. SVD\n(8-point, essential\nmanifold, chirality)", "#f4cccc"),
        ("$T_{rel}$ → trajectory\n$T_{abs}(k) = T_{abs}(k-1)\\,T_{rel}(k)$", "#dddddd"),
    ]
    w, h, gap = 1.8, 1.5, 0.35
    for k, (text, color) in enumerate(boxes):
        x = k * (w + gap)
        ax.add_patch(FancyBboxPatch((x, 0), w, h, boxstyle="round,pad=0.05", fc=color, ec="k", lw=1))
        ax.text(x + w / 2, h / 2, text, ha="center", va="center", fontsize=8)
        if k:
            ax.add_patch(
                FancyArrowPatch((x - gap + 0.03, h / 2), (x - 0.03, h / 2), arrowstyle="-|>", mutation_scale=14, lw=1.2)
            )
    for k, lab in (
        (1, "Stage 1\n$F_1 = L_{samp}$"),
        (2, "Stage 2\n$F_2 = w_1L_{samp}+w_2L_{ddpm}+w_3L_{rec}$"),
        (4, "Stage 3\n$F_3 = w_1L_{align}+w_2L_{epi}+w_3L_{svd}$"),
    ):
        ax.text(
            k * (w + gap) + w / 2 + (w + gap) / 2 * (k == 4), -0.2, lab, ha="center", va="top", fontsize=8, color="0.25"
        )
    ax.set_xlim(-0.2, len(boxes) * (w + gap))
    ax.set_ylim(-0.9, h + 0.2)
    ax.axis("off")
    ax.set_title("EpiDiffVO pipeline (schematic of the paper's block diagram)")
    return fig


def plot_noise_illustration(seed: int = 0) -> plt.Figure:
    """Paper Sec. III-B: projection, matching and calibration noise push correspondences off the
    epipolar line; their mixture is approximated by an isotropic Gaussian (schematic)."""
    rng = np.random.default_rng(seed)
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.8))
    x = np.linspace(-1, 1, 50)
    line = 0.4 * x
    pts = np.c_[x[::5], line[::5]]
    comps = {
        "projection $\\epsilon^{proj}\\sim N(0,\\sigma_p^2 I)$": rng.normal(0, 0.05, (len(pts), 2)),
        "matching $\\sigma_m^2(d) = \\alpha d + \\beta$": rng.normal(0, 1, (len(pts), 2))
        * (0.02 + 0.08 * np.linspace(0, 1, len(pts)))[:, None],
        "calibration $x(k_1'r^2+k_2'r^4) - x(k_1r^2+k_2r^4)$": 0.3 * pts * (np.sum(pts**2, 1, keepdims=True)),
    }
    for a, (title, eps) in zip(ax, comps.items()):
        a.plot(x, line, "g-", lw=1.5, label="epipolar line")
        noisy = pts + eps
        a.plot(pts[:, 0], pts[:, 1], "ko", ms=4, label="ideal $x$")
        a.plot(noisy[:, 0], noisy[:, 1], "r.", ms=8, label="observed $\\tilde x$")
        for p, q in zip(pts, noisy):
            a.plot([p[0], q[0]], [p[1], q[1]], "r-", lw=0.6)
        a.set_title(title, fontsize=9)
        a.set_aspect("equal")
        a.set_xticks([])
        a.set_yticks([])
    ax[0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Noise affecting epipolar alignment (schematic of the paper's noise figure)")
    fig.tight_layout()
    return fig
