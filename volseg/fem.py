"""Finite elements for the level-set Laplace–Beltrami operator (paper §3.2, eqs. 9–14).

Weak form (eq. 9), with ``n = ∇φ/‖∇φ‖``, ``P = I − n nᵀ`` and the normal term that
keeps through-thickness modes out of the low spectrum (``../shared/docs/algorithm.md``,
pitfall 4)::

    ∫_Ω ⟨(P + ε n nᵀ) ∇f, ∇h⟩ ‖∇φ‖ dx  =  λ ∫_Ω f h ‖∇φ‖ dx.

Discretised with tensor-product cubic B-splines (:mod:`volseg.bspline`) this is
``M f = λ C f`` with

* ``M = M_t + ε M_n`` — the **stiffness**, symmetric positive semi-definite; ``M_t``
  (tangential part, the paper's M) and ``M_n`` (normal part) are both PSD and the
  constants are in the kernel of both, so ``M·1 = 0`` whenever the basis reproduces
  constants;
* ``C`` — the **mass**, symmetric positive definite.

Quadrature
    Gauss–Legendre with ``quadrature³`` points per cell, a point counting only where
    ``φ ≥ 1``.  φ and ∇φ at the Gauss points come from the interpolating cubic
    spline of the node values (``scipy.ndimage.spline_filter``), i.e. from the same
    B-splines as the basis; ``benchmarks/bench_eigen.py --phi-check`` measures the
    difference to the Gaussian sum itself.

Basis (``EigenParams.operator``)
    ``paper``: one B-spline per grid node inside Ω (eq. 14).  Near ∂Ω these do not
    sum to one, so constants are not in the span (pitfall 3).

    ``volseg``: *extended* B-splines.  Every B-spline that is non-zero at some Gauss
    point of Ω takes part; those of nodes outside Ω are folded into the inner
    B-spline they overlap most (largest entry of C), i.e. their coefficient is tied
    to that inner one.  The sums of B-splines are unchanged, so the basis still
    reproduces constants (λ0 = 0 with a constant eigenvector), yet the unknowns are
    exactly the nodes of Ω, and no B-spline that barely grazes Ω is left on its own
    to spoil the factorisation.

Assembly
    Vectorised: the 64×64 local matrices of a chunk of cells are batched matrix
    products of the basis tables with the Gauss weights, and are summed into a
    node-by-stencil array (343 offsets, ``numpy.bincount``), from which the CSR
    matrices are built in one go.  No Python loop over cells.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from .bspline import NODE_STENCIL, cell_tables, local_offsets, point_tables
from .errors import NumericalError
from .grid import Grid
from .params import EigenParams

log = logging.getLogger(__name__)

_CHUNK_CELLS = 2048
#: B-splines of the 'paper' and 'full' bases whose mass-matrix diagonal is below
#: this fraction of the median are folded into a neighbour (pitfall 3).
TINY_MASS = 1e-8


def _stencil_offsets() -> np.ndarray:
    r = np.arange(-3, 4)
    return np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)


def _flat_offsets(offsets: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    return (offsets[:, 0] * shape[1] + offsets[:, 1]) * shape[2] + offsets[:, 2]


def _block_max(c: np.ndarray) -> np.ndarray:
    """max of ``c`` over the 4×4×4 block of nodes ``i−1 … i+2`` of every cell ``i``."""
    out = c
    for axis in range(3):
        n = out.shape[axis]
        padded = np.pad(out, [(1, 2) if a == axis else (0, 0) for a in range(3)], constant_values=-np.inf)
        views = [np.take(padded, np.arange(s, s + n), axis=axis) for s in range(4)]
        out = np.maximum.reduce(views)
    return out


@dataclass
class QuadratureData:
    """φ-derived data at the Gauss points of the active cells (kept for energies)."""

    cells: np.ndarray  # (c,) flat index of each active cell's lower corner node
    weights: np.ndarray  # (c, Q) w_q h³ ‖∇φ‖ χ(φ ≥ 1)
    normals: np.ndarray  # (c, Q, 3)


@dataclass
class FemSystem:
    """The discretised eigenproblem ``stiffness f = λ mass f`` and its basis.

    Attributes
    ----------
    stiffness, mass : (n, n) CSR
        M (symmetric PSD) and C (symmetric PD) on the unknowns.
    extension : (n_all, n) CSR
        Coefficients on all B-splines = ``extension @ f``.
    all_index : (n_all,) int64
        Flat grid index of every B-spline non-zero at a Gauss point of Ω.
    omega_index : (n_omega,) int64
        Flat indices of the grid nodes in Ω.
    """

    stiffness: sp.csr_matrix
    mass: sp.csr_matrix
    extension: sp.csr_matrix
    all_index: np.ndarray
    omega_index: np.ndarray
    grid: Grid
    quadrature: QuadratureData
    n_gauss: int
    normal_weight: float
    stats: dict = field(default_factory=dict)

    # -- evaluation of B-spline sums ------------------------------------------------

    def _coefficient_grid(self, coef_all: np.ndarray) -> np.ndarray:
        k = coef_all.shape[1]
        full = np.zeros((self.grid.n_nodes, k))
        full[self.all_index] = coef_all
        return full.reshape(*self.grid.shape, k)

    def values_at_nodes(self, coef_all: np.ndarray, grid: Grid | None = None) -> np.ndarray:
        """The functions at the nodes of Ω → (n_omega, k)."""
        vol = self._coefficient_grid(coef_all)
        for axis in range(3):
            vol = ndimage.correlate1d(vol, NODE_STENCIL, axis=axis, mode="constant")
        return vol.reshape(-1, coef_all.shape[1])[self.omega_index]

    def values_at_points(self, coef_all: np.ndarray, grid: Grid | None, points: np.ndarray) -> np.ndarray:
        """The functions at arbitrary points (inside the grid) → (N, k)."""
        g = self.grid
        vol = self._coefficient_grid(coef_all).reshape(g.n_nodes, -1)
        rel = (points - np.asarray(g.origin)) / g.spacing
        cell = np.clip(np.floor(rel).astype(np.int64), 1, np.asarray(g.shape) - 3)
        local = rel - cell
        flat_cell = (cell[:, 0] * g.shape[1] + cell[:, 1]) * g.shape[2] + cell[:, 2]
        idx = flat_cell[:, None] + _flat_offsets(local_offsets(), g.shape)[None, :]
        basis = point_tables(local)  # (N, 64)
        return np.einsum("na,nak->nk", basis, vol[idx])

    # -- energies -----------------------------------------------------------------------

    def gradient_energies(self, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tangential and normal gradient energy of each column of ``vectors``.

        Returns ``(fᵀ M_t f, fᵀ M_n f)`` per column, from the Gauss points directly.
        """
        coef_all = self.extension @ vectors
        vol = self._coefficient_grid(coef_all).reshape(self.grid.n_nodes, -1)
        _, _, grads = cell_tables(self.n_gauss)
        offs = _flat_offsets(local_offsets(), self.grid.shape)
        q = self.quadrature
        k = vectors.shape[1]
        tangential = np.zeros(k)
        normal = np.zeros(k)
        h = self.grid.spacing
        for start in range(0, q.cells.shape[0], _CHUNK_CELLS):
            sl = slice(start, start + _CHUNK_CELLS)
            coef = vol[q.cells[sl, None] + offs[None, :]]  # (c, 64, k)
            grad = np.einsum("daq,cak->cqkd", grads, coef) / h  # (c, Q, k, 3)
            total = np.einsum("cqkd,cqkd->cqk", grad, grad)
            along = np.einsum("cqkd,cqd->cqk", grad, q.normals[sl]) ** 2
            w = q.weights[sl][:, :, None]
            normal += (w * along).sum(axis=(0, 1))
            tangential += (w * (total - along)).sum(axis=(0, 1))
        return tangential, normal

    def tangential_fraction(self, vectors: np.ndarray, eigenvalues: np.ndarray | None = None) -> np.ndarray:
        """Share of each mode's gradient energy that is tangential (NaN where it has none)."""
        t, n = self.gradient_energies(vectors)
        total = t + n
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(total > 1e-12 * max(total.max(), 1e-300), t / total, np.nan)
        return frac


