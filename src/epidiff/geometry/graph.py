"""Steiner graph over lifted 3-D points and kNN proximity graphs (paper Sec. III "Steiner Graph
Construction": ``E = E_mst U E_knn``; the paper's Sec. III).

Edges are undirected, returned once as ``(i, j)`` with ``i < j``, int64, sorted
lexicographically. No Python loops over points or edges.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import minimum_spanning_tree
from scipy.spatial import Delaunay, QhullError, cKDTree

from ..errors import ConfigError


def _check_points(fn: str, x: np.ndarray, dim: int | None) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or (dim is not None and x.shape[1] != dim):
        want = f"(N, {dim})" if dim is not None else "(N, D)"
        raise ConfigError(f"{fn}: points must have shape {want}, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ConfigError(f"{fn}: points contain NaN/inf; drop invalid points (e.g. lift_keypoints' valid) first")
    return x


def _unique_undirected(i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    """``(E, 2)`` unique ``(min, max)`` pairs without self loops, sorted."""
    a, b = np.minimum(i, j).astype(np.int64), np.maximum(i, j).astype(np.int64)
    keep = a != b
    key = np.unique(a[keep] * n + b[keep])
    return np.stack([key // n, key % n], 1) if key.size else np.zeros((0, 2), np.int64)


def _knn_pairs(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Directed pairs ``(i, j)``: ``j`` among the ``k`` nearest other points of ``i``."""
    n = len(x)
    k = min(k, n - 1)
    if k <= 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    _, idx = cKDTree(x).query(x, k=k + 1)
    idx = idx.reshape(n, k + 1)
    self_hit = idx == np.arange(n)[:, None]
    # Stable sort puts the non-self neighbours first, in distance order; with duplicate points the
    # query may not return i itself first (or at all), so removing column 0 would be wrong.
    order = np.argsort(self_hit, axis=1, kind="stable")
    nbr = np.take_along_axis(idx, order, axis=1)[:, :k]
    return np.repeat(np.arange(n), k), nbr.reshape(-1)


def knn_graph(x: np.ndarray, k: int) -> np.ndarray:
    """Undirected kNN graph: ``(i, j)`` whenever ``j`` is one of the ``k`` nearest of ``i`` or vice versa.

    Args:
        x: ``(N, D)`` points (3-D points in metres, or 2-D keypoints in px).
        k: neighbours per point (clipped to ``N - 1``); every node gets degree ``>= min(k, N-1)``.

    Returns:
        ``(E, 2)`` int64 edges, ``i < j``, unique.
    """
    x = _check_points("knn_graph", x, None)
    if int(k) != k or k < 0:
        raise ConfigError(f"knn_graph: k must be a non-negative integer, got {k}")
    i, j = _knn_pairs(x, int(k))
    return _unique_undirected(i, j, len(x))


