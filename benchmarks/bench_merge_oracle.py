"""How far can merging regions take the segmentation?  Greedy merges chosen by the human segmentations.

    python benchmarks/bench_merge_oracle.py --cache-dir ~/.cache/volseg/evaluate [--jobs 2]
        [--over-threshold 0.01] [--over-max-regions 20] [-o per_model.json]

For each model, two starting partitions from the recursive splits: the automatic one (``regions
= 'auto'`` with the defaults, what ``volseg evaluate`` scores in its ``auto`` protocol) and a
deliberately over-split one (``split_threshold`` and ``max_regions`` as given, no part merge, no
sub-parts).  From each, an oracle merges regions: at every step it tries every pair of regions
adjacent on Ω's grid, scores each merged labelling against all human segmentations of the model
(the benchmark's pipeline: vertex labels → face majority → connected parts), and keeps the merge
that lowers Rand Index error + Hamming Distance the most, until no merge lowers it.  No merge rule can do better than
this oracle with these regions, so its row bounds what any rule for merging (or for K, which is a
rule for merging the hierarchy) can reach from them.  From a deep enough over-split
(``--over-threshold 0.002 --over-max-regions 40``) it reaches 1−RI 0.124 and HD 0.128 on the 38
models: the boundaries people draw are among the hierarchy's, the rule to pick them is what is
missing.  The figures are in docs/evaluation-experiments.md.
"""

from __future__ import annotations

import json

import numpy as np
from bench_fixed_k import METRICS, _mean, map_models, model_stages, psb_parser  # this script's folder is on sys.path

from volseg.evaluate import score_point_labels
from volseg.segment import segment_eigenfunctions_many
from volseg.segment.stage import _StageContext

OBJECTIVE = ("RI_error", "HD")


def _objective(scores: dict) -> float:
    return sum(scores[m] for m in OBJECTIVE)


def _oracle_merges(context, humans, mesh, point_labels, node_labels, graph) -> tuple[dict, int, int]:
    """Greedy merges of adjacent regions that lower RI error + HD most; (scores, regions left, merges)."""
    point_labels, node_labels = point_labels.copy(), node_labels.copy()
    rows, cols = graph
    current = score_point_labels(context, mesh, point_labels, humans)
    merges = 0
    while True:
        a_of, b_of = node_labels[rows], node_labels[cols]
        cut = a_of != b_of
        pairs = set(zip(np.minimum(a_of, b_of)[cut].tolist(), np.maximum(a_of, b_of)[cut].tolist()))
        best = None
        for a, b in sorted(pairs):
            scores = score_point_labels(context, mesh, np.where(point_labels == b, a, point_labels), humans)
            if best is None or _objective(scores) < _objective(best[2]):
                best = (a, b, scores)
        if best is None or _objective(best[2]) >= _objective(current) - 1e-6:
            break
        a, b, current = best
        point_labels[point_labels == b] = a
        node_labels[node_labels == b] = a
        merges += 1
    return current, int(np.unique(point_labels).size), merges


def _one(task) -> dict:
    psb, model_id, cache_dir, over_threshold, over_max = task
    model, config, dens, eig, context, humans = model_stages(psb, model_id, cache_dir)
    auto = config.segmentation.model_copy(update={"regions": "auto"})
    # the raw hierarchy, without the part merge and the sub-parts: the oracle gets every boundary the splits made
    over = auto.model_copy(update={"split_threshold": over_threshold, "max_regions": over_max, "part_merge": False,
                                   "sub_parts": False})
    ctx = _StageContext(dens, eig)  # Ω's grid graph and the map from the eigen stage's node order to it
    out = {}
    for name, params in (("auto", auto), ("over", over)):
        res = segment_eigenfunctions_many(dens, eig, params, ["auto"])[0]
        labels = np.asarray(res.labels, dtype=np.int64)
        out[name] = dict(score_point_labels(context, model.mesh, labels, humans), K=float(np.unique(labels).size))
        merged, k_left, _ = _oracle_merges(context, humans, model.mesh, labels,
                                           np.asarray(res.node_labels, dtype=np.int64)[ctx.order], ctx.node_graph)
        out[name + "+oracle"] = dict(merged, K=float(k_left))
    return out


def main() -> None:
    ap = psb_parser(__doc__)
    ap.add_argument("--over-threshold", type=float, default=0.01, help="split_threshold of the over-split start")
    ap.add_argument("--over-max-regions", type=int, default=20, help="max_regions of the over-split start")
    ap.add_argument("-o", "--output", help="also write the per-model figures to this JSON file")
    a = ap.parse_args()
    ids, results = map_models(_one, a, a.over_threshold, a.over_max_regions)
    rows = {
        "auto": "automatic K (the defaults)",
        "auto+oracle": "automatic K, then oracle merges",
        "over": f"over-split (threshold {a.over_threshold:g}, at most {a.over_max_regions} regions, no part merge or sub-parts)",
        "over+oracle": "over-split, then oracle merges",
    }
    if a.output:
        with open(a.output, "w") as f:
            json.dump([dict(r, model_id=mid) for mid, r in zip(ids, results)], f, indent=1)
    print(f"{len(results)} models")
    print("| partition | mean K | CD | HD | HD Rm | HD Rf | 1−RI | GCE | LCE |")
    print("|---|---|---|---|---|---|---|---|---|")
    for key, label in rows.items():
        cells = [_mean(r[key]["K"] for r in results)] + [_mean(r[key].get(m) for r in results) for m in METRICS]
        print(f"| {label} | {cells[0]:.1f} | " + " | ".join(f"{v:.3f}" for v in cells[1:]) + " |")


if __name__ == "__main__":
    main()
