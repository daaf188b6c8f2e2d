"""Does concavity help the automatic segmentation?  Post-processings measured on the 38 PSB models.

    python benchmarks/bench_concavity.py --cache-dir ~/.cache/volseg/evaluate [--jobs 2] [--models 1,34]
        [--noise 1] [--tau 0.4 0.5] [--hops 4 6] [--normals pca12 pca30 grad1] [--node-hops 2 4 6]

Every variant starts from the automatic segmentation (``volseg evaluate --protocol auto``) without
the library's boundary refinement (``SegmentationParams(refine=False)``), on the cached density and
eigen stages (``--noise`` as in ``volseg evaluate``).  All need to know which side of the surface is
inside: :func:`volseg.creases.solid_of_shell` (5 of the 38 models enclose nothing; their labels
stay as they are).

* ``merge τ`` — concavity by the volume integral invariant (Pottmann et al. 2007): the fraction
  of a ball of radius ``--radius`` grid spacings around a point that lies in the solid, 0.5 on a
  plane, more in a crease; turned into its rank among the model's points (so that τ means the same
  on thin and thick shapes).  Adjacent regions whose boundary (knn edges between them) has a mean
  rank below τ are merged, least concave first, until none is left.
* ``min-cut h, normals X`` — :func:`volseg.segment.refine_boundaries` on the points' 8-nearest-
  neighbour graph with :func:`volseg.creases.crease_capacities` of normals X: ``pcaK`` (PCA of K
  neighbours, :func:`volseg.creases.outward_normals`) or ``gradS`` (the solid's gradient, σ = S
  spacings), then the clean-up again.
* ``node min-cut h`` — the library's own refinement (``refine=True``, ``refine_hops`` = h): the
  same cut on the grid graph of Ω with :func:`volseg.creases.solid_normals`, before the labels go
  to the points.

Prints the 38-model averages of the five PSB metrics per variant (lower is better) and the
mean K.  The figures are in docs/method.md §7 and docs/evaluation-experiments.md.
"""

from __future__ import annotations

import argparse
import logging
from multiprocessing import Pool

import numpy as np
from scipy import ndimage
from scipy.stats import rankdata

from volseg.evaluate import (
    BenchmarkConfig,
    StageCache,
    _default_psb_dir,
    _stages,
    load_models,
    noisy_points,
    score_point_labels,
)
from volseg.creases import crease_capacities, outward_normals, solid_of_shell
from volseg.metrics import MeshMetricsContext
from volseg.segment import coherent_parts, knn_graph, refine_boundaries, segment_eigenfunctions_many
from volseg.segment.stage import _StageContext

log = logging.getLogger("bench_concavity")
METRICS = ("CD", "HD", "RI_error", "GCE_facecount", "LCE_facecount")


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


def gradient_normals(points: np.ndarray, grid, solid: np.ndarray, sigma: float) -> np.ndarray:
    """Normals from the gradient of the solid's indicator smoothed by a Gaussian of ``sigma`` spacings."""
    smooth = ndimage.gaussian_filter(solid.astype(np.float64), sigma)
    ijk = ((points - np.asarray(grid.origin)) / grid.spacing).T
    g = np.stack([ndimage.map_coordinates(np.gradient(smooth, axis=a), ijk, order=1, mode="nearest")
                  for a in range(3)], axis=1)
    return -g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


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


def _normals(points, grid, solid, kind: str) -> np.ndarray:
    """'pcaK' = PCA of the K nearest points (the library's is pca12), 'gradS' = solid gradient, σ = S."""
    if kind.startswith("pca"):
        return outward_normals(points, grid, solid, k=int(kind[3:]))
    return gradient_normals(points, grid, solid, float(kind[4:]))


def _one(task) -> dict:
    psb, model_id, cache_dir, a = task
    model = load_models(psb, [model_id])[0]
    config = BenchmarkConfig(noise=a.noise / 100.0)
    points = noisy_points(model.mesh.vertices, config.noise, config.seed + int(model.model_id))
    dens, eig, _ = _stages(points, config, StageCache(cache_dir))
    params = config.segmentation.model_copy(update={"refine": False})
    base = segment_eigenfunctions_many(dens, eig, params, ["auto"])[0].labels.astype(np.int64)
    context = MeshMetricsContext(model.mesh)
    humans = [context.prepare(h) for h in model.human]

    def score(labels):
        metrics = score_point_labels(context, model.mesh, labels, humans)
        return {**metrics, "K": float(np.unique(labels).size)}

    out = {"no refinement": score(base)}
    solid = solid_of_shell(_StageContext(dens, eig).mask)
    graph = knn_graph(points, 8)
    min_points = int(np.ceil(params.cleanup_fraction * points.shape[0]))
    if solid is not None:
        rank = rankdata(integral_invariant(points, dens.grid, solid, a.radius)) / points.shape[0]
    for tau in a.tau:
        out[f"merge τ={tau}"] = score(base if solid is None else merge_by_concavity(base, *graph, rank, tau))
    for kind in a.normals:
        capacity = None if solid is None else crease_capacities(points, _normals(points, dens.grid, solid, kind),
                                                                graph, a.eta)
        for h in a.hops:
            labels = base
            if capacity is not None:  # as volseg.segment.stage._refine: the cut, then the clean-up again
                labels, _ = coherent_parts(refine_boundaries(base, graph, capacity, h)[0], graph, min_points)
            out[f"min-cut h={h}, normals {kind}"] = score(labels)
    for h in a.node_hops:  # the library's own refinement (refine=True) with band h
        grid_params = config.segmentation.model_copy(update={"refine_hops": h, "refine_convex_weight": a.eta})
        out[f"node min-cut h={h}"] = score(segment_eigenfunctions_many(dens, eig, grid_params, ["auto"])[0].labels)
    log.info("model %s done", model_id)
    return out


def main() -> None:
    from volseg.evaluate import default_cache_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--psb", default=str(_default_psb_dir()))
    ap.add_argument("--models", default=None, help="comma-separated ids (default all)")
    ap.add_argument("--cache-dir", default=str(default_cache_dir()), help="the stage cache of volseg evaluate")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--noise", type=float, default=0.0, help="Gaussian noise, per cent of the bounding-box diagonal")
    ap.add_argument("--tau", type=float, nargs="*", default=[0.4, 0.5, 0.6])
    ap.add_argument("--hops", type=int, nargs="*", default=[1, 2, 4, 6, 8])
    ap.add_argument("--node-hops", type=int, nargs="*", default=[], help="bands of the grid-graph variant")
    ap.add_argument("--normals", nargs="*", default=["pca12"], help="pcaK and/or gradS (see _normals)")
    ap.add_argument("--radius", type=float, default=4.0, help="integral-invariant ball radius, grid spacings")
    ap.add_argument("--eta", type=float, default=0.2, help="weight of convex creases in the angular distance")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    ids = a.models.split(",") if a.models else [m.model_id for m in load_models(a.psb)]
    with Pool(a.jobs) as pool:
        results = pool.map(_one, [(a.psb, mid, a.cache_dir, a) for mid in ids])
    print(f"{len(results)} models, noise {a.noise} %")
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