def _mst_over_pairs(P: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum spanning forest of the candidate edges ``(a, b)`` (unique, ``a < b``)."""
    n = len(P)
    length = np.linalg.norm(P[a] - P[b], axis=1)
    # scipy reads a stored 0 as "no edge": coincident points get the smallest positive float64
    # instead, which cannot change which tree is minimal. The graph is built as a sparse
    # matrix on purpose: for a dense array scipy uses ``np.ma.masked_values(D, 0)``, which also
    # drops every |d| <= 1e-8 (isclose's atol), so near-duplicate points would lose their edges.
    w = np.where(length > 0, length, np.finfo(np.float64).tiny)
    T = minimum_spanning_tree(coo_matrix((w, (a, b)), shape=(n, n)).tocsr()).tocoo()
    i, j = np.minimum(T.row, T.col).astype(np.int64), np.maximum(T.row, T.col).astype(np.int64)
    order = np.lexsort((j, i))
    edges = np.stack([i[order], j[order]], 1)
    return edges, np.linalg.norm(P[edges[:, 0]] - P[edges[:, 1]], axis=1)


def mst_edges(P: np.ndarray, method: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Euclidean minimum spanning tree (paper ``E_mst``) with ``scipy.sparse.csgraph``.

    ``"dense"`` runs the MST over all ``N (N - 1) / 2`` pairs (O(N^2) memory). ``"auto"`` runs
    it over the edges of the Delaunay triangulation (``scipy.spatial.Delaunay``), which contain
    a Euclidean MST in any dimension, so the result is the same tree at O(N log N) cost; when
    qhull fails or leaves points out (duplicates, coplanar sets, N < D + 2) it falls back to
    ``"dense"``.

    Args:
        P: ``(N, D)`` finite points.
        method: ``"auto"`` or ``"dense"``.

    Returns:
        ``edges (N-1, 2)`` int64 with ``i < j``, sorted, and their Euclidean lengths ``(N-1,)``.
    """
    P = _check_points("mst_edges", P, None)
    if method not in ("auto", "dense"):
        raise ConfigError(f"mst_edges: method must be 'auto' or 'dense', got {method!r}")
    n, dim = P.shape
    if n < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    if method == "auto" and n >= dim + 2 and dim >= 2:
        try:
            simplices = Delaunay(P).simplices  # (M, D + 1)
        except QhullError:
            simplices = None
        if simplices is not None:
            c0, c1 = np.triu_indices(dim + 1, 1)
            pairs = _unique_undirected(simplices[:, c0].ravel(), simplices[:, c1].ravel(), n)
            edges, length = _mst_over_pairs(P, pairs[:, 0], pairs[:, 1])
            if len(edges) == n - 1:
                return edges, length
    a, b = np.triu_indices(n, 1)
    return _mst_over_pairs(P, a.astype(np.int64), b.astype(np.int64))


def steiner_graph(P: np.ndarray, k: int, mst_method: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Steiner graph ``E = E_mst U E_knn`` over lifted 3-D points (paper Sec. III).

    Args:
        P: ``(N, 3)`` 3-D points in the camera frame (metres), all finite.
        k: kNN neighbours per point (``0``: MST only).
        mst_method: see :func:`mst_edges`.

    Returns:
        ``edges (E, 2)`` int64, undirected, unique, ``i < j``; ``is_mst (E,)`` bool marking the
        ``N - 1`` edges of the spanning tree.
    """
    P = _check_points("steiner_graph", P, 3)
    if int(k) != k or k < 0:
        raise ConfigError(f"steiner_graph: k must be a non-negative integer, got {k}")
    n = len(P)
    mst, _ = mst_edges(P, mst_method)
    i, j = _knn_pairs(P, int(k))
    edges = _unique_undirected(np.concatenate([mst[:, 0], i]), np.concatenate([mst[:, 1], j]), max(n, 1))
    is_mst = np.isin(edges[:, 0] * n + edges[:, 1], mst[:, 0] * n + mst[:, 1])
    return edges, is_mst


def edges_to_mask(edges: np.ndarray | torch.Tensor, N: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Attention mask of a graph: ``(N, N)`` bool, symmetric, ``True`` on edges and the diagonal.

    Args:
        edges: ``(E, 2)`` integer node pairs (either direction).
        N: number of nodes.
        device: device of the mask (``None``: the device of ``edges`` if a tensor, else CPU).

    Returns:
        ``(N, N)`` torch.bool mask, ``mask[i, j]`` = "i may attend to j".
    """
    if device is None and isinstance(edges, torch.Tensor):
        device = edges.device
    e = torch.as_tensor(edges, device=device)
    if e.ndim != 2 or e.shape[1] != 2 or (e.numel() and e.is_floating_point()):
        raise ConfigError(f"edges_to_mask: edges must be an integer (E, 2) array, got {tuple(e.shape)} {e.dtype}")
    e = e.long()
    if e.numel() and (int(e.min()) < 0 or int(e.max()) >= N):
        raise ConfigError(
            f"edges_to_mask: edge indices must lie in [0, {N}), got range [{int(e.min())}, {int(e.max())}]"
        )
    mask = torch.eye(N, dtype=torch.bool, device=device)
    mask[e[:, 0], e[:, 1]] = True
    mask[e[:, 1], e[:, 0]] = True
    return mask
