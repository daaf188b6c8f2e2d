"""The surface baseline: eigenfunctions of a point-cloud Laplacian, segmented like the volumetric ones.

The paper (Li et al. 2019, Table 3) compares its volumetric eigenfunctions with the
eigenfunctions of a *surface* Laplace–Beltrami operator of the same point cloud.  Here
that operator is the intrinsic-Delaunay point-cloud Laplacian of ``robust-laplacian``
(Sharp & Crane, "A Laplacian for nonmanifold triangle meshes", SGP 2020): for every
point a local triangulation of its ``surface_neighbors`` nearest neighbours, glued into
a cotangent Laplacian ``L`` with a lumped (diagonal) mass matrix ``M``.  The ``k``
smallest eigenpairs of ``L v = λ M v`` come from scipy's ARPACK (``eigsh``) in
shift-invert mode, M-orthonormal.

So that *the same segmentation* runs on them (split Bregman on the grid nodes of
Ω = {φ ≥ 1}, then the nearest node to every point), the eigenfunctions are extended
from the points to the nodes of Ω: every node takes the inverse-distance weighted mean
of its ``_NODE_NEIGHBOURS`` nearest points.  The result is an
:class:`~volseg.pipeline.EigenResult` whose ``node_values`` are these extensions and
whose ``point_values`` are the eigenvectors themselves, so everything downstream (the
segmentation stage, the service's volume and point-value downloads) works unchanged.
It has no B-spline basis: ``bspline_index`` is ``omega_index`` and
``bspline_coefficients`` are the node values; ``tangential_fraction`` is NaN.
"""

from __future__ import annotations

import logging
import time
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import eigsh
from scipy.spatial import cKDTree

from .eigen import _start_vector, canonical_null_space
from .errors import DegenerateInput, NumericalError
from .params import EigenParams

log = logging.getLogger(__name__)

__all__ = ["surface_laplacian", "surface_eigenpairs", "compute_surface_eigen"]

#: Points averaged (inverse-distance weights) to extend an eigenfunction to a node of Ω.
_NODE_NEIGHBOURS = 4

Progress = Callable[[float, str], None]


