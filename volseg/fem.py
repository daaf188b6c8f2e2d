"""Finite elements for the level-set Laplace–Beltrami operator (paper §3.2, eqs. 9–14).

Weak form (eq. 9), with ``n = ∇φ/‖∇φ‖``, ``P = I − n nᵀ`` and the normal term that
keeps through-thickness modes out of the low spectrum (``../shared/docs/algorithm.md``,
pitfall 4)::

    ∫_Ω ⟨(P + ε n nᵀ) ∇f, ∇h⟩ w dx  =  λ ∫_Ω f h w dx,

with ``w = ‖∇φ‖`` (the paper's, ``EigenParams.level_measure = 'phi'``) or ``w = ‖∇ log φ‖``
(``'log'``, the default: the level sets of φ weighted alike in log φ instead of in φ, which
on irregular samples keeps the e^(b r²) peaks of sparse points from carrying all the weight;
``docs/method.md`` §3 has the measurements).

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
    spline of ψ = log φ at the nodes (``scipy.ndimage.spline_filter``), i.e. from the
    same B-splines as the basis, with φ = e^ψ and ∇φ = e^ψ ∇ψ.  The logarithm matters on
    irregular samples, where φ spans ten orders of magnitude and a spline of φ itself
    rings into spurious islands of Ω (see ``_active_cells``).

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
    Vectorised: the upper triangles of the 64×64 local matrices of a chunk of cells
    are matrix products of the Gauss weights with tables of basis-function products,
    summed into a node-by-offset array (the 172 offsets from the centre on of the
    7×7×7 stencil, ``numpy.bincount``), from which the upper triangle U is built as
    CSR in one go and folded as ``EᵀKE = X + Xᵀ − EᵀDE``, ``X = EᵀUE``.  No Python
    loop over cells.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from .bspline import NODE_STENCIL, cell_tables, gauss_rule, local_offsets, point_tables
from .errors import NumericalError
from .grid import Grid
from .params import EigenParams

log = logging.getLogger(__name__)

_CHUNK_CELLS = 2048
_FOLD_CHUNK = 8192
#: B-splines of the 'paper' and 'full' bases whose mass-matrix diagonal is below
#: this fraction of the median are folded into a neighbour (pitfall 3).
TINY_MASS = 1e-8
#: φ is clamped here before taking its logarithm (it is 0 beyond the Gaussians' cut-off).
_PSI_FLOOR = 1e-12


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
    weights: np.ndarray  # (c, Q) w_q h³ ‖∇φ‖ χ(φ ≥ 1), or ‖∇ log φ‖ (level_measure)
    normals: np.ndarray  # (c, Q, 3)
    conductivity: np.ndarray | None = None  # (c, Q) κ of the stiffness (None: 1)

    def gauss_points(self, grid: Grid, n_gauss: int) -> np.ndarray:
        """(c, Q, 3) coordinates of the Gauss points (cell = [node, node + 1] per axis)."""
        s, _ = gauss_rule(n_gauss)
        local = np.stack(np.meshgrid(s, s, s, indexing="ij"), axis=-1).reshape(-1, 3)  # C order, as cell_tables
        ijk = np.stack(np.unravel_index(self.cells, grid.shape), axis=1)
        return np.asarray(grid.origin) + grid.spacing * (ijk[:, None, :] + local[None, :, :])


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
            c = coef.shape[0]
            flat = coef.transpose(0, 2, 1).reshape(c * k, 64)
            # one GEMM per axis: ∂_d f at the Gauss points, (c, k, Q)
            grad = [(flat @ grads[d]).reshape(c, k, -1) / h for d in range(3)]
            n = q.normals[sl]
            total = grad[0] ** 2 + grad[1] ** 2 + grad[2] ** 2
            along = (grad[0] * n[:, None, :, 0] + grad[1] * n[:, None, :, 1] + grad[2] * n[:, None, :, 2]) ** 2
            w = (q.weights[sl] if q.conductivity is None else q.weights[sl] * q.conductivity[sl])[:, None, :]
            normal += (w * along).sum(axis=(0, 2))
            tangential += (w * (total - along)).sum(axis=(0, 2))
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
    grad_q = np.stack([block @ grads[d] for d in range(3)], axis=-1) / h  # (c, Q, 3)
    return phi_q, grad_q


def _active_cells(phi: np.ndarray, grid: Grid, n_gauss: int, level_measure: str = "phi") -> QuadratureData:
    """Cells with at least one Gauss point in Ω, with weights and normals there.

    The weights are the Gauss weights times ‖∇φ‖ (``level_measure='phi'``, eq. 9) or ‖∇ log φ‖
    (``'log'``), zero outside Ω.
    """
    h = grid.spacing
    weights_q, values, grads = cell_tables(n_gauss)
    # Interpolate ψ = log φ, not φ: φ spans many orders of magnitude on irregular samples
    # (a point with 4× the mean radius peaks at e^(b r²) ≈ 1e10), and the interpolating
    # spline of such a peak rings far beyond 1 cells away, inventing islands of "Ω" with
    # no node in Ω (a PSB model: 14,000 stray B-splines, a singular factor).  ψ is close
    # to a quadratic near each point, which cubic splines follow closely.  Same Ω = {ψ ≥ 0},
    # same level sets, and the weight ‖∇φ‖ = e^ψ ‖∇ψ‖.
    psi = np.log(np.maximum(phi, _PSI_FLOOR))
    coef_phi = ndimage.spline_filter(psi, order=3, mode="mirror")
    # Σ c_j B_j ≤ max c_j, so a cell whose block of coefficients stays below 0 has no Gauss point in Ω
    candidate = _block_max(coef_phi) >= 0.0
    candidate[[0, -1, -2], :, :] = False
    candidate[:, [0, -1, -2], :] = False
    candidate[:, :, [0, -1, -2]] = False
    cand = np.flatnonzero(candidate)
    offs = _flat_offsets(local_offsets(), grid.shape)
    flat_c = coef_phi.ravel()
    cells, ws, ns = [], [], []
    for start in range(0, cand.shape[0], 4 * _CHUNK_CELLS):
        cc = cand[start : start + 4 * _CHUNK_CELLS]
        psi_q, grad_q = _gauss_point_field(flat_c, cc, offs, values, grads, h)
        inside = psi_q >= 0.0
        keep = inside.any(axis=1)
        norm = np.linalg.norm(grad_q[keep], axis=2)  # ‖∇ψ‖; ‖∇φ‖ = e^ψ ‖∇ψ‖
        if level_measure == "log":  # ‖∇ψ‖: the level sets alike in log φ
            w = weights_q[None, :] * h**3 * norm * inside[keep]
        else:  # ‖∇φ‖ = e^ψ ‖∇ψ‖, the paper's measure
            w = weights_q[None, :] * h**3 * np.exp(np.where(inside[keep], psi_q[keep], 0.0)) * norm * inside[keep]
        with np.errstate(invalid="ignore", divide="ignore"):
            n = np.where(norm[:, :, None] > 0, grad_q[keep] / norm[:, :, None], 0.0)
        cells.append(cc[keep])
        ws.append(w)
        ns.append(n)
    if not cells or sum(len(c) for c in cells) == 0:
        raise NumericalError("no Gauss point lies in Ω: the grid is too coarse for the shape", where="grid")
    return QuadratureData(np.concatenate(cells), np.concatenate(ws), np.concatenate(ns))


def _upper_pairs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local pairs (a, b) with a ≤ b: first index, flat pair index, stencil slot.

    Local matrices are symmetric, so only these 2,080 of the 4,096 pairs are
    computed; a < b in C order means b's node lies at a lexicographically positive
    offset from a's, i.e. in the upper half of the 343 stencil slots (> 171).
    """
    offs3 = local_offsets()
    a, b = np.triu_indices(64)
    delta = offs3[b] - offs3[a] + 3
    slot = (delta[:, 0] * 7 + delta[:, 1]) * 7 + delta[:, 2]
    return a, a * 64 + b, slot


