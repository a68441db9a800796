"""Batched graph construction for the Graph Propagation Transformer (paper Sec. III "Steiner Graph
Construction"; the paper's Sec. III): dense boolean attention masks over padded correspondence sets.

Two graphs per correspondence set (nodes = correspondences, in their padded order):

- the **3-D Steiner graph** ``E = E_mst U E_knn`` over the lifted points ``P_i = z_i K^-1 x0_i``
  of image i (:func:`epidiff.geometry.graph.steiner_graph`, scipy MST over Euclidean
  distances union kNN);
- the **2-D proximity graph**: kNN over the image-i keypoints ``x0`` (pixels).

Invalid depth: a correspondence whose lifted point is unknown (``valid = False``: no stereo
disparity, outside the depth map) cannot be placed in 3-D. It is kept as a node of the 3-D
graph but connected there by its 2-D kNN edges only (the edges of the 2-D proximity graph
incident to it), so it still exchanges messages with its image neighbours; the MST and the
3-D kNN run over the valid points alone. With fewer than two valid points the 3-D graph is
the 2-D graph.

Masks are ``(B, N, N)`` bool, symmetric, ``mask[b, i, j]`` = "node i may attend to node j",
with self loops on every node (also padding, so no attention row is empty); padded nodes have
no other edge. The per-sample scipy MST is the only Python loop (over samples, never over
edges); the 2-D kNN also has a batched torch version (:func:`knn_mask_torch`) for the device,
whose distances are float64 with autocast off (a neighbour order from reduced-precision
distances would depend on the training's precision).
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import ConfigError
from ..geometry.graph import knn_graph, steiner_graph
from ..geometry.precision import exact_geometry

__all__ = ["sample_graph_masks", "batch_graph_masks", "knn_mask_torch", "pad_masks"]


def _check_k(name: str, k: int) -> int:
    if isinstance(k, bool) or int(k) != k or k < 0:
        raise ConfigError(f"{name}: expected an integer >= 0, got {k!r}")
    return int(k)


def sample_graph_masks(
    x0: np.ndarray, P: np.ndarray, valid: np.ndarray, k3d: int, k2d: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3-D Steiner and 2-D kNN masks of one (unpadded) correspondence set.

    Args:
        x0: ``(N, 2)`` keypoints of image i, pixels.
        P: ``(N, 3)`` lifted points in camera i (metres); rows with ``valid = False`` are ignored
            (may be NaN or zero).
        valid: ``(N,)`` bool, depth known.
        k3d: kNN neighbours of the Steiner graph (``0``: MST only).
        k2d: neighbours of the 2-D proximity graph.

    Returns:
        ``mask3d (N, N)`` bool, ``mask2d (N, N)`` bool (both with self loops) and
        ``mst (N, N)`` bool marking the MST edges of the 3-D graph (for figures).
    """
    x0 = np.asarray(x0, np.float64)
    P = np.asarray(P, np.float64)
    valid = np.asarray(valid, bool)
    n = len(x0)
    if x0.shape != (n, 2) or P.shape != (n, 3) or valid.shape != (n,):
        raise ConfigError(
            f"sample_graph_masks: expected x0 (N, 2), P (N, 3), valid (N,), got {x0.shape}, {P.shape}, {valid.shape}"
        )
    k3d, k2d = _check_k("k3d", k3d), _check_k("k2d", k2d)
    valid = valid & np.isfinite(P).all(1)
    eye = np.eye(n, dtype=bool)
    m2 = eye.copy()
    if n > 1:
        e2 = knn_graph(x0, k2d)
        m2[e2[:, 0], e2[:, 1]] = True
        m2[e2[:, 1], e2[:, 0]] = True
    m3, mst = eye.copy(), np.zeros((n, n), bool)
    idx = np.flatnonzero(valid)
    if len(idx) >= 2:
        e3, is_mst = steiner_graph(P[idx], k3d)
        a, b = idx[e3[:, 0]], idx[e3[:, 1]]
        m3[a, b] = m3[b, a] = True
        mst[a[is_mst], b[is_mst]] = mst[b[is_mst], a[is_mst]] = True
    # invalid-depth nodes: their 2-D kNN edges (rows and columns), nothing else
    inv = ~valid if len(idx) >= 2 else np.ones(n, bool)
    m3[inv] |= m2[inv]
    m3[:, inv] |= m2[:, inv]
    return m3, m2, mst


