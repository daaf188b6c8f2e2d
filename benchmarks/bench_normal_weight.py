"""Choose ε (``--normal-weight``) by measurement: sphere spectra for several ε and grids.

    python benchmarks/bench_normal_weight.py                      # the paper's level measure ‖∇φ‖
    python benchmarks/bench_normal_weight.py --level-measure log  # ‖∇ log φ‖ (EigenParams.level_measure)

For each (grid, ε): λ(l=1) mean and spread, λ(l=2)/λ(l=1), the smallest tangential energy
fraction among modes 1–9 (a through-thickness mode has ≲ 0.1) and the first mode whose
fraction is below 0.5 (its index, or '>k').
"""

from __future__ import annotations

import numpy as np

from volseg import shapes
from volseg.params import EigenParams, GridParams
from volseg.pipeline import compute_density, compute_eigen


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level-measure", choices=["phi", "log"], default="phi")
    ap.add_argument("--eps", type=float, nargs="+", default=[0.0, 0.01, 0.1, 1.0])
    a = ap.parse_args()
    pts = shapes.sphere(3000, seed=1)
    print(f"level measure: {a.level_measure}")
    print("| spacing factor | nodes in Ω | ε | λ(l=1) mean | l=1 spread | λ(l=2)/λ(l=1) | min tangential 1–9 | first through-thickness mode (k=16) |")
    print("|---|---|---|---|---|---|---|---|")
    for factor in (0.85, 0.6):
        dens = compute_density(pts, grid=GridParams(spacing_factor=factor))
        for eps in a.eps:
            eig = compute_eigen(dens, EigenParams(k=16, normal_weight=eps, level_measure=a.level_measure))
            v, tf = eig.eigenvalues, eig.tangential_fraction
            l1, l2 = v[1:4], v[4:9]
            bad = [j for j in range(1, len(v)) if tf[j] < 0.5]
            print(f"| {factor} | {dens.stats['nodes_in_omega']:,} | {eps} | {l1.mean():.4f} | {np.ptp(l1) / l1.mean():.3f} | "
                  f"{l2.mean() / l1.mean():.3f} | {tf[1:10].min():.3f} | {bad[0] if bad else '>15'} |")


if __name__ == "__main__":
    main()
