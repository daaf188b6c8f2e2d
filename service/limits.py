"""Up-front estimates of what a job will cost, and the limits they are held to.

``POST /v1/jobs`` must refuse a spec that would exhaust a worker *before* it is queued
(422 with the estimate), not let the kernel's OOM killer find out an hour later.  What
drives the cost is the number of grid nodes in Ω = {φ ≥ 1}: the eigensolve's matrices
have one row per node and ~150–180 non-zeros a row, its factor and workspace grow about
linearly with the nodes, and so does its time (docs/benchmarks.md).

The estimate follows the density stage's own recipe (``volseg.density``) on the cloud:

* the radii r_i (mean distance to the ``knn`` nearest neighbours; exactly for clouds up
  to :data:`EXACT_RADII_POINTS` distinct points, from a fixed random sample above), the
  blobbyness ``b`` and the grid — spacing, padding and shape exactly as ``make_grid``
  builds them, so the box's node count is exact up to the radii;
* the volume of Ω by importance sampling: points ``x`` drawn uniformly in balls of
  radius R around uniformly chosen input points, ``φ(x)`` evaluated from the
  neighbours within R (a k-d tree), each hit weighted by ``N·V_R / n_R(x)`` — an
  unbiased estimate of ``vol(Ω)`` (R covers every Gaussian's cut-off radius but a
  1 % tail of outliers); nodes in Ω ≈ vol(Ω) / h³;
* memory and time from linear models in the nodes whose coefficients are settings
  (``VOLSEG_ESTIMATE_*``, measured with ``benchmarks/bench_load.py --calibrate``).

For ``radii='delaunay'`` the knn radii stand in (same scale, ±20 %).  The estimate is
an estimate: the eigensolve stage checks the exact node count (known once φ exists)
against the same limits before it allocates anything, and fails the job with the
numbers if they are exceeded.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import asdict, dataclass

import numpy as np

from volseg.costs import eigensolve_memory_mb
from volseg.params import DensityParams, EigenParams, GridParams, Spec

log = logging.getLogger(__name__)

#: Up to this many distinct points every radius is computed; above, a sample.
EXACT_RADII_POINTS = 200_000
RADII_SAMPLE = 50_000
#: Importance samples for vol(Ω), and the most neighbour distances evaluated in all.
OMEGA_SAMPLES = 4000
MAX_PAIR_WORK = 8_000_000
#: Grid sizes are counted up to this many nodes; a grid larger still is reported as "more than" it.
GRID_NODES_CAP = 10**18
#: Version of the estimate recipe (part of its cache key).
RECIPE = 1


@dataclass
class GridEstimate:
    """What the density stage will build (the part that depends on the cloud)."""

    points: int
    distinct_points: int
    mean_radius: float
    b: float
    spacing: float
    shape: tuple[int, int, int]
    grid_nodes: int
    omega_nodes: int
    omega_exact_radii: bool
    seconds: float
    gaussian_box: int = 0

    @classmethod
    def from_dict(cls, d: dict) -> "GridEstimate":
        d = dict(d)
        d["shape"] = tuple(int(v) for v in d["shape"])
        return cls(**d)


@dataclass
class Estimate:
    """The whole job: the grid, and the eigensolve's memory and time."""

    grid: GridEstimate
    memory_mb: float
    eigensolve_seconds: float

    def as_dict(self) -> dict:
        g = self.grid
        return {
            "points": g.points,
            "distinct_points": g.distinct_points,
            "grid_shape": list(g.shape),
            "grid_spacing": g.spacing,
            "grid_nodes": g.grid_nodes,
            "nodes_in_omega": g.omega_nodes,
            "memory_mb": round(self.memory_mb, 1),
            "eigensolve_seconds": round(self.eigensolve_seconds, 1),
        }


def _knn_mean(tree, queries: np.ndarray, k: int) -> np.ndarray:
    d, _ = tree.query(queries, k=k + 1)
    return d[:, 1:].mean(axis=1)


def _distinct(pts: np.ndarray) -> np.ndarray:
    """The distinct rows (any order): a lexicographic sort, far faster than ``np.unique(axis=0)``."""
    if pts.shape[0] < 2:
        return pts
    order = np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0]))
    s = pts[order]
    keep = np.ones(s.shape[0], dtype=bool)
    keep[1:] = (s[1:] != s[:-1]).any(axis=1)
    return s[keep]


