"""How much do the automatic partitions owe to the lattice, and does a consensus of several lattices help?

    python benchmarks/bench_lattice_consensus.py --cache-dir ~/.cache/volseg/evaluate [--jobs 2]
        [--noise 1] [--seed 0] [--rotations 1 2 3 4] [--spacing-factors 0.85 1.2] [--no-own-pose]
        [--method surface] [-o per_model.json]

Each model is segmented (the defaults, the ``auto`` protocol) on several grids: the harness's own
(the model's pose, spacing 1.0 × the mean point radius), the same pose on the grids
``--spacing-factors`` × r̄, and the model turned by ``volseg evaluate --rotate S``'s rotations
``--rotations`` (spacing 1.0); ``--no-own-pose`` leaves out the own pose's grids, so that all
members are turned at random (what a scan in an arbitrary orientation gets), and ``--method
surface`` segments the surface baseline's eigenfunctions instead.  The members see the same points
(``--noise`` and ``--seed`` as ``volseg evaluate``'s), so their labels can be compared point by
point:

* ``spread``: the mean Rand index error between two members' partitions — how far the lattice
  alone moves the segmentation of one cloud;
* ``medoid``: the member whose partition is nearest, in Rand index error summed over the others,
  to all the others — the consensus decision, one of the members' own partitions;
* ``vote``: every member's regions mapped to the medoid's region they overlap most, each point
  taking the medoid region most members map it to (ties: the medoid's own), then the pipeline's
  clean-up of small pieces (``coherent_parts``, 1 % of the points, 8 nearest neighbours).

The rows are scored like ``volseg evaluate`` scores its labels.  Each member is a stage of the
harness's cache: the runs ``volseg evaluate [--noise P] --rotate S`` and ``--spacing-factor F``
(``--protocol auto`` is enough) with the same ``--cache-dir`` fill it, otherwise this script
computes the stages itself (about 100 s per member for the 38 models on two cores).  The figures
are in docs/evaluation-experiments.md ("A consensus of several lattices").
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
from bench_fixed_k import METRICS, _mean, map_models, model_context, psb_parser  # this script's folder is on sys.path

from volseg.evaluate import BenchmarkConfig, StageCache, _stages, benchmark_points, score_point_labels
from volseg.metrics import rand_index_error
from volseg.params import GridParams
from volseg.segment import coherent_parts, knn_graph, segment_eigenfunctions_many


def medoid(partitions: list[np.ndarray]) -> tuple[int, np.ndarray]:
    """Index of the partition with the least Rand index error (:func:`volseg.metrics.rand_index_error`)
    summed over the others, and the distances."""
    dist = np.array([[rand_index_error(a, b) for b in partitions] for a in partitions])
    return int(dist.sum(axis=1).argmin()), dist


def vote(partitions: list[np.ndarray], reference: np.ndarray) -> np.ndarray:
    """Each point's label by a vote of ``partitions`` mapped onto ``reference``'s regions.

    A region of a partition maps to the reference region it overlaps most; the reference's own
    label breaks ties (half a vote).
    """
    n, k = reference.size, int(reference.max()) + 1
    votes = np.zeros((n, k))
    for labels in partitions:
        overlap = np.zeros((int(labels.max()) + 1, k))
        np.add.at(overlap, (labels, reference), 1)
        votes[np.arange(n), overlap.argmax(axis=1)[labels]] += 1
    votes[np.arange(n), reference] += 0.5
    return votes.argmax(axis=1)


def _members(rotations, spacing_factors, own_pose: bool = True) -> list[tuple[str, int | None, float]]:
    own = [("own pose, spacing 1.0", None, 1.0)] + [(f"own pose, spacing {f:g}", None, float(f))
                                                     for f in spacing_factors]
    return (own if own_pose else []) + [(f"--rotate {s}", int(s), 1.0) for s in rotations]


def _one(task) -> dict:
    psb, model_id, cache_dir, noise, seed, members, method = task
    model, context, humans = model_context(psb, model_id)
    partitions = []
    for _, rotation, factor in members:
        config = BenchmarkConfig(noise=noise / 100.0, seed=seed, rotation=rotation,
                                 grid=GridParams(spacing_factor=factor))
        config = replace(config, eigen=config.eigen.model_copy(update={"method": method}))
        dens, eig, _ = _stages(benchmark_points(model, config), config, StageCache(cache_dir))
        params = config.segmentation.model_copy(update={"regions": "auto"})
        partitions.append(np.asarray(segment_eigenfunctions_many(dens, eig, params, ["auto"])[0].labels))
    centre, dist = medoid(partitions)
    voted = vote(partitions, partitions[centre])
    voted, _ = coherent_parts(voted, knn_graph(model.mesh.vertices, 8), int(np.ceil(0.01 * voted.size)),
                              islands_only=True)
    m = len(partitions)
    return {
        "members": [score_point_labels(context, model.mesh, p, humans) for p in partitions],
        "medoid": dict(score_point_labels(context, model.mesh, partitions[centre], humans), member=centre),
        "vote": score_point_labels(context, model.mesh, voted, humans),
        "spread": float(dist.sum() / (m * (m - 1))),  # main() refuses fewer than two members
    }


def main() -> None:
    ap = psb_parser(__doc__)
    ap.add_argument("--noise", type=float, default=0.0, help="per cent of the bounding-box diagonal (as volseg evaluate)")
    ap.add_argument("--seed", type=int, default=0, help="noise seed (model m uses seed + m, as volseg evaluate)")
    ap.add_argument("--rotations", type=int, nargs="*", default=[1, 2, 3, 4], help="rotation seeds of the turned members")
    ap.add_argument("--spacing-factors", type=float, nargs="*", default=[0.85, 1.2],
                    help="other grids of the own pose (× the mean point radius)")
    ap.add_argument("--no-own-pose", action="store_true", help="only the turned members (--rotations)")
    ap.add_argument("--method", choices=("volumetric", "surface"), default="volumetric",
                    help="the eigenfunctions' method (as volseg evaluate --method)")
    ap.add_argument("-o", "--output", help="also write the per-model figures to this JSON file")
    a = ap.parse_args()
    if a.seed < 0 or a.noise < 0 or any(s < 0 for s in a.rotations) or any(f <= 0 for f in a.spacing_factors):
        ap.error("the noise, the seeds and the spacing factors must be >= 0 (spacing factors > 0)")
    members = _members(a.rotations, a.spacing_factors, not a.no_own_pose)
    if len(members) < 2:
        ap.error("a consensus needs at least two members")
    ids, results = map_models(_one, a, a.noise, a.seed, members, a.method)
    if a.output:
        with open(a.output, "w") as f:
            json.dump([dict(r, model_id=mid) for mid, r in zip(ids, results)], f, indent=1)
    noise = f", noise {a.noise:g} % (seed {a.seed})" if a.noise else ""
    print(f"{len(results)} models, {a.method}, auto{noise}; spread between two members' partitions "
          f"(mean 1−RI) {_mean(r['spread'] for r in results):.3f}")
    print("| labels | CD | HD | HD Rm | HD Rf | 1−RI | GCE | LCE |")
    print("|---|---|---|---|---|---|---|---|")
    row = lambda name, cells: print(f"| {name} | " + " | ".join(f"{v:.3f}" for v in cells) + " |")  # noqa: E731
    for i, (name, _, _) in enumerate(members):
        row(name, [_mean(r["members"][i].get(m) for r in results) for m in METRICS])
    row("mean of the members", [_mean(_mean(s.get(m) for s in r["members"]) for r in results) for m in METRICS])
    row("medoid", [_mean(r["medoid"].get(m) for r in results) for m in METRICS])
    row("vote (onto the medoid)", [_mean(r["vote"].get(m) for r in results) for m in METRICS])


if __name__ == "__main__":
    main()
