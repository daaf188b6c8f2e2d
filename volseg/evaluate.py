"""Evaluation on the Princeton Segmentation Benchmark (PSB): ``volseg evaluate``.

For every benchmark model (an ``.off`` mesh and its human ``.seg`` files):

1. the mesh vertices are the point cloud (the paper's Table 1 has as many particles as
   vertices), optionally with Gaussian noise of a given fraction of the bounding-box
   diagonal;
2. density and eigen stage (:mod:`volseg.pipeline`), **once per model**, cached on disk
   under ``cache_dir`` keyed by the stage keys of :mod:`volseg.params` (content hash of
   the points and the canonical parameters), so a re-run or another protocol, K or
   segmentation setting costs only segmentations;
3. segmentation of the points (:func:`volseg.segment.segment_eigenfunctions`);
4. point labels → face labels by majority of the three corners
   (:func:`volseg.mesh.vertex_labels_to_faces`), every label split into its
   edge-connected parts (:func:`volseg.mesh.split_into_connected_parts`) — the
   benchmark's own pre-processing of algorithm output;
5. the four PSB metrics (:mod:`volseg.metrics`) against every human segmentation.

Protocols (``docs/psb_metrics.md`` §5):

* ``auto`` — the method chooses K (``regions="auto"``); its one segmentation of a model
  is compared with every human segmentation of the model;
* ``by-segmentation`` — for each human segmentation j, K = its number of segments and
  the segmentation with that K is compared with segmentation j only.

Every K of a model comes from one hierarchy of recursive splits
(``SegmentationParams.algorithm = "recursive"``, :data:`BENCHMARK_SEGMENTATION`), K = 2
and 4 included: the paper's Algorithms 1 and 2, the default of ``volseg segment`` and the
service for those K, see the eigenfunctions only (no thickness channel), score worse on
four of the five by-segmentation averages and can leave a phase empty (docs/evaluation.md);
``volseg evaluate --algorithm paper`` measures them.

Per model the values are averaged over the comparisons (CD skipped where undefined),
then over models (plain mean) and per category.  :func:`result_table` prints them like
the paper's Table 3, :func:`run_benchmark` returns everything as a JSON-able dict, and
:func:`render_model` draws a model's segmentation and first eigenfunctions as a PNG.
When the eigen stage fails on a cloud the harness retries (:func:`_stages`): the
unknowns of the nodes of Ω only (:func:`_eigen_inner_unknowns`), then other grids; the
record of every model says which one ran.  See docs/evaluation.md for the numbers.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import logging
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from .errors import NumericalError, VolsegError
from .mesh import TriMesh, read_off_mesh, read_seg, split_into_connected_parts, vertex_labels_to_faces
from .metrics import METRIC_NAMES, MeshMetricsContext, evaluate_pair
from .cli_core import HelpFormatter, add_conductivity_options, add_segment_options, at_least_one, prepare_outputs, segment_params
from .params import DensityParams, EigenParams, GridParams, SegmentationParams, eigen_key, grid_key, stage_key
from .sampling import surface_gap_samples

log = logging.getLogger(__name__)

__all__ = [
    "BenchmarkModel",
    "BenchmarkConfig",
    "StageCache",
    "load_models",
    "noisy_points",
    "face_segmentation",
    "score_point_labels",
    "score_segmentation",
    "evaluate_model",
    "run_benchmark",
    "summarise",
    "format_table",
    "register",
]

#: Metrics shown in the Table-3-like summary (CE = GCE of the area variant, the one the
#: benchmark plots; see docs/psb_metrics.md §4).
TABLE_METRICS = ("CD", "HD", "HD_Rm", "HD_Rf", "RI_error", "GCE_areaset", "LCE_areaset")
TABLE_HEADERS = {
    "CD": "Cut Discrepancy",
    "HD": "Hamming",
    "HD_Rm": "Hamming Rm",
    "HD_Rf": "Hamming Rf",
    "RI_error": "Rand Index error",
    "GCE_areaset": "GCE",
    "LCE_areaset": "LCE",
}
PROTOCOLS = ("auto", "by-segmentation")

#: Grid of the benchmark runs: coarser than the default 0.85 r̄ (a median of 1.8 grid nodes in Ω
#: per point on the PSB models instead of about 2.5), which roughly halves the eigen stage.
BENCHMARK_SPACING_FACTOR = 1.0
#: Eigenpairs of the benchmark runs (λ0 and 15 non-constant modes).
BENCHMARK_K = 16


def _benchmark_solver() -> str:
    """ARPACK + PARDISO where PARDISO exists: one solver, so a failing model fails fast (no slow fallbacks)."""
    return "arpack-pardiso" if importlib.util.find_spec("pypardiso") is not None else "auto"


# ----------------------------------------------------------------------------- data


@dataclass
class BenchmarkModel:
    """One PSB model: its mesh and its human segmentations (face labels as in the files)."""

    model_id: str
    category: str
    mesh: TriMesh
    human: list[np.ndarray]
    human_names: list[str] = field(default_factory=list)

    @property
    def human_segment_counts(self) -> list[int]:
        return [int(np.unique(h).size) for h in self.human]


def _known_ids(root: Path, known, ids: list[str]) -> list[str]:
    """``ids`` when every one is in ``known`` (the ids of ``root``'s models.csv), else ``unknown_model``."""
    missing = [i for i in ids if i not in known]
    if missing:
        raise VolsegError(f"models not in {root / 'models.csv'}: {', '.join(missing)}", code="unknown_model")
    return ids


def load_models(psb_dir: str | Path, ids: Iterable[str] | None = None) -> list[BenchmarkModel]:
    """Read ``models.csv``, the ``off/<id>.off`` meshes and the ``seg/<id>/<id>_<j>.seg`` files.

    Parameters
    ----------
    psb_dir : path
        The PSB folder (``../shared/data/psb``).
    ids : iterable of str, optional
        Model ids to load (default all, in the order of ``models.csv``).

    Returns
    -------
    list of BenchmarkModel
    """
    root = Path(psb_dir)
    with open(root / "models.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    if ids is not None:
        by_id = {r["model_id"]: r for r in rows}
        rows = [by_id[i] for i in _known_ids(root, by_id, [str(i) for i in ids])]
    models = []
    for r in rows:
        mid = r["model_id"]
        mesh = read_off_mesh(root / "off" / f"{mid}.off")
        seg_files = sorted((root / "seg" / mid).glob(f"{mid}_*.seg"), key=lambda p: int(p.stem.split("_")[1]))
        human = [read_seg(p) for p in seg_files]
        for p, h in zip(seg_files, human):
            if h.shape != (mesh.n_faces,):
                raise VolsegError(f"{p}: {h.shape[0]} labels for {mesh.n_faces} faces", code="bad_labels")
        models.append(BenchmarkModel(mid, r["category"], mesh, human, [p.name for p in seg_files]))
    return models


def noisy_points(points: np.ndarray, fraction: float, seed: int = 0) -> np.ndarray:
    """``points`` plus isotropic Gaussian noise of standard deviation ``fraction`` × bbox diagonal.

    Deterministic for a given ``seed``; ``fraction = 0`` returns the points unchanged.
    """
    pts = np.asarray(points, dtype=np.float64)
    if fraction <= 0:
        return pts
    diagonal = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    rng = np.random.default_rng(seed)
    return pts + rng.standard_normal(pts.shape) * (fraction * diagonal)


def rotated_points(points: np.ndarray, seed: int | None) -> np.ndarray:
    """``points`` turned about their centroid by a uniformly random proper rotation (``seed``; None: unchanged).

    The rotation is :meth:`scipy.spatial.transform.Rotation.random` for ``seed``, so a seed always
    gives the same rotation.  The benchmark's meshes come in their canonical, mostly upright poses,
    axis-parallel to the grid; turning them measures how much a result owes to that pose
    (docs/evaluation-experiments.md, "How much the averages owe to the models' pose").
    """
    pts = np.asarray(points, dtype=np.float64)
    if seed is None:
        return pts
    from scipy.spatial.transform import Rotation

    centre = pts.mean(axis=0)
    return (pts - centre) @ Rotation.random(random_state=int(seed)).as_matrix().T + centre


def holed_points(points: np.ndarray, holes: int, radius: float, seed: int = 0) -> np.ndarray:
    """The indices of ``points`` that ``holes`` round holes leave: the points within ``radius`` × the
    bounding-box diagonal of any of ``holes`` centres (points drawn at random, ``seed``) are gone.

    A real scan of a closed surface misses patches the scanner did not see (the base of the
    Stanford bunny, patches of the Cyberware horse); punching holes in the benchmark's closed
    models measures what such holes cost (docs/evaluation.md, "Holes").  ``holes = 0`` keeps
    every point.
    """
    pts = np.asarray(points, dtype=np.float64)
    if holes <= 0 or radius <= 0:
        return np.arange(pts.shape[0])
    from scipy.spatial import cKDTree

    diagonal = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    rng = np.random.default_rng(seed)
    centres = pts[rng.choice(pts.shape[0], size=min(int(holes), pts.shape[0]), replace=False)]
    near, _ = cKDTree(centres).query(pts, k=1)
    return np.flatnonzero(near > radius * diagonal)


def benchmark_points(model: "BenchmarkModel", config: "BenchmarkConfig") -> np.ndarray:
    """The point cloud a benchmark run gives the pipeline for ``model``: its mesh vertices with the noise of
    ``config`` (seed ``config.seed`` + model id), then turned by its rotation (seed ``config.rotation`` +
    model id) when one is set; with ``config.surface_samples`` the points a mesh upload adds on the faces
    follow the vertices (the first ``model.mesh.n_vertices`` points are always the vertices)."""
    points = noisy_points(model.mesh.vertices, config.noise, config.seed + int(model.model_id))
    points = rotated_points(points, None if config.rotation is None else config.rotation + int(model.model_id))
    if config.surface_samples:
        samples = surface_gap_samples(points, model.mesh.faces)
        points = np.concatenate([points, samples.points]) if samples.points.shape[0] else points
    return points


def benchmark_cloud(model: "BenchmarkModel", config: "BenchmarkConfig") -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`benchmark_points` with the holes of ``config`` punched (:func:`holed_points`, seed
    ``config.seed`` + model id); for every vertex of the mesh the point whose label it takes (its own, or
    in a hole the nearest point left); and how many points the holes took."""
    points = benchmark_points(model, config)
    n = model.mesh.n_vertices
    if config.holes <= 0:
        return points, np.arange(n), 0
    kept = holed_points(points, config.holes, config.hole_radius, config.seed + int(model.model_id))
    from scipy.spatial import cKDTree

    _, vertex_point = cKDTree(points[kept]).query(points[:n], k=1)
    return points[kept], np.asarray(vertex_point, dtype=np.int64), int(points.shape[0] - kept.size)


# ----------------------------------------------------------------------------- cache


class StageCache:
    """Density and eigen stage results on disk, keyed like the service's artifact store.

    The key of a model's eigen stage is ``eigen_key(grid_key(cloud_id, density, grid),
    eigen)`` (:mod:`volseg.params`), with ``cloud_id`` the SHA-256 of the points
    (:func:`volseg.io.cloud_id`), so a cached result is reused exactly when the points
    and every parameter that shapes it are the same.  Each entry is a directory
    ``<root>/<key[:24]>/{density,eigen}`` in the format of
    :func:`volseg.cli_core.save_result` (``*.npy`` + ``meta.json``).

    Parameters
    ----------
    root : path or None
        Cache directory; ``None`` disables caching.
    """

    def __init__(self, root: str | Path | None):
        self.root = None if root is None else Path(root)

    def get(
        self,
        points: np.ndarray,
        density: DensityParams,
        grid: GridParams,
        eigen: EigenParams,
        compute: Callable | None = None,
        variant: str | None = None,
    ):
        """Density and eigen results of ``points`` (computed and stored on a miss).

        ``compute(dens, eigen)`` replaces :func:`volseg.pipeline.compute_eigen`; a
        ``variant`` name then keeps its results apart in the cache.

        Returns
        -------
        dens : DensityResult
        eig : EigenResult
        info : dict
            ``key``, ``cached`` (bool), ``seconds`` (time of this call).
        """
        from .cli_core import load_result, save_result
        from .io import cloud_id
        from .pipeline import DensityResult, EigenResult, compute_density, compute_eigen

        t0 = time.perf_counter()
        key = eigen_key(grid_key(cloud_id(points), density, grid), eigen)
        if variant:
            key = stage_key(variant, key)
        entry = None if self.root is None else self.root / key[:24]
        failed = None if entry is None else entry.with_name(entry.name + ".failed")
        if failed is not None and failed.exists():
            raise NumericalError(f"(cached failure) {failed.read_text()}")
        if entry is not None and (entry / "eigen" / "meta.json").exists():
            try:
                dens = load_result(entry / "density", DensityResult)
                eig = load_result(entry / "eigen", EigenResult)
                return dens, eig, {"key": key, "cached": True, "seconds": time.perf_counter() - t0}
            except (OSError, ValueError, KeyError) as exc:  # a torn entry: recompute
                log.warning("cache entry %s unreadable (%s): recomputing", entry, exc)
        dens = compute_density(points, density, grid)
        try:
            eig = (compute or compute_eigen)(dens, eigen)
        except Exception as exc:  # noqa: BLE001 - solver libraries raise their own types (PyPardisoError, …)
            message = exc.message if isinstance(exc, VolsegError) else f"{type(exc).__name__}: {exc}"
            if failed is not None:
                failed.parent.mkdir(parents=True, exist_ok=True)
                failed.write_text(message)
            raise NumericalError(message) from exc
        if entry is not None:
            tmp = entry.with_name(entry.name + ".tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            save_result(tmp / "density", dens)
            save_result(tmp / "eigen", eig)
            shutil.rmtree(entry, ignore_errors=True)
            tmp.rename(entry)
        return dens, eig, {"key": key, "cached": False, "seconds": time.perf_counter() - t0}


# ----------------------------------------------------------------------------- configuration


#: The segmentation the benchmark runs: the defaults, but recursive splits for K = 2 and 4
#: too, so that every K of the by-segmentation protocol comes from the one hierarchy that
#: also picks the automatic K (see the module docstring).
BENCHMARK_SEGMENTATION = SegmentationParams(regions="auto", algorithm="recursive")


@dataclass(frozen=True)
class BenchmarkConfig:
    """What one benchmark run does to every model.

    Attributes
    ----------
    density, grid, eigen : the stage parameters (``eigen.method`` selects the
        volumetric method or the surface baseline).
    segmentation : SegmentationParams
        Everything but ``regions``, which the protocols set (default
        :data:`BENCHMARK_SEGMENTATION`: recursive splits for every K).
    protocols : tuple of str
        Any of :data:`PROTOCOLS`.
    noise : float
        Standard deviation of the Gaussian noise added to the points, as a fraction of
        the bounding-box diagonal (0 = none).
    seed : int
        Noise seed; model ``m`` uses ``seed + int(m)``.
    rotation : int or None
        When set, every model is turned by a random rotation before the pipeline (seed
        ``rotation + int(m)``, :func:`rotated_points`); None keeps the models' own pose.
    holes : int
        Round holes punched in every cloud (:func:`holed_points`; 0 = none); a vertex in a hole
        takes the label of the nearest point left.
    hole_radius : float
        Their radius, as a fraction of the bounding-box diagonal.
    surface_samples : bool
        Add to the vertices the points a mesh upload gets on its faces where its vertices
        leave gaps (:func:`volseg.sampling.surface_gap_samples`, the service's and the
        CLI's ``mesh='auto'``), and score the labels of the vertices.  Off by default:
        the benchmark's protocol is the vertices alone (the paper's Table 1), and with it
        the method sees the faces.
    inner_unknowns_fallback : bool
        When the eigen stage fails, try again at the same grid with the unknowns of the
        nodes of Ω only (see :func:`_eigen_inner_unknowns`).
    fallback_spacing_factors : tuple of float
        Other grids tried in turn after that, each with both variants (only when
        ``grid`` sets neither ``spacing`` nor ``resolution``).
    """

    density: DensityParams = DensityParams()
    grid: GridParams = GridParams(spacing_factor=BENCHMARK_SPACING_FACTOR)
    eigen: EigenParams = EigenParams(k=BENCHMARK_K, solver=_benchmark_solver())
    segmentation: SegmentationParams = BENCHMARK_SEGMENTATION
    protocols: tuple = PROTOCOLS
    noise: float = 0.0
    seed: int = 0
    rotation: int | None = None
    holes: int = 0
    hole_radius: float = 0.03
    surface_samples: bool = False
    inner_unknowns_fallback: bool = True
    fallback_spacing_factors: tuple = (0.85, 1.2)

    def __post_init__(self):
        # numpy's and scipy's generators take no negative seed: refused here, before any model fails on it
        if self.seed < 0 or (self.rotation is not None and self.rotation < 0):
            raise ValueError(f"the noise seed and the rotation seed must be >= 0 (got {self.seed}, {self.rotation})")
        # a negative noise would silently score the clean points, a NaN fail every model one by one
        if not (np.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"the noise must be a finite fraction >= 0 of the bounding-box diagonal (got {self.noise})")
        if self.holes < 0 or not (np.isfinite(self.hole_radius) and 0 < self.hole_radius < 1):
            raise ValueError(f"the holes must be >= 0 and their radius a fraction in (0, 1) of the bounding-box "
                             f"diagonal (got {self.holes}, {self.hole_radius})")

    def to_dict(self) -> dict:
        return {
            "method": self.eigen.method,
            "noise": self.noise,
            "seed": self.seed,
            "rotation": self.rotation,
            # only when on: the runs made before the option existed read the vertices alone, as the default does
            **({"surface_samples": True} if self.surface_samples else {}),
            **({"holes": self.holes, "hole_radius": self.hole_radius} if self.holes else {}),
            "protocols": list(self.protocols),
            "density": self.density.model_dump(mode="json"),
            "grid": self.grid.model_dump(mode="json"),
            "eigen": self.eigen.model_dump(mode="json"),
            "segmentation": self.segmentation.model_dump(mode="json"),
            "inner_unknowns_fallback": self.inner_unknowns_fallback,
            "fallback_spacing_factors": list(self.fallback_spacing_factors),
        }


def _eigen_inner_unknowns(dens, params: EigenParams):
    """The volumetric eigen stage on the unknowns of the nodes of Ω only (the benchmark's fallback).

    Before :mod:`volseg.fem` took the Gauss-point values from the spline of log φ, the basis
    kept on some PSB clouds, besides one unknown per node of Ω, "lonely" B-splines of
    nodes outside Ω that touched spurious islands of Ω (the spline of φ itself ringing
    around the 1e10 peaks of sparse points; up to 14,000 on a 1,343-point model), with
    masses down to 1e-29 of the median, and every factorisation failed.  That no longer
    happens on the 38 models; the fallback stays for clouds where some other cause leaves
    the factor singular.  Here the unknowns whose
    B-splines include no node of Ω are removed (coefficient 0) and the same eigensolver
    runs on the rest; everything after that is as in
    :func:`volseg.pipeline.compute_eigen`.  Constants are then reproduced only
    approximately (λ0 ≈ 0.005–0.03 λ1 instead of 0), which leaves modes 1, 2, … usable.
    """
    from .eigen import solve_eigenpairs
    from .fem import assemble
    from .pipeline import EigenResult

    t0 = time.perf_counter()
    system = assemble(dens.phi, dens.grid, params)
    inner = np.isin(system.all_index, system.omega_index).astype(np.float64)
    keep = np.asarray(system.extension.T @ inner).ravel() > 0
    idx = np.flatnonzero(keep)
    stiffness = system.stiffness[idx][:, idx].tocsr()
    mass = system.mass[idx][:, idx].tocsr()
    t1 = time.perf_counter()
    vals, vecs_kept, info = solve_eigenpairs(stiffness, mass, params)
    t2 = time.perf_counter()
    vecs = np.zeros((keep.size, vecs_kept.shape[1]))
    vecs[idx] = vecs_kept
    coef_all = system.extension @ vecs
    stats = {
        "nodes_in_omega": int(system.omega_index.shape[0]),
        "unknowns": int(idx.size),
        "lonely_unknowns_dropped": int(keep.size - idx.size),
        "nonzeros": int(stiffness.nnz),
        "seconds_assembly": t1 - t0,
        "seconds_eigensolve": t2 - t1,
        **system.stats,
        **info,
    }
    return EigenResult(
        eigenvalues=vals,
        bspline_index=system.all_index,
        bspline_coefficients=coef_all,
        omega_index=system.omega_index,
        node_values=system.values_at_nodes(coef_all, dens.grid),
        point_values=system.values_at_points(coef_all, dens.grid, dens.points)[dens.inverse],
        tangential_fraction=system.tangential_fraction(vecs, vals),
        grid=dens.grid,
        stats=stats,
    )


def _stages(points: np.ndarray, config: BenchmarkConfig, cache: StageCache):
    """Density and eigen stage of one cloud, with the fallbacks of ``config`` when the eigen stage fails."""
    grids = [config.grid]
    if config.grid.spacing is None and config.grid.resolution is None:
        grids += [
            config.grid.model_copy(update={"spacing_factor": f})
            for f in config.fallback_spacing_factors
            if f != config.grid.spacing_factor
        ]
    variants = [None]
    if config.inner_unknowns_fallback and config.eigen.method == "volumetric":
        variants.append("inner-unknowns")
    attempts = [(grid, variant) for grid in grids for variant in variants]
    failures = []
    for grid, variant in attempts:
        try:
            compute = _eigen_inner_unknowns if variant == "inner-unknowns" else None
            dens, eig, info = cache.get(points, config.density, grid, config.eigen, compute=compute, variant=variant)
            info.update(spacing_factor=grid.spacing_factor, variant=variant or "standard", failures=failures)
            return dens, eig, info
        except NumericalError as exc:
            log.warning("eigen stage failed (spacing factor %g, %s): %s", grid.spacing_factor, variant or "standard",
                        exc.message)
            failures.append({"spacing_factor": grid.spacing_factor, "variant": variant or "standard",
                             "error": exc.message[:300]})
    raise NumericalError("eigen stage failed in every attempt: " + "; ".join(f["error"] for f in failures))


# ----------------------------------------------------------------------------- scoring


def face_segmentation(mesh: TriMesh, point_labels: np.ndarray) -> np.ndarray:
    """Vertex labels → face labels (majority of the corners) → every label split into its edge-connected parts."""
    return split_into_connected_parts(mesh, vertex_labels_to_faces(mesh, point_labels))


def _mean_metrics(rows: Sequence[dict]) -> dict:
    """Per-metric mean over comparisons; None values (undefined CD) are skipped."""
    out = {}
    for name in METRIC_NAMES:
        vals = [r[name] for r in rows if r.get(name) is not None and np.isfinite(r[name])]
        out[name] = float(np.mean(vals)) if vals else None
    return out


def score_segmentation(context: MeshMetricsContext, faces: np.ndarray, references: Sequence) -> list[dict]:
    """The PSB metrics of one face segmentation against each reference (prepared or raw labels)."""
    evaluated = context.prepare(faces)
    return [evaluate_pair(context, evaluated, ref) for ref in references]


def score_point_labels(context: MeshMetricsContext, mesh: TriMesh, point_labels: np.ndarray,
                       references: Sequence) -> dict:
    """The PSB metrics of one labelling of the mesh's vertices, averaged over the references: the
    benchmark's pipeline (:func:`face_segmentation`, :func:`score_segmentation`, the mean)."""
    return _mean_metrics(score_segmentation(context, face_segmentation(mesh, point_labels), references))


def evaluate_model(
    model: BenchmarkModel,
    config: BenchmarkConfig = BenchmarkConfig(),
    cache: StageCache | None = None,
    keep_labels: bool = False,
) -> dict:
    """Run the pipeline on one benchmark model and score it with every protocol of ``config``.

    Returns
    -------
    dict
        ``model_id``, ``category``, ``points``, ``faces``, ``human`` (segment counts of
        the human segmentations), ``eigen`` (cache key, cached, grid, seconds, stage
        stats), and per protocol ``{"metrics": per-model means, "regions": …,
        "segments": segments after the benchmark's split into connected parts,
        "seconds": …}``; with ``keep_labels`` also ``point_labels`` per protocol request.
    """
    from .segment import segment_eigenfunctions_many

    cache = cache if cache is not None else StageCache(None)
    t0 = time.perf_counter()
    points, vertex_point, in_holes = benchmark_cloud(model, config)
    dens, eig, info = _stages(points, config, cache)
    t1 = time.perf_counter()
    counts = model.human_segment_counts
    requests: list = []
    if "auto" in config.protocols:
        requests.append("auto")
    if "by-segmentation" in config.protocols:
        requests += sorted(set(min(c, 64) for c in counts if c >= 2))
    seg_results = segment_eigenfunctions_many(dens, eig, config.segmentation, requests) if requests else []
    by_request = dict(zip(requests, seg_results))
    t2 = time.perf_counter()

    context = MeshMetricsContext(model.mesh)
    humans = [context.prepare(h) for h in model.human]
    # the vertices' labels (surface samples, if any, come after them; a vertex in a hole takes its nearest point's)
    faces_of = {r: face_segmentation(model.mesh, res.labels[vertex_point]) for r, res in by_request.items()}
    record = {
        "model_id": model.model_id,
        "category": model.category,
        "points": int(model.mesh.n_vertices),
        "surface_samples": int(points.shape[0] + in_holes - model.mesh.n_vertices),
        **({"points_in_holes": in_holes} if config.holes else {}),
        "faces": int(model.mesh.n_faces),
        "human": counts,
        "eigen": {
            "key": info["key"],
            "cached": info["cached"],
            "spacing_factor": info["spacing_factor"],
            "variant": info["variant"],
            "failures": info["failures"],
            "nodes_in_omega": int(eig.omega_index.shape[0]),
            "eigenvalues": [float(v) for v in eig.eigenvalues],
            "seconds": info["seconds"],
        },
    }
    if "auto" in by_request:
        res = by_request["auto"]
        rows = score_segmentation(context, faces_of["auto"], humans)
        record["auto"] = {
            "metrics": _mean_metrics(rows),
            "regions": int(res.stats["regions_found"]),
            "region_points": [int(r["points"]) for r in res.regions],
            "parts": int(res.stats["parts"]),
            "segments": int(np.unique(faces_of["auto"]).size),
            "modes": res.modes,
            "cleanup": res.stats["cleanup"],
            "refine": res.stats["refine"],
            "thickness": res.stats["thickness"],
            "part_merge": res.stats["part_merge"],
            "sub_parts": res.stats["sub_parts"],
        }
    if "by-segmentation" in config.protocols:
        rows, per_seg = [], []
        for j, (h, c) in enumerate(zip(humans, counts)):
            if c < 2:  # a one-segment human segmentation: the trivial answer
                faces = np.zeros(model.mesh.n_faces, dtype=np.int64)
            else:
                faces = faces_of[min(c, 64)]
            row = evaluate_pair(context, context.prepare(faces), h)
            rows.append(row)
            per_seg.append({"human": j, "K": c, "segments": int(np.unique(faces).size)})
        record["by-segmentation"] = {
            "metrics": _mean_metrics(rows),
            "requests": [
                {"K": r, "regions": int(by_request[r].stats["regions_found"]), "parts": int(by_request[r].stats["parts"]),
                 "segments": int(np.unique(faces_of[r]).size)}
                for r in requests if r != "auto"
            ],
            "per_segmentation": per_seg,
        }
    t3 = time.perf_counter()
    record["seconds"] = {"stages": t1 - t0, "segmentation": t2 - t1, "scoring": t3 - t2, "total": t3 - t0}
    if keep_labels:
        record["point_labels"] = {str(r): res.labels for r, res in by_request.items()}
    return record


# ----------------------------------------------------------------------------- whole benchmark


def _evaluate_one(args) -> dict:
    psb_dir, model_id, config, cache_root = args
    model = load_models(psb_dir, [model_id])[0]
    try:
        return evaluate_model(model, config, StageCache(cache_root))
    except Exception as exc:  # noqa: BLE001 - one failing model must not end the benchmark run
        message = exc.message if isinstance(exc, VolsegError) else f"{type(exc).__name__}: {exc}"
        log.error("model %s failed: %s", model_id, message)
        return {"model_id": model.model_id, "category": model.category, "error": message}


def benchmark_ids(psb_dir: str | Path, ids: Iterable[str] | None = None) -> list[str]:
    """The model ids of ``psb_dir``'s ``models.csv`` (all, or ``ids`` each once, in their order).

    Raises
    ------
    VolsegError
        ``unknown_model`` for an id the benchmark does not hold, before any model is read.
    """
    root = Path(psb_dir)
    with open(root / "models.csv", newline="") as fh:
        all_ids = [r["model_id"] for r in csv.DictReader(fh)]
    if ids is None:
        return all_ids
    return _known_ids(root, set(all_ids), list(dict.fromkeys(str(i) for i in ids)))


def run_benchmark(
    psb_dir: str | Path,
    config: BenchmarkConfig = BenchmarkConfig(),
    ids: Iterable[str] | None = None,
    cache_dir: str | Path | None = None,
    jobs: int = 1,
    progress: Callable[[int, int, dict], None] | None = None,
) -> dict:
    """Evaluate ``config`` on the models of ``psb_dir`` (all, or ``ids``).

    Parameters
    ----------
    psb_dir : path
        The PSB folder (``models.csv``, ``off/``, ``seg/``).
    config : BenchmarkConfig
    ids : iterable of str, optional
    cache_dir : path, optional
        Stage cache (see :class:`StageCache`); None = no cache.
    jobs : int
        Models evaluated in parallel (processes).
    progress : callable, optional
        ``progress(done, total, record)`` after every model.

    Returns
    -------
    dict
        ``config``, ``models`` (one record per model, see :func:`evaluate_model`),
        ``summary`` (see :func:`summarise`), ``human`` (the human-vs-human averages of
        the same models, from ``reference_metrics/summary_by_model.csv`` when present)
        and ``seconds``.
    """
    t0 = time.perf_counter()
    root = Path(psb_dir)
    ids = benchmark_ids(root, ids)
    tasks = [(str(root), mid, config, None if cache_dir is None else str(cache_dir)) for mid in ids]
    records: list[dict] = []
    if jobs > 1 and len(tasks) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # Spawned, not forked: a fork copies the parent's locks as they are at that instant, and a
        # parent with threads (a pytest-xdist worker's I/O thread, a BLAS pool, a log handler) can
        # leave one held in the child, which then waits for ever.
        spawn = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=jobs, mp_context=spawn) as pool:
            for rec in pool.map(_evaluate_one, tasks):
                records.append(rec)
                if progress is not None:
                    progress(len(records), len(tasks), rec)
    else:
        for task in tasks:
            rec = _evaluate_one(task)
            records.append(rec)
            if progress is not None:
                progress(len(records), len(tasks), rec)
    return {
        "config": config.to_dict(),
        "models": records,
        "summary": summarise(records, config.protocols),
        "human": human_reference(root, ids),
        "seconds": time.perf_counter() - t0,
    }


def summarise(records: Sequence[dict], protocols: Sequence[str] = PROTOCOLS) -> dict:
    """Plain means over models (and per category) of the per-model metric means.

    Returns
    -------
    dict
        Per protocol: ``all`` (metric → mean, plus ``models``, the models averaged,
        and ``mean_regions``/``mean_segments`` for ``auto``) and ``by_category``
        (category → the same).
    """
    out = {}
    for proto in protocols:
        ok = [r for r in records if proto in r]
        entry = {"all": _average(ok, proto), "by_category": {}}
        for cat in sorted({r["category"] for r in ok}, key=lambda c: [r["category"] for r in ok].index(c)):
            entry["by_category"][cat] = _average([r for r in ok if r["category"] == cat], proto)
        entry["failed"] = [r["model_id"] for r in records if proto not in r]
        out[proto] = entry
    return out


def _average(records: Sequence[dict], proto: str) -> dict:
    out = _mean_metrics([r[proto]["metrics"] for r in records])
    out["models"] = len(records)
    if proto == "auto" and records:
        out["mean_regions"] = float(np.mean([r[proto]["regions"] for r in records]))
        out["mean_segments"] = float(np.mean([r[proto]["segments"] for r in records]))
    return out


def human_reference(psb_dir: str | Path, ids: Sequence[str]) -> dict | None:
    """Mean over ``ids`` of the benchmark's per-model human-vs-human values (None if the file is absent)."""
    path = Path(psb_dir) / "reference_metrics" / "summary_by_model.csv"
    if not path.exists():
        return None
    with open(path, newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["kind"] == "human" and r["model_id"] in set(ids)]
    out = {}
    for name in METRIC_NAMES:
        vals = [float(r[name]) for r in rows if r.get(name)]
        out[name] = float(np.mean(vals)) if vals else None
    out["models"] = len(rows)
    return out


#: The VPCMS paper's Table 3 (its 26 PSB models; CE as printed).
PAPER_TABLE3 = {"CD": 0.331, "HD": 0.145, "RI_error": 0.195, "GCE_areaset": 0.096}


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.3f}"