def estimate_grid(points: np.ndarray, density: DensityParams, grid: GridParams, seed: int = 0) -> GridEstimate:
    """The grid the density stage will build for ``points``, and the nodes of Ω in it (estimated)."""
    from scipy.spatial import cKDTree

    from volseg.density import blobbyness, cutoff_radius, grid_layout

    t0 = time.perf_counter()
    pts = np.ascontiguousarray(points, dtype=np.float64)
    unique = _distinct(pts)
    n = int(unique.shape[0])
    if n < 2:
        raise ValueError("need at least two distinct points")
    rng = np.random.default_rng(seed)
    tree = cKDTree(unique)
    k = min(density.knn, n - 1)
    exact = n <= EXACT_RADII_POINTS
    radii = np.full(n, np.nan)
    if exact:
        radii[:] = _knn_mean(tree, unique, k)
        known = radii
    else:
        idx = rng.choice(n, RADII_SAMPLE, replace=False)
        radii[idx] = _knn_mean(tree, unique[idx], k)
        known = radii[idx]
    rbar = float(np.mean(known))
    rmax = float(np.max(known))
    if not rbar > 0:
        raise ValueError("the points have no spread")
    b = blobbyness(np.array([rbar]), density)
    pad = float(cutoff_radius(np.array([rmax]), b, density.cutoff)[0])
    extent = unique.max(axis=0) - unique.min(axis=0) + 2 * pad
    h, shape_f = grid_layout(extent, rbar, grid)
    with np.errstate(all="ignore"):
        too_big = not np.all(np.isfinite(shape_f)) or not float(np.prod(shape_f)) <= 1e18
    if too_big:
        shape = tuple(int(min(v, 2**62)) if np.isfinite(v) else 2**62 for v in shape_f)
        nodes = GRID_NODES_CAP
    else:
        shape = tuple(int(v) for v in shape_f)
        nodes = int(np.prod(np.asarray(shape, dtype=np.float64)))
    omega = _omega_nodes(unique, tree, radii, k, b, density.cutoff, h, rng, nodes)
    box = int(min(2 * pad / h + 1, 1e6))
    return GridEstimate(
        points=int(pts.shape[0]),
        distinct_points=n,
        mean_radius=rbar,
        b=float(b),
        spacing=h,
        shape=shape,
        grid_nodes=nodes,
        omega_nodes=omega,
        omega_exact_radii=exact,
        seconds=round(time.perf_counter() - t0, 4),
        gaussian_box=box,
    )