# ------------------------------------------------------------------------------- assembly


def _gauss_point_field(coef_phi_flat, cells, offs, values, grads, h):
    block = coef_phi_flat[cells[:, None] + offs[None, :]]  # (c, 64)
    phi_q = block @ values  # (c, Q)
    grad_q = np.einsum("ca,daq->cqd", block, grads) / h  # (c, Q, 3)
    return phi_q, grad_q


def _active_cells(phi: np.ndarray, grid: Grid, n_gauss: int) -> QuadratureData:
    """Cells with at least one Gauss point in Ω, with weights and normals there."""
    h = grid.spacing
    weights_q, values, grads = cell_tables(n_gauss)
    coef_phi = ndimage.spline_filter(phi, order=3, mode="mirror")
    # Σ c_j B_j ≤ max c_j, so a cell whose block of coefficients stays below 1 has no Gauss point in Ω
    candidate = _block_max(coef_phi) >= 1.0
    candidate[[0, -1, -2], :, :] = False
    candidate[:, [0, -1, -2], :] = False
    candidate[:, :, [0, -1, -2]] = False
    cand = np.flatnonzero(candidate)
    offs = _flat_offsets(local_offsets(), grid.shape)
    flat_c = coef_phi.ravel()
    cells, ws, ns = [], [], []
    for start in range(0, cand.shape[0], 4 * _CHUNK_CELLS):
        cc = cand[start : start + 4 * _CHUNK_CELLS]
        phi_q, grad_q = _gauss_point_field(flat_c, cc, offs, values, grads, h)
        inside = phi_q >= 1.0
        keep = inside.any(axis=1)
        norm = np.linalg.norm(grad_q[keep], axis=2)
        w = weights_q[None, :] * h**3 * norm * inside[keep]
        with np.errstate(invalid="ignore", divide="ignore"):
            n = np.where(norm[:, :, None] > 0, grad_q[keep] / norm[:, :, None], 0.0)
        cells.append(cc[keep])
        ws.append(w)
        ns.append(n)
    if not cells or sum(len(c) for c in cells) == 0:
        raise NumericalError("no Gauss point lies in Ω: the grid is too coarse for the shape", where="grid")
    return QuadratureData(np.concatenate(cells), np.concatenate(ws), np.concatenate(ns))


