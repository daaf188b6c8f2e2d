"""The three stages — density, eigensolve, segmentation — as plain functions.

Each stage takes the previous stage's result and its own parameters and returns a
result object that converts to and from ``(arrays, meta)``: a dict of numpy arrays
and a JSON-able dict.  That is all the artifact store (``service.store``), the
command line and the tests need, so the same pipeline runs from the API, a worker,
the command line and a test.

Progress is reported through an optional callback ``progress(fraction, message)``
with ``fraction`` in [0, 1] within the stage.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .grid import Grid
from .params import DensityParams, EigenParams, GridParams, SegmentationParams

log = logging.getLogger(__name__)

Progress = Callable[[float, str], None]


def _no_progress(fraction: float, message: str) -> None:  # pragma: no cover - trivial
    pass


# --------------------------------------------------------------------------- results


@dataclass
class DensityResult:
    """Stage 1: the unique points, their radii and φ on the grid nodes.

    Attributes
    ----------
    points : (M, 3) float64
        The distinct input points (duplicates removed).
    inverse : (N,) int64
        ``points[inverse]`` is the input in input order.
    radii : (M,) float64
        r_i of eq. 6.
    b : float
        Blobbyness actually used.
    grid : Grid
    phi : grid.shape float64
        φ at every grid node (eq. 6).
    """

    points: np.ndarray
    inverse: np.ndarray
    radii: np.ndarray
    b: float
    grid: Grid
    phi: np.ndarray
    stats: dict = field(default_factory=dict)

    @property
    def n_input(self) -> int:
        return int(self.inverse.shape[0])

    @property
    def omega_mask(self) -> np.ndarray:
        return self.phi >= 1.0

    @property
    def nodes_in_omega(self) -> int:
        """Grid nodes in Ω = {φ ≥ 1}: the eigenproblem's size (from the stats, else counted)."""
        return int(self.stats.get("nodes_in_omega") or np.count_nonzero(self.omega_mask))

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict]:
        arrays = {"points": self.points, "inverse": self.inverse, "radii": self.radii, "phi": self.phi}
        meta = {"b": self.b, "grid": self.grid.to_dict(), "stats": self.stats}
        return arrays, meta

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict) -> "DensityResult":
        return cls(
            points=arrays["points"],
            inverse=arrays["inverse"],
            radii=arrays["radii"],
            b=float(meta["b"]),
            grid=Grid.from_dict(meta["grid"]),
            phi=arrays["phi"],
            stats=dict(meta.get("stats", {})),
        )


@dataclass
class EigenResult:
    """Stage 2: eigenpairs of M f = λ C f.

    Attributes
    ----------
    eigenvalues : (k,) float64, ascending; λ0 ≈ 0 is the constant mode.
    bspline_index : (n_all,) int64
        Flat grid indices of the nodes whose B-splines carry the eigenfunctions.
    bspline_coefficients : (n_all, k) float64
        Coefficients of each eigenfunction on those B-splines (the extension
        already applied), so that f(x) = Σ_a coef[a] B_a(x).
    omega_index : (n_omega,) int64
        Flat indices of the grid nodes in Ω (φ ≥ 1), ascending.
    node_values : (n_omega, k) float64
        Eigenfunctions sampled at the nodes of Ω (the "volumes").
    point_values : (N, k) float64
        Eigenfunctions at the input points, in input order.
    tangential_fraction : (k,) float64
        Share of each mode's gradient energy that is tangential (NaN for λ0).
    """

    eigenvalues: np.ndarray
    bspline_index: np.ndarray
    bspline_coefficients: np.ndarray
    omega_index: np.ndarray
    node_values: np.ndarray
    point_values: np.ndarray
    tangential_fraction: np.ndarray
    grid: Grid
    stats: dict = field(default_factory=dict)

    @property
    def k(self) -> int:
        return int(self.eigenvalues.shape[0])

    def volume(self, j: int, fill: float = np.nan) -> np.ndarray:
        """Eigenfunction ``j`` (0-based, 0 = constant) on the whole grid, ``fill`` outside Ω."""
        vol = np.full(self.grid.n_nodes, fill, dtype=np.float64)
        vol[self.omega_index] = self.node_values[:, j]
        return vol.reshape(self.grid.shape)

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict]:
        arrays = {
            "eigenvalues": self.eigenvalues,
            "bspline_index": self.bspline_index,
            "bspline_coefficients": self.bspline_coefficients,
            "omega_index": self.omega_index,
            "node_values": self.node_values,
            "point_values": self.point_values,
            "tangential_fraction": self.tangential_fraction,
        }
        return arrays, {"grid": self.grid.to_dict(), "stats": self.stats}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict) -> "EigenResult":
        return cls(grid=Grid.from_dict(meta["grid"]), stats=dict(meta.get("stats", {})), **arrays)


