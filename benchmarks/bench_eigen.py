"""Benchmark of the eigen chain (file → eigenpairs) and the segmentation stage on a ladder of sizes.

Each rung runs in its own process so that its peak memory (max RSS) is its own.

    python benchmarks/bench_eigen.py                 # the default ladder
    python benchmarks/bench_eigen.py --rungs sphere-6k bunny-res2 --solver arpack-pardiso
    python benchmarks/bench_eigen.py --list

Prints a Markdown table: points, nodes in Ω, unknowns, non-zeros, seconds for radii,
density, assembly, eigensolve and two-/four-region segmentation, peak memory; then
the growth exponents of time and memory against nodes in Ω fitted over the ladder.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"

#: name -> (source, spacing_factor or None for the default)
RUNGS = {
    "dumbbell-2k": ("shape:dumbbell:2000", None),
    "sphere-6k": ("shape:sphere:6000", None),
    "bunny-res2": (str(SHARED / "models/bunny_stanford/bun_zipper_res2.ply"), None),
    "bunny-40k": (str(SHARED / "models/bunny_stanford/bun_zipper.ply"), 1.1),
    "bunny": (str(SHARED / "models/bunny_stanford/bun_zipper.ply"), None),
    "horse": (str(SHARED / "models/horse/horse_cyberware.ply"), None),
    "horse-200k": (str(SHARED / "models/horse/horse_cyberware.ply"), 0.7),
}
DEFAULT = ["dumbbell-2k", "sphere-6k", "bunny-res2", "bunny-40k"]


def _load(source: str) -> np.ndarray:
    from volseg import shapes
    from volseg.io import read_cloud

    if source.startswith("shape:"):
        _, name, n = source.split(":")
        return getattr(shapes, name)(int(n))
    return read_cloud(source).points


def run_rung(name: str, solver: str, radii: str) -> dict:
    from volseg.params import DensityParams, EigenParams, GridParams, SegmentationParams
    from volseg.pipeline import compute_density, compute_eigen, compute_segmentation

    source, factor = RUNGS[name]
    t0 = time.perf_counter()
    points = _load(source)
    t_read = time.perf_counter() - t0
    grid = GridParams() if factor is None else GridParams(spacing_factor=factor)
    dens = compute_density(points, DensityParams(radii=radii), grid)
    eig = compute_eigen(dens, EigenParams(solver=solver))
    t1 = time.perf_counter()
    seg2 = compute_segmentation(dens, eig, SegmentationParams(regions=2, modes=[1]))
    t2 = time.perf_counter()
    seg4 = compute_segmentation(dens, eig, SegmentationParams(regions=4, modes=[1, 2]))
    t3 = time.perf_counter()
    e = eig.stats
    return {
        "rung": name,
        "points": int(points.shape[0]),
        "nodes_in_omega": e["nodes_in_omega"],
        "unknowns": e["unknowns"],
        "nonzeros": e["nonzeros"],
        "read": t_read,
        "radii": dens.stats["seconds_radii"],
        "density": dens.stats["seconds_density"],
        "assembly": e["seconds_assembly"],
        "eigensolve": e["seconds_eigensolve"],
        "file_to_eigenpairs": t1 - t0,
        "seg2": t2 - t1,
        "seg2_iter": seg2.iterations,
        "seg4": t3 - t2,
        "seg4_iter": seg4.iterations,
        "solver": e["solver"],
        "lambda1_4": [round(float(v), 5) for v in eig.eigenvalues[1:5]],
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rungs", nargs="*", default=DEFAULT, help=f"rungs to run, of {list(RUNGS)}")
    ap.add_argument("--solver", default="auto")
    ap.add_argument("--radii", default="knn")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--json", default=None, help="also write the rows here")
    ap.add_argument("--_one", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.list:
        print("\n".join(f"{k}: {v}" for k, v in RUNGS.items()))
        return 0
    if a._one:
        print(json.dumps(run_rung(a._one, a.solver, a.radii)))
        return 0
    rows = []
    for name in a.rungs:
        src = RUNGS[name][0]
        if not src.startswith("shape:") and not Path(src).exists():
            print(f"skipping {name}: {src} not found", file=sys.stderr)
            continue
        out = subprocess.run([sys.executable, __file__, "--_one", name, "--solver", a.solver, "--radii", a.radii],
                             capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"done {name}", file=sys.stderr)
    head = ("| rung | points | nodes in Ω | unknowns | non-zeros | radii s | density s | assembly s | eigensolve s "
            "| file→eigenpairs s | 2 regions s (iter) | 4 regions s (iter) | peak MB |")
    print(head)
    print("|" + "---|" * head.count("|")[:-1] if False else "|" + "|".join(["---"] * (head.count("|") - 1)) + "|")
    for r in rows:
        print(f"| {r['rung']} | {r['points']:,} | {r['nodes_in_omega']:,} | {r['unknowns']:,} | {r['nonzeros']:,} | "
              f"{r['radii']:.2f} | {r['density']:.2f} | {r['assembly']:.2f} | {r['eigensolve']:.2f} | "
              f"{r['file_to_eigenpairs']:.2f} | {r['seg2']:.2f} ({r['seg2_iter']}) | {r['seg4']:.2f} ({r['seg4_iter']}) | "
              f"{r['peak_mb']:.0f} |")
    if len(rows) >= 3:
        n = np.log([r["nodes_in_omega"] for r in rows])
        for key in ("file_to_eigenpairs", "peak_mb"):
            slope = np.polyfit(n, np.log([max(r[key], 1e-3) for r in rows]), 1)[0]
            print(f"\n{key} grows like nodes^{slope:.2f}")
    print(f"\nsolver: {rows[0]['solver'] if rows else a.solver}; radii: {a.radii}")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