@lru_cache(maxsize=4)
def _pair_tables(n_gauss: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Products of local basis functions at the Gauss points, one column per pair (a, b).

    Returns ``mass (Q, 4096)`` with ``B_a B_b`` and ``stiff (7Q, 4096)`` whose first Q
    rows hold ``∇B_a·∇B_b`` and the next 6Q rows the products ``∂_d B_a ∂_e B_b``
    (symmetrised, d ≤ e) that the normal term ``(n·∇B_a)(n·∇B_b)`` is made of.
    """
    _, values, grads = cell_tables(n_gauss)
    g = grads / h
    mass = np.einsum("aq,bq->qab", values, values).reshape(values.shape[1], -1)
    full = np.einsum("daq,dbq->qab", g, g).reshape(values.shape[1], -1)
    pairs = []
    for d, e in _NORMAL_PAIRS:
        p = np.einsum("aq,bq->qab", g[d], g[e])
        if d != e:
            p = p + np.einsum("aq,bq->qab", g[e], g[d])
        pairs.append(p.reshape(values.shape[1], -1))
    return mass, np.concatenate([full] + pairs)


_NORMAL_PAIRS = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]


def _local_matrices(quad: QuadratureData, sl: slice, n_gauss: int, h: float, eps: float):
    """Local mass and stiffness matrices of a chunk of cells, each (c, 4096).

    One matrix product each: the Gauss weights (and weighted normal products) of the
    cells times the pair tables of :func:`_pair_tables`.
    """
    mass_t, stiff_t = _pair_tables(n_gauss, h)
    w = quad.weights[sl]
    n = quad.normals[sl]
    coeff = [w] + [-(1.0 - eps) * w * n[:, :, d] * n[:, :, e] for d, e in _NORMAL_PAIRS]
    return w @ mass_t, np.concatenate(coeff, axis=1) @ stiff_t


def _assemble_stencils(quad: QuadratureData, all_index: np.ndarray, grid: Grid, n_gauss: int, eps: float):
    """Sum the local matrices into (n_all, 343) arrays: entry (row, offset)."""
    n_all = all_index.shape[0]
    offs3 = local_offsets()
    offs = _flat_offsets(offs3, grid.shape)
    delta = offs3[None, :, :] - offs3[:, None, :] + 3  # (64, 64, 3) in 0..6
    slot = (delta[..., 0] * 7 + delta[..., 1]) * 7 + delta[..., 2]  # (64, 64)
    stencils = [np.zeros(n_all * 343) for _ in range(2)]
    for start in range(0, quad.cells.shape[0], _CHUNK_CELLS):
        sl = slice(start, start + _CHUNK_CELLS)
        rows = np.searchsorted(all_index, quad.cells[sl, None] + offs[None, :])  # (c, 64)
        r0 = int(rows.min())
        r1 = int(rows.max()) + 1
        target = (((rows - r0) * 343)[:, :, None] + slot[None]).ravel()
        for s, local in zip(stencils, _local_matrices(quad, sl, n_gauss, grid.spacing, eps)):
            s[r0 * 343 : r1 * 343] += np.bincount(target, weights=local.ravel(), minlength=(r1 - r0) * 343)
    return [s.reshape(n_all, 343) for s in stencils]


def _stencil_columns(all_index: np.ndarray, grid: Grid) -> np.ndarray:
    """(n_all, 343) index into ``all_index`` of each stencil neighbour, −1 if absent."""
    d = _flat_offsets(_stencil_offsets(), grid.shape)
    target = all_index[:, None] + d[None, :]
    pos = np.searchsorted(all_index, target)
    pos_c = np.minimum(pos, all_index.shape[0] - 1)
    return np.where(all_index[pos_c] == target, pos_c, -1)


def _csr_from_stencil(values: np.ndarray, columns: np.ndarray, pattern: np.ndarray) -> sp.csr_matrix:
    n = values.shape[0]
    counts = pattern.sum(axis=1)
    indptr = np.concatenate([[0], np.cumsum(counts)])
    return sp.csr_matrix((values[pattern], columns[pattern].astype(np.int32), indptr), shape=(n, n))


def _fold_targets(mass_stencil, columns, owner_mask) -> np.ndarray:
    """For every B-spline, the index of the owner B-spline it overlaps most (−1: none)."""
    cand = np.where((columns >= 0) & owner_mask[np.maximum(columns, 0)], mass_stencil, -np.inf)
    best = np.argmax(cand, axis=1)
    ok = np.isfinite(cand[np.arange(cand.shape[0]), best])
    return np.where(ok, columns[np.arange(cand.shape[0]), best], -1)


def _extension_matrix(all_index, omega_index, mass_stencil, columns, operator: str):
    """Which B-splines are unknowns, and the matrix that expresses all in terms of them."""
    n_all = all_index.shape[0]
    inner = np.isin(all_index, omega_index)
    diag = mass_stencil[:, 171]  # offset (0, 0, 0)
    tiny = diag < TINY_MASS * np.median(diag[diag > 0])
    if operator == "paper":
        # eq. 14 literally: B-splines of nodes in Ω; the tiny ones would break the factor
        owner = inner & ~tiny
        target = np.where(owner, np.arange(n_all), -1)
        folded_tiny = inner & tiny
        target[folded_tiny] = _fold_targets(mass_stencil, columns, owner)[folded_tiny]
    else:
        owner = inner & ~tiny
        target = np.where(owner, np.arange(n_all), _fold_targets(mass_stencil, columns, owner))
        lonely = target < 0  # touches Ω but no inner neighbour: keep it as an unknown
        if lonely.any():
            owner = owner | lonely
            target = np.where(owner, np.arange(n_all), _fold_targets(mass_stencil, columns, owner))
    unknown_of = np.full(n_all, -1, dtype=np.int64)
    unknown_of[owner] = np.arange(int(owner.sum()))
    rows = np.flatnonzero(target >= 0)
    cols = unknown_of[target[rows]]
    ext = sp.csr_matrix((np.ones(rows.shape[0]), (rows, cols)), shape=(n_all, int(owner.sum())))
    return ext, {"bsplines_touching": int(n_all), "bsplines_folded": int(((target >= 0) & ~owner).sum()),
                 "bsplines_dropped": int((target < 0).sum())}


def assemble(phi: np.ndarray, grid: Grid, params: EigenParams = EigenParams()) -> FemSystem:
    """Basis, stiffness and mass matrices for φ on ``grid`` (see module doc).

    Parameters
    ----------
    phi : grid.shape float64
        Density at the grid nodes; Ω = {φ ≥ 1}.
    grid : Grid
    params : EigenParams
        ``operator``, ``normal_weight`` and ``quadrature`` are used here.

    Returns
    -------
    FemSystem
    """
    t0 = time.perf_counter()
    eps = params.effective_normal_weight
    quad = _active_cells(phi, grid, params.quadrature)
    offs = _flat_offsets(local_offsets(), grid.shape)
    all_index = np.unique((quad.cells[:, None] + offs[None, :]).ravel())
    t1 = time.perf_counter()
    mass_s, stiff_s = _assemble_stencils(quad, all_index, grid, params.quadrature, eps)
    t2 = time.perf_counter()
    columns = _stencil_columns(all_index, grid)
    pattern = (columns >= 0) & (mass_s != 0)
    omega_index = np.flatnonzero(phi.ravel() >= 1.0)
    ext, fold_stats = _extension_matrix(all_index, omega_index, mass_s, columns, params.operator)
    mass_all = _csr_from_stencil(mass_s, columns, pattern)
    stiff_all = _csr_from_stencil(stiff_s, columns, pattern)
    ext_t = ext.T.tocsr()
    mass = (ext_t @ mass_all @ ext).tocsr()
    stiffness = (ext_t @ stiff_all @ ext).tocsr()
    # exact symmetry (round-off of the folded sums)
    mass = ((mass + mass.T) * 0.5).tocsr()
    stiffness = ((stiffness + stiffness.T) * 0.5).tocsr()
    t3 = time.perf_counter()
    stats = {
        "active_cells": int(quad.cells.shape[0]),
        "seconds_quadrature": t1 - t0,
        "seconds_local_matrices": t2 - t1,
        "seconds_sparse": t3 - t2,
        **fold_stats,
    }
    log.info("assembly: %d unknowns, %d non-zeros, %s", stiffness.shape[0], stiffness.nnz, stats)
    return FemSystem(stiffness, mass, ext, all_index, omega_index, grid, quad, params.quadrature, eps, stats)
