"""Does concavity help the automatic segmentation?  Two post-processings measured on the 38 PSB models.

    python benchmarks/bench_concavity.py --cache-dir ~/.cache/volseg/evaluate [--jobs 2] [--models 1,34]

Both start from the default automatic segmentation (``volseg evaluate --protocol auto``) on the
cached density and eigen stages, and both need to know which side of the surface is inside, which
the shell Ω alone does not tell: the **solid** here is the grid complement of Ω that the outside
cannot reach (a flood fill from the grid's border), plus the half of the shell nearer to it.
Where the fill finds no inside (Ω not closed: 5 of the 38 models) the labels are left as they are.

* ``merge τ`` — concavity by the volume integral invariant (Pottmann et al. 2007): the fraction
  of a ball of radius ``--radius`` grid spacings around a point that lies in the solid, 0.5 on a
  plane, more in a crease; turned into its rank among the model's points (so that τ means the same
  on thin and thick shapes).  Adjacent regions whose boundary (knn edges between them) has a mean
  rank below τ are merged, least concave first, until none is left.
* ``min-cut h`` — every boundary between two regions is moved to the cheapest cut within ``h``
  knn hops of it (``scipy.sparse.csgraph.maximum_flow``), with capacities 1 / (1 + d/d̄), d the
  angular distance η(1 − n_i·n_j) of the PCA normals (oriented by the solid), η = 1 across a concave
  crease and ``--eta`` across a convex one (Katz & Tal 2003).

Prints the 38-model averages of the five PSB metrics per variant (lower is better) and the
mean K.  The figures are in docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import logging
from multiprocessing import Pool

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.csgraph import breadth_first_order, maximum_flow
from scipy.spatial import cKDTree
from scipy.stats import rankdata

from volseg.evaluate import (
    BenchmarkConfig,
    StageCache,
    _default_psb_dir,
    _mean_metrics,
    _stages,
    face_segmentation,
    load_models,
    score_segmentation,
)
from volseg.metrics import MeshMetricsContext
from volseg.segment import _StageContext, knn_graph, segment_eigenfunctions_many

log = logging.getLogger("bench_concavity")
METRICS = ("CD", "HD", "RI_error", "GCE_facecount", "LCE_facecount")


def solid_of_shell(mask: np.ndarray) -> np.ndarray | None:
    """Inside of the closed shell ``mask`` plus the inner half of the shell; None when nothing is enclosed."""
    comp, _ = ndimage.label(~mask)
    faces = [comp[0], comp[-1], comp[:, 0], comp[:, -1], comp[:, :, 0], comp[:, :, -1]]
    border = np.unique(np.concatenate([f.ravel() for f in faces]))
    outside = np.isin(comp, border[border > 0])
    inside = ~mask & ~outside
    if not inside.any():
        return None
    nearer_inside = ndimage.distance_transform_edt(~inside) < ndimage.distance_transform_edt(~outside)
    return inside | (mask & nearer_inside)


def integral_invariant(points: np.ndarray, grid, solid: np.ndarray, radius: float) -> np.ndarray:
    """Fraction of the ball of ``radius`` grid spacings about each point inside ``solid``."""
    from scipy.signal import fftconvolve

    r = int(np.ceil(radius))
    ax = np.arange(-r, r + 1)
    x, y, z = np.meshgrid(ax, ax, ax, indexing="ij")
    ball = (x * x + y * y + z * z <= radius * radius).astype(np.float64)
    volume = fftconvolve(solid.astype(np.float64), ball / ball.sum(), mode="same")
    ijk = ((points - np.asarray(grid.origin)) / grid.spacing).T
    return ndimage.map_coordinates(volume, ijk, order=1, mode="nearest")


def oriented_normals(points: np.ndarray, grid, solid: np.ndarray, k: int = 12) -> np.ndarray:
    """PCA normals of the k nearest neighbours, turned to point away from the solid."""
    _, nb = cKDTree(points).query(points, k=k + 1)
    centred = points[nb] - points[nb].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
    normals = vecs[:, :, 0]
    smooth = ndimage.gaussian_filter(solid.astype(np.float64), 1.0)
    ijk = ((points - np.asarray(grid.origin)) / grid.spacing).T
    inward = np.stack([ndimage.map_coordinates(np.gradient(smooth, axis=a), ijk, order=1, mode="nearest")
                       for a in range(3)], axis=1)
    sign = np.where(np.einsum("ij,ij->i", normals, inward) > 0, -1.0, 1.0)
    return normals * sign[:, None]


def merge_by_concavity(labels: np.ndarray, rows: np.ndarray, cols: np.ndarray, rank: np.ndarray, tau: float):
    """Merge adjacent regions whose boundary's mean concavity rank is below ``tau`` (least concave first)."""
    lab = labels.copy()
    while True:
        a, b = lab[rows], lab[cols]
        cut = a != b
        if not cut.any():
            return lab
        m = int(lab.max()) + 1
        key = np.minimum(a[cut], b[cut]) * m + np.maximum(a[cut], b[cut])
        pairs, inv = np.unique(key, return_inverse=True)
        count = np.bincount(inv)
        score = np.bincount(inv, weights=0.5 * (rank[rows[cut]] + rank[cols[cut]])) / count
        score[count < 6] = np.inf  # a touch, not a boundary
        j = int(np.argmin(score))
        if score[j] >= tau:
            return lab
        keep, gone = divmod(int(pairs[j]), m)
        lab[lab == gone] = keep