def format_table(rows: Sequence[tuple[str, dict]], categories: dict | None = None) -> str:
    """A Markdown table like the paper's Table 3: one row per (label, metric dict)."""
    head = "| | " + " | ".join(TABLE_HEADERS[m] for m in TABLE_METRICS) + " | models |"
    lines = [head, "|---" * (len(TABLE_METRICS) + 2) + "|"]
    for label, vals in rows:
        n = vals.get("models", "")
        lines.append(f"| {label} | " + " | ".join(_fmt(vals.get(m)) for m in TABLE_METRICS) + f" | {n} |")
    if categories:
        lines += ["", "| category | " + " | ".join(TABLE_HEADERS[m] for m in TABLE_METRICS) + " | models |",
                  "|---" * (len(TABLE_METRICS) + 2) + "|"]
        for cat, vals in categories.items():
            lines.append(f"| {cat} | " + " | ".join(_fmt(vals.get(m)) for m in TABLE_METRICS) + f" | {vals.get('models', '')} |")
    return "\n".join(lines)


def _variant(config: dict) -> list[str]:
    """What sets a run apart from a clean one of the vertices in the models' own pose, in words."""
    noise = config.get("noise") or 0.0
    rotation = config.get("rotation")
    holes = config.get("holes") or 0
    return ([f"noise {100 * noise:g} %"] * bool(noise) + [f"rotated (seed {rotation})"] * (rotation is not None)
            + [f"{holes} holes of {100 * config.get('hole_radius', 0):g} %"] * bool(holes)
            + ["surface samples"] * bool(config.get("surface_samples")))


