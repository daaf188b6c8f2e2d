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