def crease_capacities(points, normals, rows, cols, eta_convex: float) -> np.ndarray:
    d = points[cols] - points[rows]
    cos = np.clip(np.einsum("ij,ij->i", normals[rows], normals[cols]), -1.0, 1.0)
    concave = np.einsum("ij,ij->i", normals[cols] - normals[rows], d) < 0
    dist = np.where(concave, 1.0, eta_convex) * (1.0 - cos)
    return 1.0 / (1.0 + dist / max(float(dist.mean()), 1e-12))


def min_cut_boundaries(labels, rows, cols, capacity, hops: int, scale: int = 1000) -> np.ndarray:
    """Move each two-region boundary to the minimum cut within ``hops`` knn hops of it."""
    lab = labels.copy()
    n = lab.size
    w = sp.coo_matrix((capacity, (rows, cols)), shape=(n, n)).tocsr()
    w = (w + w.T).tocsr()
    adjacency = (w > 0).astype(np.int8)
    a, b = lab[rows], lab[cols]
    cut = a != b
    pairs = sorted(set(zip(np.minimum(a[cut], b[cut]).tolist(), np.maximum(a[cut], b[cut]).tolist())))
    for x, y in pairs:
        pair = np.flatnonzero((lab == x) | (lab == y))
        sub = adjacency[pair][:, pair]
        lp = lab[pair]
        e = sub.tocoo()
        band = np.zeros(pair.size, dtype=bool)
        band[e.row[lp[e.row] != lp[e.col]]] = True
        if band.sum() < 4:
            continue
        for _ in range(hops):
            band |= (sub @ band.astype(np.int8)) > 0
        ring = ((sub @ band.astype(np.int8)) > 0) & ~band
        source, sink = ring & (lp == x), ring & (lp == y)
        if not source.any() or not sink.any():
            continue
        nodes = np.flatnonzero(band | ring)
        local = w[pair[nodes]][:, pair[nodes]].tocoo()
        inner = band[nodes[local.row]] | band[nodes[local.col]]
        cap = np.maximum((local.data[inner] * scale).astype(np.int64), 1)
        s, t = nodes.size, nodes.size + 1
        pos = np.full(pair.size, -1)
        pos[nodes] = np.arange(nodes.size)
        src, snk = pos[np.flatnonzero(source)], pos[np.flatnonzero(sink)]
        big = int(cap.sum()) + 1
        graph = sp.csr_matrix(
            (np.concatenate([cap, np.full(src.size, big), np.full(snk.size, big)]).astype(np.int32),
             (np.concatenate([local.row[inner], np.full(src.size, s), snk]),
              np.concatenate([local.col[inner], src, np.full(snk.size, t)]))),
            shape=(nodes.size + 2,) * 2,
        )
        flow = maximum_flow(graph, s, t).flow
        residual = (graph - flow).tocsr()
        residual.data[residual.data < 0] = 0
        residual.eliminate_zeros()
        reached = np.zeros(nodes.size + 2, dtype=bool)
        reached[breadth_first_order(residual, s, directed=True, return_predecessors=False)] = True
        in_band = pos[np.flatnonzero(band)]
        lab[pair[nodes[in_band]]] = np.where(reached[in_band], x, y)
    return lab