def _result_rows(result: dict) -> list[tuple[str, dict]]:
    method = result["config"]["method"]
    suffix = "".join(f", {v}" for v in _variant(result["config"]))
    rows = []
    for proto, entry in result["summary"].items():
        extra = ""
        if proto == "auto" and entry["all"].get("mean_regions") is not None:
            extra = f", mean K {entry['all']['mean_regions']:.1f}"
        if proto == "by-segmentation" and result["config"]["segmentation"].get("algorithm") == "paper":
            extra = ", Algorithms 1/2 for K = 2, 4"  # not the benchmark's hierarchy for those K
        rows.append((f"volseg {method}, {proto}{suffix}{extra}", entry["all"]))
    return rows


def result_table(result: dict | Sequence[dict], categories: str | None = "auto") -> str:
    """The table of one or more :func:`run_benchmark` results: each protocol, the human reference, the paper.

    With several results (e.g. both methods, or with and without noise) their rows come one
    after the other and the per-category table is that of the first.
    """
    results = [result] if isinstance(result, dict) else list(result)
    rows = [row for r in results for row in _result_rows(r)]
    if results[0].get("human"):
        rows.append(("human vs human (same models)", results[0]["human"]))
    rows.append(("paper, Table 3 (26 models)", PAPER_TABLE3))
    summary = results[0]["summary"]
    cats = summary[categories]["by_category"] if categories in summary else None
    return format_table(rows, cats)


