"""How far can the choice of K take the recursive splits?  Fixed K for every model, and the best K per model.

    python benchmarks/bench_fixed_k.py --cache-dir ~/.cache/volseg/evaluate [--jobs 2] [--k 2 3 4 5 6 8 10]

For each K (and ``auto``) one segmentation per model by recursive splits (``algorithm='recursive'``,
all from one hierarchy), scored against every human segmentation as the ``auto`` protocol of
``volseg evaluate`` does.  The last row picks, per model and per metric, the K that scores best
— an oracle no rule for K can beat with these hierarchies.  The figures are in
docs/evaluation-experiments.md.
"""

from __future__ import annotations

import argparse
from multiprocessing import Pool

import numpy as np

from volseg.evaluate import (
    BenchmarkConfig,
    StageCache,
    _default_psb_dir,
    _stages,
    default_cache_dir,
    load_models,
    score_point_labels,
)
from volseg.metrics import MeshMetricsContext
from volseg.segment import segment_eigenfunctions_many

METRICS = ("CD", "HD", "HD_Rm", "HD_Rf", "RI_error", "GCE_facecount", "LCE_facecount")


# -- shared by the PSB benchmarks that import from here (bench_merge_oracle, bench_noise_floor,
#    bench_lattice_consensus)


def psb_parser(doc: str) -> argparse.ArgumentParser:
    """A parser with the options every per-model PSB benchmark takes: ``--psb``, ``--cache-dir``, ``--jobs``."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--psb", default=str(_default_psb_dir()))
    ap.add_argument("--cache-dir", default=str(default_cache_dir()), help="the stage cache of volseg evaluate")
    ap.add_argument("--jobs", type=int, default=2)
    return ap


def map_models(one, a: argparse.Namespace, *extra) -> tuple[list[str], list]:
    """The model ids of ``a.psb`` and ``one((psb, model_id, cache_dir, *extra))`` for each, ``a.jobs`` at a time."""
    ids = [m.model_id for m in load_models(a.psb)]
    with Pool(a.jobs) as pool:
        return ids, pool.map(one, [(a.psb, mid, a.cache_dir, *extra) for mid in ids])


def model_context(psb: str, model_id: str):
    """One model and its scoring context: ``(model, context, humans)``, ``humans`` the model's human
    segmentations prepared for :func:`volseg.evaluate.score_point_labels`."""
    model = load_models(psb, [model_id])[0]
    context = MeshMetricsContext(model.mesh)
    return model, context, [context.prepare(h) for h in model.human]


def model_stages(psb: str, model_id: str, cache_dir: str):
    """One model's cached stages with the harness's defaults, and its scoring context.

    Returns ``(model, config, dens, eig, context, humans)`` (see :func:`model_context`).
    """
    model, context, humans = model_context(psb, model_id)
    config = BenchmarkConfig()
    dens, eig, _ = _stages(model.mesh.vertices, config, StageCache(cache_dir))
    return model, config, dens, eig, context, humans


def _mean(values) -> float:
    return float(np.nanmean([np.nan if v is None else v for v in values]))


# -- this benchmark


def _one(task) -> dict:
    psb, model_id, cache_dir, ks = task
    model, config, dens, eig, context, humans = model_stages(psb, model_id, cache_dir)
    params = config.segmentation.model_copy(update={"algorithm": "recursive"})
    results = segment_eigenfunctions_many(dens, eig, params, ks)
    return {str(k): score_point_labels(context, model.mesh, r.labels, humans) for k, r in zip(ks, results)}


def main() -> None:
    ap = psb_parser(__doc__)
    ap.add_argument("--k", type=int, nargs="+", default=[2, 3, 4, 5, 6, 8, 10])
    a = ap.parse_args()
    ks = [*a.k, "auto"]
    _, results = map_models(_one, a, ks)
    print(f"{len(results)} models")
    print("| K | CD | HD | HD Rm | HD Rf | 1−RI | GCE | LCE |")
    print("|---|---|---|---|---|---|---|---|")
    for k in map(str, ks):
        print(f"| {k} | " + " | ".join(f"{_mean(r[k].get(m) for r in results):.3f}" for m in METRICS) + " |")
    fixed = [str(k) for k in a.k]
    best = [_mean(min((r[k].get(m) for k in fixed if r[k].get(m) is not None), default=None) for r in results)
            for m in METRICS]
    print("| best K per model and metric | " + " | ".join(f"{v:.3f}" for v in best) + " |")


if __name__ == "__main__":
    main()