def pad_masks(masks: list[np.ndarray | torch.Tensor], n: int) -> torch.Tensor:
    """Stack ``(N_b, N_b)`` masks into ``(B, n, n)`` bool, padded nodes with self loops only."""
    out = torch.eye(n, dtype=torch.bool).repeat(len(masks), 1, 1)
    for b, m in enumerate(masks):
        k = m.shape[0]
        if k > n:
            raise ConfigError(f"pad_masks: a mask has {k} nodes, more than n = {n}")
        out[b, :k, :k] = torch.as_tensor(m, dtype=torch.bool)
    return out


def batch_graph_masks(
    x0: torch.Tensor | np.ndarray,
    P: torch.Tensor | np.ndarray,
    valid: torch.Tensor | np.ndarray,
    mask: torch.Tensor | np.ndarray,
    k3d: int,
    k2d: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Masks of a padded batch (CPU; scipy MST per sample).

    Args:
        x0: ``(B, N, 2)`` keypoints of image i, pixels (padding arbitrary).
        P: ``(B, N, 3)`` lifted points (metres).
        valid: ``(B, N)`` bool depth known.
        mask: ``(B, N)`` bool, True for real correspondences.
        k3d, k2d: see :func:`sample_graph_masks`.

    Returns:
        ``mask3d, mask2d``: ``(B, N, N)`` bool on the device of ``x0`` (CPU for numpy input).
    """
    dev = x0.device if isinstance(x0, torch.Tensor) else torch.device("cpu")
    t = [np.asarray(v.detach().cpu() if isinstance(v, torch.Tensor) else v) for v in (x0, P, valid, mask)]
    x0n, Pn, vn, mn = t
    if x0n.ndim != 3 or x0n.shape[-1] != 2:
        raise ConfigError(f"batch_graph_masks: x0 must be (B, N, 2), got {x0n.shape}")
    B, N = x0n.shape[:2]
    if Pn.shape != (B, N, 3) or vn.shape != (B, N) or mn.shape != (B, N):
        raise ConfigError(
            f"batch_graph_masks: expected P (B, N, 3), valid and mask (B, N) for "
            f"(B, N) = {(B, N)}, got {Pn.shape}, {vn.shape}, {mn.shape}"
        )
    m3s, m2s = [], []
    for b in range(B):
        keep = np.flatnonzero(mn[b].astype(bool))
        m3, m2, _ = sample_graph_masks(x0n[b, keep], Pn[b, keep], vn[b, keep].astype(bool), k3d, k2d)
        full3, full2 = np.eye(N, dtype=bool), np.eye(N, dtype=bool)
        full3[np.ix_(keep, keep)] = m3
        full2[np.ix_(keep, keep)] = m2
        m3s.append(full3)
        m2s.append(full2)
    return pad_masks(m3s, N).to(dev), pad_masks(m2s, N).to(dev)


@exact_geometry()
def knn_mask_torch(x: torch.Tensor, mask: torch.Tensor, k: int) -> torch.Tensor:
    """Batched symmetric kNN mask on the tensors' device (no scipy): ``(B, N, D)`` -> ``(B, N, N)``.

    Same graph as :func:`epidiff.geometry.graph.knn_graph` per sample (up to ties): ``(i, j)``
    when ``j`` is among the ``k`` nearest real nodes of ``i`` or vice versa; self loops on all.

    Args:
        x: ``(B, N, D)`` points.
        mask: ``(B, N)`` bool real nodes.
        k: neighbours (clipped to the number of real nodes minus one).
    """
    k = _check_k("k", k)
    if x.ndim != 3 or mask.shape != x.shape[:2]:
        raise ConfigError(
            f"knn_mask_torch: expected x (B, N, D) and mask (B, N), got {tuple(x.shape)}, {tuple(mask.shape)}"
        )
    B, N, _ = x.shape
    eye = torch.eye(N, dtype=torch.bool, device=x.device).expand(B, N, N)
    kk = min(k, N - 1)
    if kk <= 0:
        return eye.clone()
    d = torch.cdist(x.double(), x.double())
    pair = mask[:, :, None] & mask[:, None, :]
    d = d.masked_fill(~pair | eye, float("inf"))
    val, idx = d.topk(kk, dim=-1, largest=False)
    m = torch.zeros(B, N, N, dtype=torch.bool, device=x.device)
    m.scatter_(-1, idx, torch.isfinite(val))
    return m | m.transpose(-1, -2) | eye