def _omega_nodes(unique, tree, radii, k, b, cutoff, h, rng, grid_nodes) -> int:
    """Nodes of the grid in Ω, by importance sampling of vol(Ω) (module doc)."""
    n = unique.shape[0]
    known = radii[np.isfinite(radii)]
    level = math.log(1.0 / cutoff) / b  # d² - r² beyond which a Gaussian is cut off
    r99 = float(np.quantile(known, 0.99))
    big_r = math.sqrt(r99 * r99 + level)
    span = float(np.max(np.ptp(unique, axis=0)))
    if not math.isfinite(big_r) or not math.isfinite(h) or h <= 0 or big_r > 1e6 * max(span, r99, 1e-300):
        # a Gaussian reaching a million times across the cloud (a tiny b): Ω fills the box
        return int(grid_nodes)
    m = OMEGA_SAMPLES
    centres = rng.integers(0, n, size=m)
    direction = rng.normal(size=(m, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    offsets = direction * (big_r * rng.random(m) ** (1.0 / 3.0))[:, None]
    x = unique[centres] + offsets
    # how much work the neighbour lists are; a huge R (tiny b) means Ω fills the box
    probe = tree.query_ball_point(x[:50], big_r, return_length=True)
    per = float(np.mean(probe))
    if per * m > MAX_PAIR_WORK:
        m = max(200, int(MAX_PAIR_WORK / per))
        x = x[:m]
    if per > MAX_PAIR_WORK / 200:
        return int(grid_nodes)  # no cheap estimate: the whole box (an upper bound)
    from scipy.spatial import cKDTree

    pairs = cKDTree(x).sparse_distance_matrix(tree, big_r, output_type="ndarray")
    owner = pairs["i"].astype(np.int64)
    flat = pairs["j"].astype(np.int64)
    lengths = np.bincount(owner, minlength=m)
    missing = np.unique(flat[~np.isfinite(radii[flat])])
    if missing.size:
        radii[missing] = _knn_mean(tree, unique[missing], k)
    d2 = pairs["v"] ** 2
    excess = d2 - radii[flat] ** 2
    with np.errstate(over="ignore"):
        contrib = np.where(excess < level, np.exp(-b * np.minimum(excess, level)), 0.0)
    phi = np.bincount(owner, weights=contrib, minlength=m)
    inside = phi >= 1.0
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        ball = 4.0 / 3.0 * np.pi * np.float64(big_r) ** 3
        weight = np.where(lengths > 0, n * ball / np.maximum(lengths, 1), 0.0)
        volume = float(np.mean(np.where(inside, weight, 0.0)))
        nodes = volume / np.float64(h) ** 3
    if not math.isfinite(nodes):
        return int(grid_nodes)
    return int(min(grid_nodes, round(nodes)))


def costs(grid: GridEstimate, eigen: EigenParams, settings) -> Estimate:
    """Memory and time of the eigensolve from the nodes in Ω (linear models of the settings)."""
    n = grid.omega_nodes
    memory = eigensolve_memory_mb(n, eigen.k, settings.estimate_base_mb, settings.estimate_mb_per_node)
    # the density stage: φ and its accumulator on the whole box, and the chunks of Gaussian boxes
    # (``volseg.density`` evaluates at most 16 M node values at a time)
    entries = min(16e6, float(grid.distinct_points) * float(grid.gaussian_box) ** 3)
    density_mb = settings.estimate_base_mb + (3 * 8 * entries + 3 * 8 * float(grid.grid_nodes)) / 2**20
    seconds = settings.estimate_seconds_per_node * n
    return Estimate(grid=grid, memory_mb=max(memory, density_mb), eigensolve_seconds=seconds)


def violations(est: Estimate, spec: Spec, settings) -> list[str]:
    """Every limit the estimate exceeds, as sentences ([] when it fits)."""
    out = []
    g = est.grid
    if g.grid_nodes >= GRID_NODES_CAP:  # past counting: the sizes that follow from it mean nothing
        return [f"the grid would have more than {GRID_NODES_CAP:,} nodes (spacing {g.spacing:.4g}), more than "
                f"spec.grid.max_nodes = {spec.grid.max_nodes:,}"]
    if g.grid_nodes > spec.grid.max_nodes:
        out.append(
            f"the grid would have {g.grid_nodes:,} nodes ({'x'.join(map(str, g.shape))}, spacing {g.spacing:.4g}), "
            f"more than spec.grid.max_nodes = {spec.grid.max_nodes:,}"
        )
    if g.omega_nodes > settings.max_omega_nodes:
        out.append(
            f"about {g.omega_nodes:,} grid nodes would be in Ω, more than the limit of "
            f"{settings.max_omega_nodes:,} (VOLSEG_MAX_OMEGA_NODES)"
        )
    if est.memory_mb > settings.worker_memory_mb:
        out.append(
            f"the job would need about {est.memory_mb:,.0f} MB, more than a worker's budget of "
            f"{settings.worker_memory_mb:,} MB (VOLSEG_WORKER_MEMORY_MB)"
        )
    if est.eigensolve_seconds > settings.eigensolve_soft_time_limit:
        out.append(
            f"the eigensolve would take about {est.eigensolve_seconds:,.0f} s, more than its time limit of "
            f"{settings.eigensolve_soft_time_limit:g} s (VOLSEG_EIGENSOLVE_SOFT_TIME_LIMIT)"
        )
    return out


def exact_violations(omega_nodes: int, eigen: EigenParams, settings) -> list[str]:
    """The eigensolve stage's own check, with the exact nodes in Ω."""
    g = GridEstimate(0, 0, 0.0, 0.0, 0.0, (0, 0, 0), 0, int(omega_nodes), True, 0.0)
    est = costs(g, eigen, settings)
    out = []
    if omega_nodes > settings.max_omega_nodes:
        out.append(
            f"the grid has {omega_nodes:,} nodes in Ω, more than the limit of {settings.max_omega_nodes:,} "
            "(VOLSEG_MAX_OMEGA_NODES)"
        )
    if est.memory_mb > settings.worker_memory_mb:
        out.append(
            f"the eigensolve of {omega_nodes:,} nodes would need about {est.memory_mb:,.0f} MB, more than a "
            f"worker's budget of {settings.worker_memory_mb:,} MB (VOLSEG_WORKER_MEMORY_MB)"
        )
    return out


# --------------------------------------------------------------------------- cached, for the API


def grid_estimate_cached(redis_client, prefix: str, grid_key: str, load_points, density, grid) -> GridEstimate:
    """:func:`estimate_grid`, cached in Redis under the grid key (same cloud and grid → same estimate)."""
    key = f"{prefix}:estimate:{RECIPE}:{grid_key}"
    raw = None
    try:
        raw = redis_client.get(key)
    except Exception:  # the cache is an optimisation; Redis errors surface elsewhere
        raw = None
    if raw:
        try:
            return GridEstimate.from_dict(json.loads(raw))
        except (ValueError, TypeError, KeyError):
            pass
    est = estimate_grid(load_points(), density, grid)
    d = asdict(est)
    d["shape"] = list(est.shape)
    try:
        redis_client.set(key, json.dumps(d), ex=24 * 3600)
    except Exception:
        pass
    return est


_flights: dict[str, threading.Lock] = {}
_flights_guard = threading.Lock()


def single_flight(key: str, fn):
    """Run ``fn`` once at a time per ``key`` in this process (50 jobs on one cloud: one estimate)."""
    with _flights_guard:
        lock = _flights.setdefault(key, threading.Lock())
    with lock:
        try:
            return fn()
        finally:
            with _flights_guard:
                if len(_flights) > 1000:
                    _flights.clear()