@dataclass
class SegmentationResult:
    """Stage 3: the partition.

    Attributes
    ----------
    labels : (N,) int32
        Region of every input point, in input order, 0..R-1 with 0 the largest.
    node_labels : (n_omega,) int32
        Region of every grid node of Ω (same numbering).
    energies : (iterations,) float64
        Relaxed energy (eq. 21 / its two-level-set sum) after every iteration.
    iterations : int
    stop_reason : str
        'tol', 'stable_labels' or 'max_iter'.
    regions : list of dict
        Per region: label, points, nodes, parts, mean_F (list: the region mean of F, the
        thickness channel last when the recursive splits used it).
    """

    labels: np.ndarray
    node_labels: np.ndarray
    energies: np.ndarray
    iterations: int
    stop_reason: str
    regions: list[dict]
    modes: list[int]
    stats: dict = field(default_factory=dict)

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict]:
        arrays = {"labels": self.labels, "node_labels": self.node_labels, "energies": self.energies}
        meta = {
            "iterations": self.iterations,
            "stop_reason": self.stop_reason,
            "regions": self.regions,
            "modes": self.modes,
            "stats": self.stats,
        }
        return arrays, meta

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict) -> "SegmentationResult":
        return cls(
            labels=arrays["labels"],
            node_labels=arrays["node_labels"],
            energies=arrays["energies"],
            iterations=int(meta["iterations"]),
            stop_reason=str(meta["stop_reason"]),
            regions=list(meta["regions"]),
            modes=list(meta["modes"]),
            stats=dict(meta.get("stats", {})),
        )


# --------------------------------------------------------------------------- stages


def compute_density(
    points: np.ndarray,
    density: DensityParams = DensityParams(),
    grid: GridParams = GridParams(),
    progress: Progress = _no_progress,
) -> DensityResult:
    """Stage 1: radii, blobbyness and φ on the grid (paper §3.1).

    Parameters
    ----------
    points : (N, 3) array_like
        The cloud in input order (validated: finite, enough, not flat).
    """
    from .density import density_grid
    from .radii import point_radii
    from .validate import distinct_points

    t0 = time.perf_counter()
    unique, inverse = distinct_points(points)
    progress(0.05, "radii")
    radii = point_radii(unique, density)
    t1 = time.perf_counter()
    progress(0.4, "density")
    b, g, phi = density_grid(unique, radii, density, grid)
    t2 = time.perf_counter()
    stats = {
        "points": int(inverse.shape[0]),
        "distinct_points": int(unique.shape[0]),
        "mean_radius": float(radii.mean()),
        "nodes_in_omega": int(np.count_nonzero(phi >= 1.0)),
        "seconds_radii": t1 - t0,
        "seconds_density": t2 - t1,
    }
    progress(1.0, "density done")
    log.info("density: %s", stats)
    return DensityResult(unique, inverse, radii, b, g, phi, stats)


