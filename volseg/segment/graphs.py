"""The graphs the segmentation stages share: Ω's 6-neighbour grid graph and the points'
k-nearest-neighbour graph (both as edge lists ``(rows, cols)``), and the renumbering of labels by
region size that every stage ends with.
"""

from __future__ import annotations

import numpy as np

__all__ = ["grid_graph", "knn_graph"]


def grid_graph(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges ``(rows, cols)`` between 6-neighbouring nodes of ``mask``, nodes numbered in C order."""
    index = np.full(mask.shape, -1, dtype=np.int64)
    index[mask] = np.arange(int(np.count_nonzero(mask)))
    rows, cols = [], []
    for a in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[a], hi[a] = slice(0, -1), slice(1, None)
        i, j = index[tuple(lo)].ravel(), index[tuple(hi)].ravel()
        both = (i >= 0) & (j >= 0)
        rows.append(i[both])
        cols.append(j[both])
    return np.concatenate(rows), np.concatenate(cols)


def knn_graph(points: np.ndarray, k: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Edges ``(rows, cols)`` of the k-nearest-neighbour graph of ``points`` (each point to its k nearest)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    n = pts.shape[0]
    kk = min(k + 1, n)
    _, nb = cKDTree(pts).query(pts, k=kk)
    nb = nb.reshape(n, kk)
    rows = np.repeat(np.arange(n, dtype=np.int64), kk - 1)
    cols = nb[:, 1:].reshape(-1).astype(np.int64)
    return rows, cols


def _renumber(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Labels 0..R−1 by decreasing node count (ties: lower old code first); empty regions dropped."""
    counts = np.bincount(labels)
    present = np.flatnonzero(counts)
    order = present[np.lexsort((present, -counts[present]))]
    remap = np.full(counts.size, -1, dtype=np.int64)
    remap[order] = np.arange(order.size)
    return remap[labels].astype(np.int32), order
