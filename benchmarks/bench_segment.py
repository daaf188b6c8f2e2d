"""Timing of the segmentation stage (Algorithms 1 and 2) on Ω of about 40,000 nodes.

Usage::

    .venv/bin/python benchmarks/bench_segment.py [--repeat 3] [--no-real] [--real-spacing-factor 0.5]

Synthetic cases: Ω = a shell |sdf| ≤ 0.15 around two (or four) balls in a row on a
regular grid, φ = 1 + (0.15 − |sdf|)/0.15, and eigenfunction-like features (smooth
steps along x plus 5 % noise).  Real cases (when ``volseg.fem`` and ``volseg.eigen``
work): ``shapes.dumbbell(3000)`` and ``shapes.balls_in_a_row(4000, count=4)`` →
compute_density on a grid refined to about 40,000 nodes in Ω → compute_eigen(k=6) →
compute_segmentation with the default parameters (the eigensolve is not timed).

Columns: nodes in Ω, regions, iterations, stop reason, seconds of the whole call
(operator build + iterations; for the real case the whole stage incl. the map to the
points), seconds of the operator build alone, and (seconds − build) / iterations.
Each case is run ``--repeat`` times and the fastest run is reported.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from volseg import segment as S  # noqa: E402
from volseg.segment.split_bregman import _build_operator  # noqa: E402
from volseg.params import SegmentationParams  # noqa: E402


def chain_shell(count: int, h: float, t: float = 0.15):
    step = 3.0
    first = -0.5 * step * (count - 1)
    half = (-first + 1.0 + 2 * t + 2 * h, 1.0 + 2 * t + 2 * h, 1.0 + 2 * t + 2 * h)
    axes = [np.arange(-e, e + h, h) + o for e, o in zip(half, (0.0137, 0.0071, 0.0043))]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    d = None
    for j in range(count):
        e = np.linalg.norm(x - np.array([first + j * step, 0.0, 0.0]), axis=-1) - 1.0
        d = e if d is None else np.minimum(d, e)
    q = np.abs(x[..., 0]) + first
    r = np.hypot(x[..., 1], x[..., 2]) - 0.25
    d = np.minimum(d, np.hypot(np.maximum(q, 0), np.maximum(r, 0)) + np.minimum(np.maximum(q, r), 0))
    phi = 1.0 + (t - np.abs(d)) / t
    mask = phi >= 1.0
    return x[mask], phi, mask


def time_solver(features, mask, phi, regions, repeat, **kw):
    fn = S.split_bregman_two_phase if regions == 2 else S.split_bregman_four_phase
    best = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        _build_operator(mask, phi, kw.get("boundary", "neumann"))
        t1 = time.perf_counter()
        _, _, hist = fn(features, mask, phi, return_history=True, **kw)
        t2 = time.perf_counter()
        run = (t2 - t1, t1 - t0, hist)
        if best is None or run[0] < best[0]:
            best = run
    return best


def row(name, nodes, regions, seconds, build, hist):
    it = hist["iterations"] if isinstance(hist, dict) else hist.iterations
    stop = hist["stop_reason"] if isinstance(hist, dict) else hist.stop_reason
    per = (seconds - build) / max(it, 1)
    print(f"{name:<26} {nodes:>7} {regions:>3} {it:>5} {stop:>14} {seconds:>8.3f} {build:>7.3f} {per * 1e3:>10.2f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-real", action="store_true", help="skip the real-eigenfunction case")
    ap.add_argument("--real-spacing-factor", type=float, default=0.5,
                    help="grid spacing factor for the real dumbbell (0.5 gives about 40k nodes; "
                         "the four balls use 1.12 times it)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)

    print(f"{'case':<26} {'nodes':>7} {'R':>3} {'iter':>5} {'stop':>14} {'seconds':>8} {'build':>7} {'ms/iter':>10}")
    p2, phi2, mask2 = chain_shell(2, h=0.058)
    f2 = np.tanh(p2[:, 0] / 0.5) + 0.05 * rng.standard_normal(len(p2))
    s, b, h = time_solver(f2, mask2, phi2, 2, args.repeat)
    row("synthetic dumbbell", len(p2), 2, s, b, h)
    s, b, h = time_solver(f2, mask2, phi2, 4, args.repeat)
    row("synthetic dumbbell (1 mode)", len(p2), 4, s, b, h)

    p4, phi4, mask4 = chain_shell(4, h=0.074)
    f4 = np.stack([np.tanh(p4[:, 0] / 1.5), np.tanh((np.abs(p4[:, 0]) - 3.0) / 0.8)], axis=1)
    f4 += 0.05 * rng.standard_normal(f4.shape)
    s, b, h = time_solver(f4[:, :1], mask4, phi4, 2, args.repeat)
    row("synthetic four balls", len(p4), 2, s, b, h)
    s, b, h = time_solver(f4, mask4, phi4, 4, args.repeat)
    row("synthetic four balls", len(p4), 4, s, b, h)

    if args.no_real:
        return
    try:
        from volseg import shapes
        from volseg.params import EigenParams, GridParams
        from volseg.pipeline import compute_density, compute_eigen, compute_segmentation
    except ImportError as exc:
        print(f"(real eigenfunctions skipped: {exc})")
        return
    real = [
        ("real dumbbell", shapes.dumbbell(3000), args.real_spacing_factor, ((2, [1]), (4, [1, 2]))),
        ("real four balls", shapes.balls_in_a_row(n=4000, count=4), 1.12 * args.real_spacing_factor,
         ((2, [1]), (4, [1, 2]))),
    ]
    for name, pts, factor, cases in real:
        dens = compute_density(pts, grid=GridParams(spacing_factor=factor))
        t0 = time.perf_counter()
        eig = compute_eigen(dens, EigenParams(k=6))
        print(f"({name}: eigensolve {time.perf_counter() - t0:.1f} s, not counted)")
        n = eig.omega_index.shape[0]
        mask = np.zeros(eig.grid.n_nodes, dtype=bool)
        mask[eig.omega_index] = True
        mask = mask.reshape(eig.grid.shape)
        count = 2 if "dumbbell" in name else 4
        for regions, modes in cases:
            best = None
            for _ in range(args.repeat):
                tb = time.perf_counter()
                _build_operator(mask, dens.phi, "neumann")
                build = time.perf_counter() - tb
                t1 = time.perf_counter()
                res = compute_segmentation(dens, eig, SegmentationParams(regions=regions, modes=modes))
                sec = time.perf_counter() - t1
                if best is None or sec < best[0]:
                    best = (sec, build, res)
            sec, build, res = best
            row(f"{name} {modes}", n, regions, sec, build, res)
            truth = (pts[:, 0] > 0).astype(int) if regions == 2 else shapes.ball_of(pts, count)
            if regions == 2 or count == 4:
                print(f"{'':<26}   -> points labelled by their {'side' if regions == 2 else 'ball'}: "
                      f"{_matched(res.labels, truth):.4f}")


def _matched(labels, truth):
    import itertools

    k = int(max(labels.max(), truth.max())) + 1
    return max(float(np.mean(np.asarray(p)[labels] == truth)) for p in itertools.permutations(range(k)))

if __name__ == "__main__":
    main()
