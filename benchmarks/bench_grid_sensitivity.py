"""How much do the benchmark averages move with the grid alone?  Both methods on several grids.

    python benchmarks/bench_grid_sensitivity.py --cache-dir ~/.cache/volseg/evaluate [--jobs 2]
        [--spacing-factors 0.85 1.0 1.2] [--exclude 353] [-o DIR]

The grid spacing is ``spacing_factor`` × the mean point radius (1.0 in the harness).  Nothing
about the shapes changes with it, but Ω, the thickness channel, the creases and so every
threshold decision of the automatic K are re-drawn on another lattice, so the spread of the
averages over a few spacing factors is the size of a difference between two variants that
this benchmark can tell from chance.  For each spacing factor the script runs ``volseg
evaluate``'s harness (both protocols, the defaults otherwise) for the volumetric method and the
surface baseline, then prints

* the ten averages (CD / HD / 1−RI / GCE / LCE, face count; ``auto`` and ``by-segmentation``)
  of each method on each grid, and their range over the grids;
* volumetric − surface on each grid (negative: the volumetric method is better), with the
  models of ``--exclude`` left out in a second row when given.

With ``-o DIR`` every run's JSON (as ``volseg evaluate -o`` writes it) is kept there as
``{method}_sf{factor}.json``.  The figures are in docs/evaluation-experiments.md ("How much the grid
alone moves the averages").  From a warm stage cache the six runs take about 6 minutes on
2 cores; from an empty one about 13.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from volseg.evaluate import (
    BENCHMARK_K,
    PROTOCOLS,
    BenchmarkConfig,
    _benchmark_solver,
    _default_psb_dir,
    _mean_metrics,
    default_cache_dir,
    run_benchmark,
)
from volseg.params import EigenParams, GridParams

METRICS = ("CD", "HD", "RI_error", "GCE_facecount", "LCE_facecount")
METHODS = ("volumetric", "surface")


def _averages(result: dict, exclude: set[str]) -> dict[str, list[float]]:
    """Per protocol, the five metric means over the models not in ``exclude`` (the harness's own means)."""
    models = [m for m in result["models"] if m["model_id"] not in exclude]
    out = {}
    for proto in PROTOCOLS:
        means = _mean_metrics([m[proto]["metrics"] for m in models if proto in m])
        out[proto] = [means[k] for k in METRICS]
    return out


def _cells(values) -> str:
    return " / ".join(f"{v:.3f}" for v in values)


def _signed(values) -> str:
    return " / ".join(f"{v:+.4f}" for v in values)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--psb", default=str(_default_psb_dir()))
    ap.add_argument("--cache-dir", default=str(default_cache_dir()), help="the stage cache of volseg evaluate")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--spacing-factors", type=float, nargs="+", default=[0.85, 1.0, 1.2])
    ap.add_argument("--exclude", default="", help="comma-separated model ids for a second difference row")
    ap.add_argument("-o", "--output-dir", help="keep every run's JSON here")
    a = ap.parse_args()
    exclude = {m for m in a.exclude.split(",") if m}
    results: dict[tuple[str, float], dict] = {}
    for factor in a.spacing_factors:
        for method in METHODS:
            config = BenchmarkConfig(grid=GridParams(spacing_factor=factor),
                                     eigen=EigenParams(k=BENCHMARK_K, method=method, solver=_benchmark_solver()))
            result = run_benchmark(a.psb, config, cache_dir=a.cache_dir, jobs=a.jobs)
            results[method, factor] = result
            if a.output_dir:
                out = Path(a.output_dir) / f"{method}_sf{factor:g}.json"
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_text(json.dumps(result, default=float))
    n = len(next(iter(results.values()))["models"])
    print(f"{n} models; CD / HD / 1−RI / GCE / LCE (face count)\n")
    print("| method | spacing factor | auto | by segmentation |")
    print("|---|---|---|---|")
    for method in METHODS:
        rows = [_averages(results[method, f], set()) for f in a.spacing_factors]
        for factor, avg in zip(a.spacing_factors, rows):
            print(f"| {method} | {factor:g} | {_cells(avg['auto'])} | {_cells(avg['by-segmentation'])} |")
        spread = {p: np.ptp([r[p] for r in rows], axis=0) for p in PROTOCOLS}
        print(f"| {method} | range | {_cells(spread['auto'])} | {_cells(spread['by-segmentation'])} |")
    print("\nvolumetric − surface (negative: volumetric better)\n")
    print("| spacing factor | models | auto | by segmentation |")
    print("|---|---|---|---|")
    for factor in a.spacing_factors:
        for left_out in ([set(), exclude] if exclude else [set()]):
            vol = _averages(results["volumetric", factor], left_out)
            srf = _averages(results["surface", factor], left_out)
            label = f"all but {', '.join(sorted(left_out))}" if left_out else "all"
            diff = {p: np.subtract(vol[p], srf[p]) for p in PROTOCOLS}
            print(f"| {factor:g} | {label} | {_signed(diff['auto'])} | {_signed(diff['by-segmentation'])} |")


if __name__ == "__main__":
    main()