#: the metrics :func:`compare_results` compares (both consistency-error variants)
COMPARE_METRICS = ("CD", "HD", "RI_error", "GCE_facecount", "LCE_facecount", "GCE_areaset", "LCE_areaset")
COMPARE_HEADERS = {"CD": "CD", "HD": "HD", "RI_error": "1−RI", "GCE_facecount": "GCE (face count)",
                   "LCE_facecount": "LCE (face count)", "GCE_areaset": "GCE (area)", "LCE_areaset": "LCE (area)"}


def compare_results(
    a: dict,
    b: dict,
    ids: Iterable[str] | None = None,
    resamples: int = 10000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict:
    """Paired comparison of two :func:`run_benchmark` results, model by model.

    For each protocol both results hold and each metric, the per-model scores of ``a`` and
    ``b`` are paired by model id (the models both scored, and where both values are defined:
    CD can be undefined), and the mean difference ``a − b`` (negative: ``a`` better, every
    metric is an error) is given with a percentile bootstrap interval over the models:
    ``resamples`` draws of the models with replacement, the same draw for both results, so
    that what the models have in common (a hard model is hard for both) cancels.  The
    interval says how far the difference of the averages depends on which models the
    benchmark happens to hold; it does not cover what a re-run on another grid would move
    (``benchmarks/bench_grid_sensitivity.py``).

    Parameters
    ----------
    a, b : dict
        Results as :func:`run_benchmark` returns them (or their ``-o`` JSON).
    ids : iterable of str, optional
        Compare only these models (default: every model both results hold).
    resamples : int
        Bootstrap draws.
    confidence : float
        Coverage of the interval (0.95: the 2.5 and 97.5 percentiles).
    seed : int
        Seed of the draws (the same seed gives the same interval).

    Returns
    -------
    dict
        protocol → metric → ``models`` (pairs compared), ``a``, ``b`` (their means),
        ``difference`` (mean of a − b), ``low``, ``high`` (the interval), ``a_better``,
        ``b_better`` (models where a's error is lower, higher).
    """
    keep = None if ids is None else {str(i) for i in ids}
    by_id = [{m["model_id"]: m for m in r["models"] if keep is None or m["model_id"] in keep} for r in (a, b)]
    common = [mid for mid in by_id[0] if mid in by_id[1]]
    rng = np.random.default_rng(seed)
    tail = 100.0 * (1.0 - confidence) / 2.0
    out: dict = {}
    for proto in PROTOCOLS:
        pairs = [(by_id[0][mid][proto]["metrics"], by_id[1][mid][proto]["metrics"]) for mid in common
                 if proto in by_id[0][mid] and proto in by_id[1][mid]]
        if not pairs:
            continue
        out[proto] = {}
        for metric in COMPARE_METRICS:
            values = np.array([(x[metric], y[metric]) for x, y in pairs
                               if x.get(metric) is not None and y.get(metric) is not None], dtype=np.float64)
            if values.size == 0:
                continue
            diff = values[:, 0] - values[:, 1]
            draws = diff[rng.integers(0, diff.size, size=(int(resamples), diff.size))].mean(axis=1)
            low, high = np.percentile(draws, [tail, 100.0 - tail])
            out[proto][metric] = {
                "models": int(diff.size),
                "a": float(values[:, 0].mean()),
                "b": float(values[:, 1].mean()),
                "difference": float(diff.mean()),
                "low": float(low),
                "high": float(high),
                "a_better": int(np.count_nonzero(diff < 0)),
                "b_better": int(np.count_nonzero(diff > 0)),
            }
    return out


def comparison_table(comparison: dict, names: tuple[str, str] = ("A", "B"), confidence: float = 0.95) -> str:
    """A Markdown table of :func:`compare_results`: one row per protocol and metric."""
    a, b = names
    lines = [f"| protocol | metric | {a} | {b} | {a} − {b} | {100 * confidence:g} % interval | "
             f"{a} better / {b} better | models |",
             "|---" * 8 + "|"]
    for proto, metrics in comparison.items():
        for metric, c in metrics.items():
            lines.append(f"| {proto} | {COMPARE_HEADERS[metric]} | {c['a']:.4f} | {c['b']:.4f} | {c['difference']:+.4f} | "
                         f"[{c['low']:+.4f}, {c['high']:+.4f}] | {c['a_better']} / {c['b_better']} | {c['models']} |")
    return "\n".join(lines)


def _json_default(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    raise TypeError(type(v).__name__)


# ----------------------------------------------------------------------------- pictures


def _principal_frame(points: np.ndarray) -> np.ndarray:
    """Points in their principal axes (largest spread first), signs fixed by the third moment."""
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    coords = centred @ vt.T
    skew = np.sign(np.sum(coords**3, axis=0))
    return coords * np.where(skew == 0, 1.0, skew)


def render_figure(
    points: np.ndarray,
    labels: np.ndarray,
    point_values: np.ndarray | None,
    path: str | Path,
    title: str = "",
    human: np.ndarray | None = None,
    modes: Sequence[int] = (1, 2, 3),
) -> Path:
    """A PNG like the paper's figures: the segmentation (two views), optionally a human segmentation,
    and the first eigenfunctions on the points.

    Rendered headless with matplotlib's Agg backend; points are drawn back to front along
    the viewing axis so nearer points cover farther ones.

    Parameters
    ----------
    points : (N, 3) array
    labels : (N,) int array
        Region of every point.
    point_values : (N, k) array or None
        Eigenfunctions at the points (column j = mode j, 0 the constant one).
    path : path
        The PNG to write.
    title : str
    human : (N,) int array, optional
        A human segmentation carried to the points, drawn beside ours.
    modes : sequence of int
        Eigenfunctions drawn (1-based over the non-constant ones).
    """
    from matplotlib.figure import Figure  # no pyplot: the Agg canvas, no display needed

    from .output import label_colors

    coords = _principal_frame(np.asarray(points, dtype=np.float64))
    views = [(0, 1, 2), (0, 2, 1)]
    panels = [("volseg", labels)] + ([("human", human)] if human is not None else [])
    n_top = len(panels) * len(views)
    modes = [m for m in modes if point_values is not None and m < point_values.shape[1]]
    cols = max(n_top, len(modes), 1)
    rows = 1 + (1 if modes else 0)
    fig = Figure(figsize=(3.2 * cols, 3.0 * rows), dpi=100)
    size = max(0.5, min(6.0, 12000.0 / len(coords)))

    def draw(ax, a, b, depth, colours, cmap=None, heading=""):
        order = np.argsort(coords[:, depth])
        kw = {"cmap": cmap} if cmap else {}
        ax.scatter(coords[order, a], coords[order, b], c=colours[order] if colours.ndim == 1 else colours[order],
                   s=size, linewidths=0, **kw)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(heading, fontsize=9)

    i = 1
    for name, lab in panels:
        colours = label_colors(np.asarray(lab)) / 255.0
        for a, b, depth in views:
            draw(fig.add_subplot(rows, cols, i), a, b, depth, colours, heading=f"{name}, {len(np.unique(lab))} parts")
            i += 1
    for j, m in enumerate(modes):
        vals = point_values[:, m]
        lim = float(np.max(np.abs(vals))) or 1.0
        ax = fig.add_subplot(rows, cols, cols + j + 1)
        draw(ax, 0, 1, 2, vals / lim, cmap="coolwarm", heading=f"eigenfunction {m}")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png")
    return out


def human_point_labels(model: BenchmarkModel, j: int = 0) -> np.ndarray:
    """Human segmentation j carried to the vertices: each vertex takes the label most of its faces carry."""
    human = np.asarray(model.human[j])
    _, codes = np.unique(human, return_inverse=True)
    votes = np.zeros((model.mesh.n_vertices, int(codes.max()) + 1))
    np.add.at(votes, (model.mesh.faces.ravel(), np.repeat(codes, 3)), 1.0)
    return votes.argmax(axis=1)


def render_model(
    model: BenchmarkModel,
    config: BenchmarkConfig,
    cache: StageCache,
    path: str | Path,
) -> Path:
    """Segment one benchmark model with ``regions='auto'`` and draw it with the first eigenfunctions."""
    from .segment import segment_eigenfunctions

    points, vertex_point, _ = benchmark_cloud(model, config)
    dens, eig, _ = _stages(points, config, cache)
    seg = segment_eigenfunctions(dens, eig, config.segmentation.model_copy(update={"regions": "auto"}))
    n = model.mesh.n_vertices  # drawn and scored at the vertices (surface samples come after them)
    m = score_point_labels(MeshMetricsContext(model.mesh), model.mesh, seg.labels[vertex_point], model.human)
    title = (f"PSB {model.model_id} ({model.category}), {config.eigen.method}: K = {len(seg.regions)}, "
             f"1−RI {m['RI_error']:.3f}, Hamming {m['HD']:.3f}")
    # every vertex drawn, one in a hole with its nearest point's label and eigenfunction values
    vertices = benchmark_points(model, config)[:n] if config.holes else points[:n]
    return render_figure(vertices, seg.labels[vertex_point], eig.point_values[vertex_point], path, title,
                         human=human_point_labels(model))


# ----------------------------------------------------------------------------- command line


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/volseg/evaluate`` (``~/.cache/volseg/evaluate``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "volseg" / "evaluate"


def _default_psb_dir() -> Path:
    """``$VOLSEG_SHARED_DATA/psb`` (the tests' setting for the shared data), else ``../shared/data/psb``
    beside the repository."""
    shared = os.environ.get("VOLSEG_SHARED_DATA")
    if shared:
        return Path(shared) / "psb"
    here = Path(__file__).resolve().parents[1]
    return here.parent / "shared" / "data" / "psb"


def _short_name(result: dict, path: str) -> str:
    """A column name for a result in a comparison: its method, noise and turn (the table's row names), else
    the file name."""
    config = result.get("config", {})
    if "method" not in config:
        return Path(path).stem
    return " ".join([config["method"], *_variant(config)])


def _read_results(paths: Sequence[str], table: bool = False) -> list[dict]:
    """The ``volseg evaluate -o`` results in ``paths``; ValueError naming a file that holds none.

    ``table``: also what :func:`result_table` reads (the configuration and the summary).
    """
    needs = {"models": list} | ({"config": dict, "summary": dict} if table else {})
    results = []
    for path in paths:
        doc = json.loads(Path(path).read_text())
        wrong = [key for key, kind in needs.items() if not isinstance(doc, dict) or not isinstance(doc.get(key), kind)]
        if wrong or (table and "method" not in doc["config"]):
            raise ValueError(f"{path} is not a `volseg evaluate -o` result (no {', '.join(wrong) or 'config.method'})")
        results.append(doc)
    return results


def cmd_evaluate(a) -> int:
    if a.compare:
        try:
            results = _read_results(a.compare)
            names = [_short_name(r, f) for r, f in zip(results, a.compare)]
            if names[0] == names[1]:
                names = [Path(f).stem for f in a.compare]
            ids = a.models.split(",") if a.models else None
            comparison = compare_results(results[0], results[1], ids, seed=a.seed)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            print(f"volseg evaluate: error: cannot compare {' and '.join(a.compare)}: {exc}", file=sys.stderr)
            return 2
        if not comparison:
            print("volseg evaluate: error: the two results have no model and protocol in common", file=sys.stderr)
            return 2
        print(comparison_table(comparison, tuple(names)))
        return 0
    if a.table:
        try:
            results = _read_results(a.table, table=True)
            table = result_table(results, None if a.no_categories else "auto")
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            print(f"volseg evaluate: error: cannot read the results: {exc}", file=sys.stderr)
            return 2
        print(table)
        return 0
    psb = Path(a.psb) if a.psb else _default_psb_dir()
    if not (psb / "models.csv").exists():
        print(f"volseg evaluate: error: no models.csv in {psb} (give --psb)", file=sys.stderr)
        return 2
    try:
        config = BenchmarkConfig(
            grid=GridParams(spacing_factor=a.spacing_factor),
            eigen=EigenParams(k=a.k, method=a.method, solver=a.solver or _benchmark_solver(),
                              conductivity=a.conductivity, crease_scale=a.crease_scale,
                              crease_floor=a.crease_floor),
            segmentation=segment_params(a, regions="auto"),
            protocols=tuple(a.protocol) if a.protocol else PROTOCOLS,
            noise=a.noise / 100.0,
            seed=a.seed,
            rotation=a.rotate,
            holes=a.holes,
            hole_radius=a.hole_radius / 100.0,
            surface_samples=a.surface_samples,
        )
    except ValueError as exc:
        print(f"volseg evaluate: error: {exc}", file=sys.stderr)
        return 2
    ids = a.models.split(",") if a.models else None
    verbose = a.progress or sys.stderr.isatty()

    def progress(done, total, rec):
        if not verbose:
            return
        if "error" in rec:
            print(f"[{done}/{total}] model {rec['model_id']}: FAILED {rec['error']}", file=sys.stderr, flush=True)
            return
        parts = []
        for proto in config.protocols:
            m = rec[proto]["metrics"]
            parts.append(f"{proto}: RI {_fmt(m['RI_error'])} HD {_fmt(m['HD'])}")
        k = f", K {rec['auto']['regions']}" if "auto" in rec else ""
        print(
            f"[{done}/{total}] model {rec['model_id']} ({rec['category']}){k}: " + "; ".join(parts)
            + f"  ({rec['seconds']['total']:.1f} s{', eigen cached' if rec['eigen']['cached'] else ''})",
            file=sys.stderr,
            flush=True,
        )

    try:
        # the result's and the pictures' folders first: a name in the way fails now, not after the run
        prepare_outputs(a.output, folders=(a.pictures,) if a.pictures else ())
        if a.pictures:  # their models known too, before the run they are drawn after
            benchmark_ids(psb, a.picture_models.split(","))
        result = run_benchmark(psb, config, ids, None if a.no_cache else a.cache_dir, a.jobs, progress)
    except VolsegError as exc:  # an unknown model id, an unreadable mesh or segmentation, an output path
        print(f"volseg evaluate: error: {exc}", file=sys.stderr)
        return 2
    table = result_table(result, "auto" if "auto" in config.protocols else config.protocols[0])
    print(table)
    failed = sorted({m for e in result["summary"].values() for m in e["failed"]})
    n = len(result["models"])
    print(f"\n{n} model{'' if n == 1 else 's'}, {result['seconds']:.0f} s" + (f"; failed: {', '.join(failed)}" if failed else ""))
    if a.output:
        out = Path(a.output)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1, default=_json_default))
    if a.pictures:
        cache = StageCache(None if a.no_cache else a.cache_dir)
        for model in load_models(psb, a.picture_models.split(",")):
            suffix = (f"_noise{a.noise:g}" if a.noise else "") + (f"_holes{a.holes}" if a.holes else "")
            path = render_model(model, config, cache, Path(a.pictures) / f"psb_{model.model_id}_{a.method}{suffix}.png")
            print(f"wrote {path}")
    return 0


def register(sub) -> None:
    """Add ``volseg evaluate`` to the command line."""
    fmt = HelpFormatter
    p = sub.add_parser(
        "evaluate",
        help="score the segmentation on the Princeton Segmentation Benchmark",
        formatter_class=fmt,
        description="Run the pipeline on PSB models (mesh vertices = points), carry the labels to the faces, "
        "split them into connected parts and score them against every human segmentation (Cut Discrepancy, "
        "Hamming distance, Rand Index, consistency errors).  Prints a table like Table 3 of Li et al. 2019.",
    )
    p.add_argument("--psb", default=None, help="PSB folder with models.csv, off/ and seg/ (default "
                   "$VOLSEG_SHARED_DATA/psb, else ../shared/data/psb beside the repository)")
    p.add_argument("--models", default=None, help="comma-separated model ids (default all)")
    p.add_argument("--method", choices=["volumetric", "surface"], default="volumetric",
                   help="volumetric eigenfunctions (the paper) or the surface baseline")
    p.add_argument("--protocol", action="append", choices=list(PROTOCOLS), default=None,
                   help="auto (the method picks K) and/or by-segmentation (K of each human segmentation); "
                        "repeat for both (default both)")
    p.add_argument("--noise", type=float, default=0.0, help="Gaussian noise, per cent of the bounding-box diagonal")
    p.add_argument("--seed", type=int, default=0, help="noise seed (model m uses seed + m)")
    p.add_argument("--rotate", type=int, default=None, metavar="SEED",
                   help="turn every model by a random rotation first (model m: seed SEED + m), to measure what the "
                        "results owe to the models' canonical pose (default: their own pose)")
    p.add_argument("--holes", type=int, default=0,
                   help="punch this many round holes in every cloud (centres drawn with the noise seed), as a "
                        "scanner leaves unseen patches; a vertex in a hole takes its nearest point's label")
    p.add_argument("--hole-radius", type=float, default=3.0,
                   help="the holes' radius, per cent of the bounding-box diagonal")
    p.add_argument("--surface-samples", action="store_true",
                   help="add the points a mesh upload gets on its faces where its vertices leave gaps (the "
                        "service's ?mesh=auto; 4 of the 38 models) and score the vertices' labels: not the "
                        "benchmark's protocol, which is the vertices alone")
    p.add_argument("--spacing-factor", type=float, default=BENCHMARK_SPACING_FACTOR,
                   help="grid spacing = this × mean point radius (other grids are tried if the eigen stage fails)")
    p.add_argument("--k", type=int, default=BENCHMARK_K, help="eigenpairs, λ0 included")
    p.add_argument("--solver", default=None, help="eigensolver (default arpack-pardiso where available, else auto)")
    p.add_argument("--cache-dir", default=str(default_cache_dir()), help="where density and eigen results are kept")
    p.add_argument("--no-cache", action="store_true", help="compute everything afresh and keep nothing")
    p.add_argument("--jobs", type=at_least_one, default=1, help="models evaluated in parallel (processes)")
    p.add_argument("-o", "--output", default=None, metavar="RESULT.json", help="write every number as JSON")
    p.add_argument("--progress", action="store_true", help="a line per model on stderr even when it is not a terminal")
    p.add_argument("--pictures", default=None, metavar="DIR",
                   help="also draw the automatic segmentation and the first eigenfunctions of --picture-models as PNG")
    p.add_argument("--picture-models", default="1,72,111,200", help="comma-separated model ids for --pictures")
    p.add_argument("--table", nargs="+", default=None, metavar="RESULT.json",
                   help="print the table of earlier results (-o files) side by side instead of running")
    p.add_argument("--no-categories", action="store_true", help="with --table: no per-category table")
    p.add_argument("--compare", nargs=2, default=None, metavar=("A.json", "B.json"),
                   help="compare two earlier results model by model instead of running: the mean difference A − B "
                        "of every metric with a 95 %% bootstrap interval over the models (--models: only those; "
                        "--seed: the draws' seed)")
    add_conductivity_options(p.add_argument_group("operator (volumetric method)"))
    # the benchmark's segmentation (the hierarchy for every K); --algorithm paper for Algorithms 1 and 2
    add_segment_options(p, regions=False, defaults=BENCHMARK_SEGMENTATION)
    p.set_defaults(func=cmd_evaluate)
