"""What the thickness channel costs: both measures and the automatic segmentation with and without it.

    python benchmarks/bench_thickness.py [--repeat 3] [--models dumbbell bunny-res2 bunny horse]
        [--distance-backend auto|scipy]

For each cloud: density and eigen stage with the defaults (not timed), then the solid Ω encloses
(:func:`volseg.creases.enclosed_solid`: where the shell leaks, the balls that seal it, with the
radius that did), the local thickness of
the filled shape (:func:`volseg.thickness.local_thickness`, the default measure), the shape
diameter of the solid Ω bounds (:func:`volseg.thickness.shape_diameter`; the solid and normals
are computed before the clock starts) and ``compute_segmentation(regions='auto')`` with the
default ``thickness_weight`` and with 0 (the distance transforms by ``edt`` where it is installed, or
by scipy with ``--distance-backend scipy``: :mod:`volseg.distance`), and ``regions=5`` by recursive splits from the automatic
partition (``fixed_k='from-auto'``, the default) and from the hierarchy (``'hierarchy'``).  Fastest
of ``--repeat`` runs.  The figures are in
docs/benchmarks.md and docs/method.md §6.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from volseg.creases import enclosed_solid  # noqa: E402
from volseg.io import read_cloud  # noqa: E402
from volseg.params import EigenParams, SegmentationParams  # noqa: E402
from volseg.pipeline import compute_density, compute_eigen, compute_segmentation  # noqa: E402
from volseg.segment.stage import _StageContext  # noqa: E402
from volseg.thickness import filled_shape, local_thickness, shape_diameter  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BUNNY = ROOT.parent / "shared" / "data" / "models" / "bunny_stanford"
CLOUDS = {
    "dumbbell": ROOT / "samples" / "dumbbell.ply",
    "bunny-res2": BUNNY / "bun_zipper_res2.ply",
    "bunny": BUNNY / "bun_zipper.ply",
    "horse": ROOT.parent / "shared" / "data" / "models" / "horse" / "horse_cyberware.ply",
}


def _fastest(fn, repeat: int):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--models", nargs="*", default=list(CLOUDS))
    ap.add_argument("--distance-backend", choices=("auto", "scipy"), default="auto",
                    help="scipy: every distance transform by scipy.ndimage, as before volseg.distance")
    a = ap.parse_args()
    if a.distance_backend == "scipy":
        import volseg.distance

        volseg.distance._edt = None  # the fallback of an install without edt
    logging.basicConfig(level=logging.WARNING)
    print("| cloud | points | nodes of Ω | grid nodes | solid s (sealed at r) | local thickness s | rays "
          "| shape diameter s | auto segmentation s | without thickness s | regions (with / without) "
          "| K = 5 from-auto s | K = 5 hierarchy s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in a.models:
        path = CLOUDS[name]
        if not path.exists():
            print(f"| {name} | skipped: {path} not found | | | | | | |")
            continue
        cloud = read_cloud(str(path))
        points = getattr(cloud, "points", cloud)
        dens = compute_density(points)
        eig = compute_eigen(dens, EigenParams())
        ctx = _StageContext(dens, eig)
        t_solid, enclosure = _fastest(lambda: enclosed_solid(ctx.mask), a.repeat)
        sealed = f" (r = {enclosure.sealed_radius})" if enclosure.sealed_radius else ""
        if ctx.solid is None:
            print(f"| {name} | {len(points)} | {ctx.omega_index.size} | {ctx.mask.size} | {t_solid:.2f} | the shell "
                  "encloses nothing | | | | | | | |")
            continue
        normals = ctx.normals
        t_lt, _ = _fastest(lambda: local_thickness(filled_shape(ctx.mask, ctx.solid)), a.repeat)
        t_sd, _ = _fastest(lambda: shape_diameter(ctx.solid, ctx.mask, normals), a.repeat)
        t_on, on = _fastest(lambda: compute_segmentation(dens, eig, SegmentationParams(regions="auto")), a.repeat)
        t_off, off = _fastest(
            lambda: compute_segmentation(dens, eig, SegmentationParams(regions="auto", thickness_weight=0)), a.repeat)
        five = {mode: _fastest(lambda: compute_segmentation(dens, eig, SegmentationParams(
            regions=5, algorithm="recursive", fixed_k=mode)), a.repeat)[0] for mode in ("from-auto", "hierarchy")}
        print(f"| {name} | {len(points):,} | {ctx.omega_index.size:,} | {ctx.mask.size:,} | {t_solid:.2f}{sealed} "
              f"| {t_lt:.2f} "
              f"| {7 * ctx.omega_index.size:,} | {t_sd:.2f} "
              f"| {t_on:.2f} | {t_off:.2f} | {len(on.regions)} / {len(off.regions)} "
              f"| {five['from-auto']:.2f} | {five['hierarchy']:.2f} |")


if __name__ == "__main__":
    main()