def _conductivity(dens: DensityResult, params: EigenParams):
    """κ(x) of ``params.conductivity`` for :func:`volseg.fem.assemble` (None = 1) and its stats."""
    if params.conductivity == "none":
        return None, {}
    from scipy.spatial import cKDTree

    from .creases import crease_conductivity, enclosed_solid, outward_normals
    from .segment import knn_graph
    from .surface import inverse_distance_weights

    points = np.asarray(dens.points, dtype=np.float64)
    solid = enclosed_solid(np.asarray(dens.phi) >= 1.0).solid
    if solid is None:
        log.warning("conductivity 'crease' skipped: Ω encloses nothing, so the normals cannot be oriented")
        return None, {"conductivity": "none (the shell encloses nothing)"}
    normals = outward_normals(points, dens.grid, solid)
    kappa = crease_conductivity(points, normals, knn_graph(points, 8), params.crease_scale, params.crease_floor)
    tree = cKDTree(points)

    def at(xyz: np.ndarray) -> np.ndarray:  # inverse-distance weights of the 4 nearest points
        nb, w = inverse_distance_weights(tree, xyz, dens.grid.spacing)
        return (kappa[nb] * w).sum(axis=1)

    stats = {"conductivity": "crease", "conductivity_points_below_half": float(np.mean(kappa < 0.5))}
    return at, stats


def compute_eigen(
    dens: DensityResult,
    params: EigenParams = EigenParams(),
    progress: Progress = _no_progress,
) -> EigenResult:
    """Stage 2: basis, stiffness and mass matrices, eigenpairs (paper §3.2).

    With ``params.method == 'surface'`` the eigenpairs are those of the surface
    baseline instead (a point-cloud Laplacian of the points, extended to the nodes
    of Ω; :func:`volseg.surface.compute_surface_eigen`).
    """
    if params.method == "surface":
        from .surface import compute_surface_eigen

        return compute_surface_eigen(dens, params, progress)
    from .eigen import solve_eigenpairs
    from .fem import assemble

    t0 = time.perf_counter()
    progress(0.0, "assembly")
    conductivity, crease_stats = _conductivity(dens, params)
    system = assemble(dens.phi, dens.grid, params, conductivity=conductivity)
    t1 = time.perf_counter()
    progress(0.3, "eigensolve")
    vals, vecs, info = solve_eigenpairs(
        system.stiffness, system.mass, params, progress=lambda f, m: progress(0.3 + 0.65 * f, m)
    )
    t2 = time.perf_counter()
    coef_all = system.extension @ vecs
    node_values = system.values_at_nodes(coef_all, dens.grid)
    point_values = system.values_at_points(coef_all, dens.grid, dens.points)[dens.inverse]
    tangential = system.tangential_fraction(vecs, vals)
    stats = {
        "nodes_in_omega": int(system.omega_index.shape[0]),
        "unknowns": int(system.stiffness.shape[0]),
        "nonzeros": int(system.stiffness.nnz),
        "seconds_assembly": t1 - t0,
        "seconds_eigensolve": t2 - t1,
        **system.stats,
        **info,
        **crease_stats,
    }
    progress(1.0, "eigensolve done")
    log.info("eigen: %s", stats)
    return EigenResult(
        eigenvalues=vals,
        bspline_index=system.all_index,
        bspline_coefficients=coef_all,
        omega_index=system.omega_index,
        node_values=node_values,
        point_values=point_values,
        tangential_fraction=tangential,
        grid=dens.grid,
        stats=stats,
    )


def compute_segmentation(
    dens: DensityResult,
    eig: EigenResult,
    params: SegmentationParams = SegmentationParams(),
    progress: Progress = _no_progress,
) -> SegmentationResult:
    """Stage 3: VPCMS segmentation on the nodes of Ω, carried to the points (§4)."""
    from .segment import segment_eigenfunctions

    return segment_eigenfunctions(dens, eig, params, progress=progress)