def inverse_distance_weights(
    tree: cKDTree, queries: np.ndarray, spacing: float, k: int = _NODE_NEIGHBOURS
) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(m, k)`` of the k nearest points of each query and their weights 1/d, normalised.

    Distances are floored at 1e-12 ``spacing`` (a query on a point takes that point's value).
    The surface baseline extends its eigenfunctions to the nodes of Ω with it, and the crease
    conductivity (:mod:`volseg.pipeline`) goes from the points to the Gauss points with it.
    """
    kk = min(k, tree.n)
    dist, idx = tree.query(queries, k=kk)
    dist, idx = dist.reshape(len(queries), kk), idx.reshape(len(queries), kk)
    w = 1.0 / np.maximum(dist, 1e-12 * spacing)
    w /= w.sum(axis=1, keepdims=True)
    return idx, w


def check_surface_neighbours(n_points: int, n_neighbors: int) -> None:
    """Refuse ``n_neighbors`` ≥ the distinct points (DegenerateInput naming both numbers).

    robust_laplacian's own ``RuntimeError: k+1 is greater than number of points`` would reach the
    user as a traceback; the service calls this before it queues a job (``service.api``).
    """
    if n_neighbors >= n_points:
        raise DegenerateInput(
            f"the surface Laplacian's local triangulations take {n_neighbors} neighbours of every point, but "
            f"the cloud has only {n_points} distinct points: give eigen.surface_neighbors below {n_points}",
            where="eigen",
        )


def surface_laplacian(points: np.ndarray, n_neighbors: int = 30) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Point-cloud Laplacian ``L`` (PSD, weak form) and lumped mass ``M`` of ``robust-laplacian``.

    Parameters
    ----------
    points : (N, 3) array
        Distinct points.
    n_neighbors : int
        Neighbours of each point's local triangulation.

    Returns
    -------
    stiffness, mass : (N, N) scipy.sparse.csr_matrix
    """
    import robust_laplacian

    check_surface_neighbours(int(np.asarray(points).shape[0]), n_neighbors)
    lap, mass = robust_laplacian.point_cloud_laplacian(np.asarray(points, dtype=np.float64), n_neighbors=n_neighbors)
    return sp.csr_matrix(lap), sp.csr_matrix(mass)


def surface_eigenpairs(stiffness: sp.spmatrix, mass: sp.spmatrix, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest eigenpairs of ``L v = λ M v``, ascending, M-orthonormal.

    ARPACK in shift-invert mode about a small negative shift (so that ``L − σM`` is
    positive definite however many zero modes there are); the constant mode comes
    first with λ0 ≈ 0.  The zero modes of a cloud in pieces come in the basis of
    :func:`volseg.eigen.canonical_null_space` (the constant, then the pieces' indicators).
    """
    n = stiffness.shape[0]
    if k >= n:
        raise NumericalError(f"{k} eigenpairs asked of a {n}-point surface Laplacian")
    diag_m = mass.diagonal()
    if np.any(~(diag_m > 0)):
        raise NumericalError("the surface Laplacian has points without mass (isolated or degenerate points)")
    scale = float(np.mean(stiffness.diagonal()) / np.mean(diag_m))
    shift = -1e-6 * scale
    vals, vecs = eigsh(stiffness.tocsc(), k=k, M=mass.tocsc(), sigma=shift, which="LM", v0=_start_vector(n))
    order = np.argsort(vals)
    vals, vecs = vals[order], vecs[:, order]
    vals = np.where(np.abs(vals) < 1e-9 * scale, 0.0, vals)
    norms = np.sqrt(np.einsum("ij,i,ij->j", vecs, diag_m, vecs))
    # a cloud in pieces: the zero modes in the pieces' own basis, not in whatever rotation
    # of it ARPACK's round-off picked (see canonical_null_space)
    vals, vecs, _ = canonical_null_space(stiffness, mass, vals, vecs / norms)
    return vals, vecs


def compute_surface_eigen(dens, params: EigenParams = EigenParams(method="surface"), progress: Progress | None = None):
    """The eigen stage of the surface baseline (``EigenParams.method == 'surface'``).

    Parameters
    ----------
    dens : volseg.pipeline.DensityResult
        Stage 1: its distinct points carry the Laplacian, its φ defines Ω and the grid.
    params : EigenParams
        ``k`` and ``surface_neighbors`` are used; the volumetric options are ignored.
    progress : callable, optional

    Returns
    -------
    volseg.pipeline.EigenResult
        ``point_values`` the eigenvectors at the input points (input order),
        ``node_values`` their extension to the nodes of Ω (see the module notes).
    """
    from .pipeline import EigenResult

    report = progress if progress is not None else (lambda f, m: None)
    t0 = time.perf_counter()
    report(0.0, "surface Laplacian")
    points = np.asarray(dens.points, dtype=np.float64)
    stiffness, mass = surface_laplacian(points, params.surface_neighbors)
    t1 = time.perf_counter()
    report(0.3, "surface eigensolve")
    vals, vecs = surface_eigenpairs(stiffness, mass, params.k)
    t2 = time.perf_counter()
    omega_index = np.flatnonzero(np.asarray(dens.phi).ravel() >= 1.0).astype(np.int64)
    if omega_index.size == 0:
        raise NumericalError("Ω has no grid nodes: nothing to carry the surface eigenfunctions")
    nodes = dens.grid.node_coordinates(omega_index)
    idx, w = inverse_distance_weights(cKDTree(points), nodes, dens.grid.spacing)
    node_values = np.einsum("nj,njk->nk", w, vecs[idx])
    t3 = time.perf_counter()
    stats = {
        "method": "surface",
        "nodes_in_omega": int(omega_index.size),
        "unknowns": int(points.shape[0]),
        "nonzeros": int(stiffness.nnz),
        "solver": "robust-laplacian + arpack",
        "seconds_assembly": t1 - t0,
        "seconds_eigensolve": t2 - t1,
        "seconds_extension": t3 - t2,
    }
    report(1.0, "surface eigensolve done")
    log.info("surface eigen: %s", stats)
    return EigenResult(
        eigenvalues=vals,
        bspline_index=omega_index,
        bspline_coefficients=node_values,
        omega_index=omega_index,
        node_values=node_values,
        point_values=vecs[np.asarray(dens.inverse)],
        tangential_fraction=np.full(vals.shape[0], np.nan),
        grid=dens.grid,
        stats=stats,
    )