_CENTRE_SLOT = 171  # offset (0, 0, 0)
_UPPER = 343 - _CENTRE_SLOT  # slots from the centre on


@lru_cache(maxsize=4)
def _pair_tables(n_gauss: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Products of local basis functions at the Gauss points, one column per pair a ≤ b.

    Returns ``mass (Q, 2080)`` with ``B_a B_b`` and ``stiff (7Q, 2080)`` whose first Q
    rows hold ``∇B_a·∇B_b`` and the next 6Q rows the products ``∂_d B_a ∂_e B_b``
    (symmetrised, d ≤ e) that the normal term ``(n·∇B_a)(n·∇B_b)`` is made of.
    """
    _, values, grads = cell_tables(n_gauss)
    _, pair, _ = _upper_pairs()
    g = grads / h
    q = values.shape[1]
    mass = np.einsum("aq,bq->qab", values, values).reshape(q, -1)[:, pair]
    full = np.einsum("daq,dbq->qab", g, g).reshape(q, -1)[:, pair]
    pairs = []
    for d, e in _NORMAL_PAIRS:
        p = np.einsum("aq,bq->qab", g[d], g[e])
        if d != e:
            p = p + np.einsum("aq,bq->qab", g[e], g[d])
        pairs.append(p.reshape(q, -1)[:, pair])
    return np.ascontiguousarray(mass), np.ascontiguousarray(np.concatenate([full] + pairs))


_NORMAL_PAIRS = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]


def _local_matrices(quad: QuadratureData, sl: slice, n_gauss: int, h: float, eps: float):
    """Upper triangles of the local mass and stiffness matrices of a chunk, each (c, 2080).

    One matrix product each: the Gauss weights (and weighted normal products) of the
    cells times the pair tables of :func:`_pair_tables`.
    """
    mass_t, stiff_t = _pair_tables(n_gauss, h)
    w = quad.weights[sl]
    n = quad.normals[sl]
    ws = w if quad.conductivity is None else w * quad.conductivity[sl]  # κ scales the stiffness only
    coeff = [ws] + [-(1.0 - eps) * ws * n[:, :, d] * n[:, :, e] for d, e in _NORMAL_PAIRS]
    return w @ mass_t, np.concatenate(coeff, axis=1) @ stiff_t


class _Lookup:
    """Flat grid index → position in ``all_index`` (−1 if absent), on a grid padded by 3.

    A dense table instead of ``searchsorted``: one gather per query, and every
    stencil neighbour of a B-spline exists in the padded grid.
    """

    PAD = 3

    def __init__(self, all_index: np.ndarray, grid: Grid):
        self.shape = tuple(s + 2 * self.PAD for s in grid.shape)
        self.grid_shape = grid.shape
        self.table = np.full(int(np.prod(self.shape)), -1, dtype=np.int64)
        self.all_padded = self.padded(all_index)
        self.table[self.all_padded] = np.arange(all_index.shape[0])

    def padded(self, flat: np.ndarray) -> np.ndarray:
        ijk = np.unravel_index(flat, self.grid_shape)
        return np.ravel_multi_index(tuple(c + self.PAD for c in ijk), self.shape)

    def offsets(self, offsets3: np.ndarray) -> np.ndarray:
        return _flat_offsets(offsets3, self.shape)


def _assemble_stencils(quad: QuadratureData, lookup: _Lookup, n_all: int, n_gauss: int, h: float, eps: float):
    """Sum the local matrices into (n_all, 172) arrays: entry (row, offset) for the offsets
    from the centre on (slot − 171); the lower half follows by symmetry.
    """
    offs = lookup.offsets(local_offsets())
    a_of_pair, _, slot = _upper_pairs()
    stencils = [np.zeros(n_all * _UPPER) for _ in range(2)]
    slot = slot - _CENTRE_SLOT
    cells = lookup.padded(quad.cells)
    for start in range(0, quad.cells.shape[0], _CHUNK_CELLS):
        sl = slice(start, start + _CHUNK_CELLS)
        rows = lookup.table[cells[sl, None] + offs[None, :]]  # (c, 64)
        r0 = int(rows.min())
        r1 = int(rows.max()) + 1
        # np.take is several times faster than fancy indexing for this gather
        target = np.take((rows - r0) * _UPPER, a_of_pair, axis=1)
        target += slot[None, :]
        target = target.ravel()
        for s, local in zip(stencils, _local_matrices(quad, sl, n_gauss, h, eps)):
            s[r0 * _UPPER : r1 * _UPPER] += np.bincount(target, weights=local.ravel(), minlength=(r1 - r0) * _UPPER)
    return [s.reshape(n_all, _UPPER) for s in stencils]


def _stencil_columns(lookup: _Lookup) -> np.ndarray:
    """(n_all, 172): index into ``all_index`` of each B-spline's neighbour at the upper stencil
    offsets (the centre on), −1 if absent."""
    d = lookup.offsets(_stencil_offsets())[_CENTRE_SLOT:]
    return lookup.table[lookup.all_padded[:, None] + d[None, :]]


def _upper_csr(upper_values: np.ndarray, upper_columns: np.ndarray, pattern: np.ndarray) -> sp.csr_matrix:
    """The upper triangle (diagonal included) of a stencil matrix as CSR."""
    n = upper_values.shape[0]
    indptr = np.concatenate([[0], np.cumsum(pattern.sum(axis=1))])
    return sp.csr_matrix((upper_values[pattern], upper_columns[pattern].astype(np.int32), indptr), shape=(n, n))


def _fold_targets(mass_stencil: np.ndarray, columns: np.ndarray, rows: np.ndarray, owner_mask) -> np.ndarray:
    """For each of ``rows``, the owner B-spline it overlaps most (largest C entry; −1: none).

    ``mass_stencil`` and ``columns`` hold the upper slots only (n_all, 172).  An entry
    C[r, o] sits either in r's upper slots (o at a positive offset) or in o's (o at a
    negative offset): the first are a dense arg-max over r's row, the second a scatter
    from the owners' rows, one slot at a time — for a fixed slot the map owner → row is
    one-to-one, so the scatter has no conflicts.  Ties go to the first candidate in the
    order of the 343-slot stencil (negative offsets first), as a dense arg-max over the
    full stencil would.
    """
    if rows.shape[0] == 0:
        return np.empty(0, dtype=np.int64)
    n_all = mass_stencil.shape[0]
    position = np.full(n_all, -1, dtype=np.int64)
    position[rows] = np.arange(rows.shape[0])
    best = np.full(rows.shape[0], -np.inf)
    arg = np.full(rows.shape[0], -1, dtype=np.int64)
    # owners at negative offsets from the row: from the owners' upper slots, farthest offset first
    owners = np.flatnonzero(owner_mask)
    # slot-major copies: each slot's column is contiguous (a strided column costs 2× here)
    o_cols = np.ascontiguousarray(columns[owners].T)
    o_vals = np.ascontiguousarray(mass_stencil[owners].T)
    for slot in range(_UPPER - 1, 0, -1):
        col = o_cols[slot]
        pos = np.where(col >= 0, position[np.maximum(col, 0)], -1)
        sel = np.flatnonzero((pos >= 0) & (o_vals[slot] > 0))
        if sel.shape[0] == 0:
            continue
        p, v = pos[sel], o_vals[slot, sel]
        better = v > best[p]
        best[p[better]] = v[better]
        arg[p[better]] = owners[sel[better]]
    # owners at positive offsets: the rows' own upper slots
    # (in chunks: small temporaries that stay in cache instead of a dozen arrays of rows × 172)
    for start in range(0, rows.shape[0], _FOLD_CHUNK):
        sl = slice(start, start + _FOLD_CHUNK)
        r_cols = columns[rows[sl]]
        r_vals = mass_stencil[rows[sl]]
        cand = np.where((r_cols >= 0) & owner_mask[np.maximum(r_cols, 0)] & (r_vals > 0), r_vals, -np.inf)
        slot = np.argmax(cand, axis=1)
        pick = np.arange(r_cols.shape[0])
        take = cand[pick, slot] > best[sl]
        arg[sl][take] = r_cols[pick[take], slot[take]]
    return arg


def _extension_matrix(all_index, omega_index, mass_stencil, columns, operator: str):
    """Which B-splines are unknowns, and the matrix that expresses all in terms of them.

    Returns the extension E (n_all × n) with one 1 per kept row, the unknown of every
    B-spline (−1 where dropped) and fold statistics.
    """
    n_all = all_index.shape[0]
    inner = np.isin(all_index, omega_index)
    diag = mass_stencil[:, 0]
    tiny = diag < TINY_MASS * np.median(diag[diag > 0])
    owner = inner & ~tiny
    target = np.where(owner, np.arange(n_all), -1)
    # 'paper': eq. 14 literally, B-splines of nodes in Ω, only the tiny ones folded (they
    # would break the factor); 'volseg': every B-spline touching Ω, the outer ones folded
    fold = np.flatnonzero(inner & tiny) if operator == "paper" else np.flatnonzero(~owner)
    target[fold] = _fold_targets(mass_stencil, columns, fold, owner)
    if operator != "paper":
        lonely = np.flatnonzero(target < 0)  # touches Ω but no inner neighbour: keep it as an unknown
        if lonely.shape[0]:
            owner[lonely] = True
            target[lonely] = lonely
            again = np.flatnonzero(~owner)
            target[again] = _fold_targets(mass_stencil, columns, again, owner)
    unknown_of = np.full(n_all, -1, dtype=np.int64)
    unknown_of[owner] = np.arange(int(owner.sum()))
    rows = np.flatnonzero(target >= 0)
    u = np.full(n_all, -1, dtype=np.int64)
    u[rows] = unknown_of[target[rows]]
    ext = sp.csr_matrix((np.ones(rows.shape[0]), (rows, u[rows])), shape=(n_all, int(owner.sum())))
    stats = {"bsplines_touching": int(n_all), "bsplines_folded": int(((target >= 0) & ~owner).sum()),
             "bsplines_dropped": int((target < 0).sum())}
    return ext, u, stats


def _fold(upper: sp.csr_matrix, ext: sp.csr_matrix, ext_t: sp.csr_matrix, diag: np.ndarray, u: np.ndarray):
    """``Eᵀ K E`` from the upper triangle U of K: X + Xᵀ − EᵀDE with X = EᵀUE."""
    x = (ext_t @ upper @ ext).tocsr()
    kept = u >= 0
    d = np.bincount(u[kept], weights=diag[kept], minlength=ext.shape[1])
    return (x + x.T - sp.diags(d)).tocsr()


def assemble(
    phi: np.ndarray,
    grid: Grid,
    params: EigenParams = EigenParams(),
    conductivity: Callable[[np.ndarray], np.ndarray] | None = None,
) -> FemSystem:
    """Basis, stiffness and mass matrices for φ on ``grid`` (see module doc).

    Parameters
    ----------
    phi : grid.shape float64
        Density at the grid nodes; Ω = {φ ≥ 1}.
    grid : Grid
    params : EigenParams
        ``operator``, ``normal_weight`` and ``quadrature`` are used here.
    conductivity : callable, optional
        ``κ(x)`` for an (m, 3) array of positions, positive: the stiffness becomes
        ``∫ κ ⟨(P + ε n nᵀ)∇f, ∇h⟩ w`` (the mass is unchanged), so the eigenfunctions
        may change fast where κ is small.  None = 1 (the paper's operator).

    Returns
    -------
    FemSystem
    """
    t0 = time.perf_counter()
    eps = params.effective_normal_weight
    quad = _active_cells(phi, grid, params.quadrature, params.effective_level_measure)
    if conductivity is not None:
        xyz = quad.gauss_points(grid, params.quadrature)
        quad.conductivity = np.asarray(conductivity(xyz.reshape(-1, 3)), dtype=np.float64).reshape(quad.weights.shape)
    offs = _flat_offsets(local_offsets(), grid.shape)
    all_index = np.unique((quad.cells[:, None] + offs[None, :]).ravel())
    t1 = time.perf_counter()
    lookup = _Lookup(all_index, grid)
    mass_s, stiff_s = _assemble_stencils(quad, lookup, all_index.shape[0], params.quadrature, grid.spacing, eps)
    t2 = time.perf_counter()
    omega_index = np.flatnonzero(phi.ravel() >= 1.0)
    columns = _stencil_columns(lookup)
    del lookup
    ext, unknown, fold_stats = _extension_matrix(all_index, omega_index, mass_s, columns, params.operator)
    pattern = (columns >= 0) & (mass_s != 0)
    ext_t = ext.T.tocsr()
    mass = _fold(_upper_csr(mass_s, columns, pattern), ext, ext_t, mass_s[:, 0], unknown)
    del mass_s
    stiffness = _fold(_upper_csr(stiff_s, columns, pattern), ext, ext_t, stiff_s[:, 0], unknown)
    del stiff_s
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
