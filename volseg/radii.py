"""Radius of every point: the mean distance to its neighbours (paper §3.1).

The paper takes the Voronoi neighbours of each point (Voro++).  Voronoi neighbours
are exactly Delaunay neighbours, which scipy gives through Qhull.  Two corrections
make the rule usable on surface samples (``../shared/docs/algorithm.md``, pitfalls
1 and 2):

* **Long edges.**  For a hollow surface the Delaunay tetrahedra fill the empty
  inside, so a point's Delaunay neighbours include points across the object; their
  distances measure the object, not the sampling.  Rule: an edge (i, j) counts
  for point i only if ``|x_i - x_j| <= long_edge_factor * s_i``, where ``s_i`` is
  the median distance from i to its 6 nearest neighbours (k-d tree).  The nearest
  neighbour always passes, so every point keeps at least one edge.
* **Degenerate input.**  Exactly co-spherical or co-planar samples (a Fibonacci
  sphere, a scanned plane) make Qhull slow and the tessellation degenerate; we
  run Qhull with ``QJ`` (joggle), which perturbs the input far below the spacing
  and always returns a simplicial tessellation.

``radii='knn'`` is the faster alternative for very large clouds: the mean distance
to the ``knn`` nearest neighbours.  ``benchmarks/bench_eigen.py`` measures the
difference.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from .errors import DegenerateInput
from .params import DensityParams

log = logging.getLogger(__name__)

_LOCAL_SCALE_NEIGHBOURS = 6
#: Points whose neighbourhood covariances :func:`surface_scatter` takes at a time (bounded memory).
_SCATTER_CHUNK = 65536
#: Points :func:`surface_scatter` takes its median over on a larger cloud (bounded time; the
#: median of 20,000 is within about 0.005 of the whole cloud's).
_SCATTER_SAMPLE = 20000


def delaunay_edges(points: np.ndarray) -> np.ndarray:
    """Unique edges (E, 2) of the Delaunay tetrahedralisation, ``i < j``.

    Qhull runs with ``QJ`` so co-spherical and co-planar input cannot stall it or
    produce a degenerate tessellation.
    """
    try:
        tri = Delaunay(points, qhull_options="QJ Qbb Qc")
    except Exception as exc:  # QhullError: input too degenerate even for joggle
        raise DegenerateInput(f"Delaunay tessellation failed: {exc}".splitlines()[0]) from exc
    s = tri.simplices
    pairs = np.concatenate([s[:, [a, b]] for a in range(4) for b in range(a + 1, 4)])
    pairs.sort(axis=1)
    n = np.int64(points.shape[0])
    key = np.unique(pairs[:, 0].astype(np.int64) * n + pairs[:, 1])
    return np.stack([key // n, key % n], axis=1)


def local_scale(points: np.ndarray, tree: cKDTree | None = None) -> np.ndarray:
    """Median distance from every point to its 6 nearest neighbours."""
    tree = tree or cKDTree(points)
    k = min(_LOCAL_SCALE_NEIGHBOURS, points.shape[0] - 1)
    d, _ = tree.query(points, k=k + 1)
    return np.median(d[:, 1:], axis=1)


def delaunay_radii(points: np.ndarray, long_edge_factor: float = 2.0) -> np.ndarray:
    """Mean length of each point's Delaunay edges, long edges dropped (see module doc).

    Parameters
    ----------
    points : (N, 3) float64
        Distinct points.
    long_edge_factor : float
        An edge counts for point i if it is at most this many times ``s_i``.

    Returns
    -------
    radii : (N,) float64
    """
    n = points.shape[0]
    edges = delaunay_edges(points)
    length = np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1)
    scale = local_scale(points)
    # an edge is seen from both ends; each end applies its own threshold
    ends = np.concatenate([edges[:, 0], edges[:, 1]])
    lens = np.concatenate([length, length])
    keep = lens <= long_edge_factor * scale[ends]
    total = np.bincount(ends[keep], weights=lens[keep], minlength=n)
    count = np.bincount(ends[keep], minlength=n)
    radii = np.empty(n)
    ok = count > 0
    radii[ok] = total[ok] / count[ok]
    if not ok.all():  # cannot happen for a nearest neighbour that is a Delaunay neighbour; be safe
        radii[~ok] = scale[~ok]
    log.debug("delaunay radii: %d edges, %.1f%% kept", len(edges), 100.0 * keep.mean())
    return radii


def knn_radii(points: np.ndarray, k: int = 8) -> np.ndarray:
    """Mean distance from every point to its ``k`` nearest neighbours."""
    k = min(k, points.shape[0] - 1)
    d, _ = cKDTree(points).query(points, k=k + 1)
    return d[:, 1:].mean(axis=1)


def point_radii(points: np.ndarray, params: DensityParams = DensityParams()) -> np.ndarray:
    """Radius r_i of every point by the method ``params.radii``."""
    if params.radii == "knn":
        return knn_radii(points, params.knn)
    return delaunay_radii(points, params.long_edge_factor)


def surface_scatter(points: np.ndarray, neighbours: int = 16) -> float:
    """How far the points scatter off a surface, relative to their spacing along it.

    For every point the covariance of its ``neighbours`` nearest points (itself
    included) has eigenvalues λ0 ≤ λ1 ≤ λ2; on a surface λ0 is the spread across
    it and λ1 the spread along it.  The result is the median over the points of
    √(λ0 / λ1): 0 for points on a plane, small for a clean sample of a smooth
    surface (curvature and uneven vertices give 0.00–0.44 on 36 of the 38 PSB meshes;
    the Octopuses' clustered vertices 0.71 and 0.80), about 0.75 for points scattered
    in a ball.  Gaussian noise of half a point
    spacing across the surface gives about 0.5, of one spacing 0.6–0.8 (the PSB
    meshes with 0.5 % and 1 % of their diagonal).  It is scale-free and does not
    depend on the order of the points.  On clouds of more than 20,000 points the
    median is taken over 20,000 of them, evenly spaced in lexicographic order (the
    neighbourhoods are still the whole cloud's), so the cost stays at about a
    k-d tree of the cloud.

    Used by ``open_shell='auto'`` (:class:`~volseg.params.SegmentationParams`): where
    the shell encloses nothing, scattered points mean thin walls the noisy shell
    fills, clean ones an open surface (docs/method.md §6).

    Parameters
    ----------
    points : (N, 3) float64
        Distinct points.
    neighbours : int
        Size of each point's neighbourhood (at most N).

    Returns
    -------
    float
        The median of √(λ0 / λ1); 0 for fewer than 3 points.
    """
    n = points.shape[0]
    k = min(int(neighbours), n)
    if k < 3:
        return 0.0
    queries = points
    if n > _SCATTER_SAMPLE:  # lexicographic order: the same points whatever order they come in
        order = np.lexsort(points.T[::-1])
        queries = points[order[np.linspace(0, n - 1, _SCATTER_SAMPLE).round().astype(np.int64)]]
    _, idx = cKDTree(points).query(queries, k=k)
    m = queries.shape[0]
    scatter = np.empty(m)
    for start in range(0, m, _SCATTER_CHUNK):
        block = points[idx[start:start + _SCATTER_CHUNK]]  # (chunk, k, 3)
        block = block - block.mean(axis=1, keepdims=True)
        lam = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", block, block))
        scatter[start:start + _SCATTER_CHUNK] = np.sqrt(np.clip(lam[:, 0], 0.0, None) / np.maximum(lam[:, 1], 1e-300))
    return float(np.median(scatter))
