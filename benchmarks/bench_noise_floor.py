"""What does noise cost a segmentation whose decisions it does not touch?  The floor of the noise target.

    python benchmarks/bench_noise_floor.py --cache-dir ~/.cache/volseg/evaluate [--jobs 2]
        [--noise 1 0.5] [--seed 0] [-o per_model.json]

``volseg evaluate --noise P`` adds Gaussian noise to the mesh vertices, runs the pipeline on the
noisy cloud and scores its labels on the mesh, whose edges join the vertices as before the noise.
A vertex the noise moves across a cut is then on the wrong side of it, however good the
segmentation, so the labels along every cut become a scrambled band about as wide as the noise.
This script measures what that band costs on its own: for each model it segments the clean cloud
(the defaults, the ``auto`` protocol), then gives every noisy point the label of the clean vertex
nearest to it (the clean run's partition of space, read at the noisy positions, as a method whose
decisions the noise did not move would label them), and scores those labels like ``volseg
evaluate`` does.  The change of this row from the clean one is the part of the noisy run's change
that no method could avoid; the rest is decisions the noise moved
(docs/evaluation-experiments.md, "Which stage the noise reaches").  The noisy cloud is ``volseg evaluate``'s own (:func:`volseg.evaluate.benchmark_points`,
seed ``--seed`` + model id), so the rows compare with its ``--noise P --seed S`` runs.
"""

from __future__ import annotations

import json

import numpy as np
from bench_fixed_k import METRICS, _mean, map_models, model_stages, psb_parser  # this script's folder is on sys.path
from scipy.spatial import cKDTree

from volseg.evaluate import BenchmarkConfig, benchmark_points, score_point_labels
from volseg.segment import segment_eigenfunctions_many


def clean_partition_at(clean_points: np.ndarray, clean_labels: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The label of the clean point nearest to each of ``points`` (the clean partition of space read there)."""
    _, nearest = cKDTree(clean_points).query(points)
    return np.asarray(clean_labels)[nearest]


def _one(task) -> dict:
    psb, model_id, cache_dir, noises, seed = task
    model, config, dens, eig, context, humans = model_stages(psb, model_id, cache_dir)
    vertices = model.mesh.vertices
    params = config.segmentation.model_copy(update={"regions": "auto"})
    labels = np.asarray(segment_eigenfunctions_many(dens, eig, params, ["auto"])[0].labels)
    out = {"clean": score_point_labels(context, model.mesh, labels, humans)}
    for p in noises:
        moved = benchmark_points(model, BenchmarkConfig(noise=p / 100.0, seed=seed))  # volseg evaluate's own cloud
        floor = clean_partition_at(vertices, labels, moved)
        out[f"{p:g}"] = dict(score_point_labels(context, model.mesh, floor, humans),
                             changed=float(np.mean(floor != labels)))
    return out


def main() -> None:
    ap = psb_parser(__doc__)
    ap.add_argument("--noise", type=float, nargs="+", default=[1.0, 0.5],
                    help="noise levels, per cent of the bounding-box diagonal (as volseg evaluate --noise)")
    ap.add_argument("--seed", type=int, default=0, help="noise seed (model m uses seed + m, as volseg evaluate)")
    ap.add_argument("-o", "--output", help="also write the per-model figures to this JSON file")
    a = ap.parse_args()
    if a.seed < 0 or any(p < 0 for p in a.noise):
        ap.error("the noise levels and the seed must be >= 0")
    ids, results = map_models(_one, a, a.noise, a.seed)
    if a.output:
        with open(a.output, "w") as f:
            json.dump([dict(r, model_id=mid) for mid, r in zip(ids, results)], f, indent=1)
    print(f"{len(results)} models, volumetric, auto")
    print("| labels | points relabelled | CD | HD | HD Rm | HD Rf | 1−RI | GCE | LCE |")
    print("|---|---|---|---|---|---|---|---|---|")
    clean = [_mean(r["clean"].get(m) for r in results) for m in METRICS]
    print("| the clean run | — | " + " | ".join(f"{v:.3f}" for v in clean) + " |")
    for p in a.noise:
        key = f"{p:g}"
        cells = [_mean(r[key].get(m) for r in results) for m in METRICS]
        share = 100.0 * _mean(r[key]["changed"] for r in results)
        print(f"| its partition at the {key} % noisy points (seed {a.seed}) | {share:.1f} % | "
              + " | ".join(f"{v:.3f}" for v in cells) + " |")
        print("| change | | " + " | ".join(f"{v - c:+.3f}" for v, c in zip(cells, clean)) + " |")


if __name__ == "__main__":
    main()
