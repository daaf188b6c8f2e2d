"""What does each choice of the segmentation buy?  The 38-model benchmark with one setting changed at a time.

    python benchmarks/bench_ablations.py --cache-dir ~/.cache/volseg/evaluate [--jobs 2]
        [--variants NAME ...] [--protocol auto|by-segmentation|both] [-o ablations.json]

Every row is ``volseg evaluate``'s harness (both protocols unless ``--protocol`` says otherwise)
with the defaults but for one setting: the mode rule (``modes``, ``mode_weighting``), the
automatic K (``split_threshold``, ``max_regions``), and each later stage switched off in turn
(the thickness channel, the sealing of leaky shells, the boundaries on creases, the part merge, the sub-parts, the
coherent-parts clean-up, a given K from the automatic partition).  The density and eigen stages
are the main run's, from the stage cache, so from a warm cache a row costs only the
segmentations and the scoring (about 40 s on 2 cores; the first row fills an empty cache,
about 2.5 min).  It prints the table of docs/evaluation.md ("Automatic modes and the other
choices"): CD / HD / 1−RI / GCE / LCE (face count) and the mean K of each protocol, and with
``-o`` writes every row's averages and per-model metrics as JSON.
"""

from __future__ import annotations

import argparse
import json
import time

from volseg.evaluate import (
    BENCHMARK_K,
    BENCHMARK_SEGMENTATION,
    PROTOCOLS,
    BenchmarkConfig,
    _default_psb_dir,
    default_cache_dir,
    run_benchmark,
)

METRICS = ("CD", "HD", "RI_error", "GCE_facecount", "LCE_facecount")

#: Row name → the SegmentationParams fields it changes (the defaults otherwise).  The modes are
#: 1-based over the non-constant eigenfunctions; the eigen stage has BENCHMARK_K − 1 of them.
VARIANTS: dict[str, dict] = {
    "default": {},
    f"modes: all {BENCHMARK_K - 1}": {"modes": list(range(1, BENCHMARK_K))},
    "modes: first 6": {"modes": list(range(1, 7))},
    "modes: first 4": {"modes": list(range(1, 5))},
    "modes: first 2": {"modes": list(range(1, 3))},
    "equal mode weights": {"mode_weighting": "none"},
    "split threshold 0.03": {"split_threshold": 0.03},
    "split threshold 0.04": {"split_threshold": 0.04},
    "split threshold 0.06": {"split_threshold": 0.06},
    "split threshold 0.08": {"split_threshold": 0.08},
    "max regions 8": {"max_regions": 8},
    "max regions 16": {"max_regions": 16},
    "thickness weight 2": {"thickness_weight": 2.0},
    "thickness weight 4": {"thickness_weight": 4.0},
    "no thickness channel": {"thickness_weight": 0.0},
    "leaky shells not sealed": {"seal_leaks": False},
    "open shell as filled": {"open_shell": "as-filled"},
    "no boundaries on creases": {"refine": False},
    "no part merge": {"part_merge": False},
    "no sub-parts": {"sub_parts": False},
    "no coherent-parts clean-up": {"cleanup": False},
    "small regions kept": {"min_region_points": 0},
    "a given K from the hierarchy": {"fixed_k": "hierarchy"},
    "the paper's Algorithms 1/2 for K = 2, 4": {"algorithm": "paper"},
}


def _row(result: dict) -> dict:
    """Per protocol: the five averages and the mean K (auto: the method's; by segmentation: the humans')."""
    out = {}
    for proto in PROTOCOLS:
        summary = result["summary"].get(proto)
        if summary is None:
            continue
        entry = {name: summary["all"].get(name) for name in METRICS}
        entry["models"] = summary["all"]["models"]
        if proto == "auto":
            entry["mean_regions"] = summary["all"]["mean_regions"]
        out[proto] = entry
    return out


def _cells(entry: dict | None) -> str:
    if entry is None:
        return " | ".join(["—"] * len(METRICS))
    return " | ".join("—" if entry[name] is None else f"{entry[name]:.3f}" for name in METRICS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--psb", default=str(_default_psb_dir()))
    ap.add_argument("--cache-dir", default=str(default_cache_dir()), help="the stage cache of volseg evaluate")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), help="these rows only (default: all)")
    ap.add_argument("--protocol", choices=("auto", "by-segmentation", "both"), default="both")
    ap.add_argument("--models", help="comma-separated model ids (default: all)")
    ap.add_argument("-o", "--output", help="write every row's averages and per-model metrics here (JSON)")
    a = ap.parse_args()
    protocols = PROTOCOLS if a.protocol == "both" else (a.protocol,)
    ids = a.models.split(",") if a.models else None
    rows, per_model = {}, {}
    for name in a.variants or list(VARIANTS):
        t0 = time.perf_counter()
        config = BenchmarkConfig(segmentation=BENCHMARK_SEGMENTATION.model_copy(update=VARIANTS[name]),
                                 protocols=protocols)
        result = run_benchmark(a.psb, config, ids=ids, cache_dir=a.cache_dir, jobs=a.jobs)
        rows[name] = dict(_row(result), seconds=time.perf_counter() - t0, changes=VARIANTS[name])
        per_model[name] = {m["model_id"]: {p: {k: m[p]["metrics"][k] for k in METRICS} for p in protocols if p in m}
                           for m in result["models"]}
        print(f"{name}: {rows[name]['seconds']:.0f} s", flush=True)
    n = max(r[p]["models"] for r in rows.values() for p in protocols if p in r)
    print(f"\n{n} models; CD / HD / 1−RI / GCE / LCE (face count)\n")
    head = " | ".join(["CD", "HD", "1−RI", "GCE", "LCE"])
    print(f"| variant | auto: {head} | mean K | by segmentation: {head} |")
    print("|---|" + "---|" * (2 * len(METRICS) + 1))
    for name, row in rows.items():
        auto = row.get("auto")
        k = f"{auto['mean_regions']:.1f}" if auto else "—"
        print(f"| {name} | {_cells(auto)} | {k} | {_cells(row.get('by-segmentation'))} |")
    if a.output:
        # the rows readable, the per-model metrics (most of the bytes) one line per variant
        lines = ",\n".join(f" {json.dumps(name)}: {json.dumps(models, default=float)}"
                            for name, models in per_model.items())
        with open(a.output, "w") as fh:
            fh.write('{"rows": ' + json.dumps(rows, indent=1, default=float) + ',\n"per_model": {\n' + lines + "\n}}\n")


if __name__ == "__main__":
    main()