def _one(task) -> dict:
    psb, model_id, cache_dir, taus, hops, radius, eta = task
    model = load_models(psb, [model_id])[0]
    config = BenchmarkConfig()
    points = model.mesh.vertices
    dens, eig, _ = _stages(points, config, StageCache(cache_dir))
    base = segment_eigenfunctions_many(dens, eig, config.segmentation, ["auto"])[0].labels.astype(np.int64)
    context = MeshMetricsContext(model.mesh)
    humans = [context.prepare(h) for h in model.human]

    def score(labels):
        metrics = _mean_metrics(score_segmentation(context, face_segmentation(model.mesh, labels), humans))
        return {**metrics, "K": float(np.unique(labels).size)}

    out = {"default": score(base)}
    solid = solid_of_shell(_StageContext(dens, eig).mask)
    rows, cols = knn_graph(points, 8)
    if solid is not None:
        rank = rankdata(integral_invariant(points, dens.grid, solid, radius)) / points.shape[0]
        capacity = crease_capacities(points, oriented_normals(points, dens.grid, solid), rows, cols, eta)
    for tau in taus:
        out[f"merge τ={tau}"] = score(base if solid is None else merge_by_concavity(base, rows, cols, rank, tau))
    for h in hops:
        out[f"min-cut h={h}"] = score(base if solid is None else min_cut_boundaries(base, rows, cols, capacity, h))
    log.info("model %s done", model_id)
    return out


def main() -> None:
    from volseg.evaluate import default_cache_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--psb", default=str(_default_psb_dir()))
    ap.add_argument("--models", default=None, help="comma-separated ids (default all)")
    ap.add_argument("--cache-dir", default=str(default_cache_dir()), help="the stage cache of volseg evaluate")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--tau", type=float, nargs="*", default=[0.4, 0.5, 0.6])
    ap.add_argument("--hops", type=int, nargs="*", default=[1, 2, 4])
    ap.add_argument("--radius", type=float, default=4.0, help="integral-invariant ball radius, grid spacings")
    ap.add_argument("--eta", type=float, default=0.2, help="weight of convex creases in the angular distance")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    ids = a.models.split(",") if a.models else [m.model_id for m in load_models(a.psb)]
    tasks = [(a.psb, mid, a.cache_dir, a.tau, a.hops, a.radius, a.eta) for mid in ids]
    with Pool(a.jobs) as pool:
        results = pool.map(_one, tasks)
    print(f"{len(results)} models")
    print("| variant | CD | HD | 1−RI | GCE | LCE | mean K |")
    print("|---|---|---|---|---|---|---|")
    for variant in results[0]:
        cells = []
        for name in (*METRICS, "K"):
            values = [r[variant].get(name) for r in results]
            cells.append(np.nanmean([np.nan if v is None else v for v in values]))
        print(f"| {variant} | " + " | ".join(f"{v:.3f}" if i < 5 else f"{v:.1f}" for i, v in enumerate(cells)) + " |")


if __name__ == "__main__":
    main()
