"""Segmentation of Ω by the vectorial piecewise-constant Mumford–Shah model (paper §4).

The features ``F = [f_1, …, f_Π]`` are eigenfunctions sampled at the grid nodes of
Ω = {φ ≥ 1}.  Two regions are found with one level-set function ψ (Algorithm 1,
eqs. 15–34), four with two (Algorithm 2, eqs. 35–45); each ψ-subproblem is the
convex relaxation of Theorem 2 solved by split Bregman.  Everything runs on
compressed node arrays: ψ, d and b live on the nodes of Ω only, and the discrete
gradient, its adjoint and the Neumann extension onto the one-ring R outside Ω are
sparse matrices built once per call.

Public functions
----------------
split_bregman_two_phase
    Algorithm 1 on given features, mask and φ.
split_bregman_four_phase
    Algorithm 2 on given features, mask and φ.
initial_labels
    The initial partition: signs of the modes or k-means of F.
refine_boundaries, merge_non_part_boundaries, add_salient_parts
    Boundaries moved onto concave creases; regions merged across boundaries that are
    no part boundary, and parts bounded by a concave crease added from a deeper level
    of the hierarchy (automatic K).
segment_eigenfunctions
    The pipeline's segmentation stage: modes → features → algorithm → labels of
    the grid nodes and of the input points (``SegmentationResult``).

Discretisation (shared by both algorithms)
------------------------------------------
Grid units (h = 1) as in eq. 31: a node stands for a unit cell, a grid face has
unit area.  The gradient is the forward difference ``(∇ψ)_a(p) = ψ(p+e_a) − ψ(p)``
and the divergence its negative adjoint (backward differences), so that
``div ∘ ∇`` is the 7-point Laplacian of eq. 31 away from ∂Ω.  Where ``p+e_a`` lies
on the one-ring R, ψ there is the Neumann extension ``ψ_R = E ψ_Ω`` (see
``_extension_matrix``).  With ``G = D_f [I; E]`` the discrete energy of eq. 22 is
``Σ_p g_p ψ_p + Σ_p ‖(Gψ)_p‖``, the ψ-step (eq. 26) is the box-constrained
quadratic ``min gᵀψ + μ/2 ‖d − Gψ − b‖²`` whose optimality condition is
``μ GᵀG ψ = μ Gᵀ(d − b) − g`` (eq. 29), and one red–black Gauss–Seidel sweep of
it, projected to [0, 1], is eq. 31 exactly at every node whose six neighbours are
in Ω.  Because the divergence is the exact adjoint of the gradient including the
extension, a fixed point of the iteration (for fixed region means) is the
minimiser of the discrete relaxed energy whatever μ (μ only sets the speed), with
the Neumann condition built into the operator.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass
from functools import cached_property
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp

from .creases import crease_capacities, solid_normals, solid_of_shell
from .errors import InputError, NumericalError
from .params import SegmentationParams
from .radii import surface_scatter
from .thickness import filled_shape, thickness_channel

log = logging.getLogger(__name__)

__all__ = [
    "split_bregman_two_phase",
    "split_bregman_four_phase",
    "initial_labels",
    "auto_modes",
    "knn_graph",
    "coherent_parts",
    "merge_non_part_boundaries",
    "refine_boundaries",
    "shell_thickness",
    "segment_eigenfunctions",
    "segment_eigenfunctions_many",
]

Progress = Callable[[float, str], None]

_DEFAULTS = SegmentationParams()
#: Upwind chains of ring nodes are followed this many steps when the extension
#: matrix is built; what is left (weights below 1e-10 of a row) goes to the
#: mean of the ring node's neighbours in Ω.
_EXTENSION_STEPS = 32
_PROGRESS_EVERY = 10


# --------------------------------------------------------------------------- operator


@dataclass
class _Operator:
    """Discrete gradient on the nodes of Ω with the boundary condition built in.

    The nodes are numbered internally in red–black order (all nodes with even
    i + j + k, counted from the corner of Ω's bounding box, first), so that each
    half-sweep of Gauss–Seidel works on a contiguous slice;
    ``perm[internal] = position in flat C order``.

    Attributes
    ----------
    n : int
        Nodes in Ω.
    n_ring : int
        Nodes of the one-ring R (6-neighbours of Ω outside Ω).
    perm : (n,) int64
        Internal node → index in ``np.flatnonzero(mask.ravel())``.
    grad : (3n, n) csr
        ``G``: row ``a*n + i`` is the forward difference along axis ``a`` at node i.
    div_t : (n, 3n) csr
        ``Gᵀ`` (minus the divergence).
    colours : list of (csr, slice, ndarray)
        Per colour: the rows of ``GᵀG``, the node slice and 1 / diagonal.
    extension : (n_ring, n) csr
        ``E``: ψ on R = ``E @ ψ`` (internal numbering).
    ring_ijk : (n_ring, 3) int64
        Grid indices of the ring nodes (−1 or n_a just outside the grid).
    """

    n: int
    n_ring: int
    perm: np.ndarray
    grad: sp.csr_matrix
    div_t: sp.csr_matrix
    colours: list
    extension: sp.csr_matrix
    ring_ijk: np.ndarray


def _padded_flat(ijk: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    """Flat C-order index of nodes ``ijk`` (may be −1 or n_a) in the grid padded by one."""
    ps = np.asarray(shape, dtype=np.int64) + 2
    q = ijk.astype(np.int64) + 1
    return (q[:, 0] * ps[1] + q[:, 1]) * ps[2] + q[:, 2]


def _lookup(sorted_keys: np.ndarray, queries: np.ndarray, values: np.ndarray | None = None) -> np.ndarray:
    """Position of each query in ``sorted_keys`` (or ``values`` at it), −1 where absent."""
    if sorted_keys.size == 0:
        return np.full(queries.shape, -1, dtype=np.int64)
    pos = np.searchsorted(sorted_keys, queries)
    np.minimum(pos, sorted_keys.size - 1, out=pos)
    found = sorted_keys[pos] == queries
    if values is not None:
        pos = values[pos]
    return np.where(found, pos, -1)


def _extension_matrix(
    ring_ijk: np.ndarray,
    ring_keys: np.ndarray,
    omega_keys: np.ndarray,
    omega_internal: np.ndarray,
    phi: np.ndarray,
) -> sp.csr_matrix:
    """Neumann extension ``E`` with ψ_R = E ψ_Ω, from ⟨∇ψ, ∇φ⟩ = 0 at the ring nodes.

    At each ring node r the Neumann condition (eq. 29) is discretised by upwind
    differences towards Ω (φ grows into Ω):

        Σ_a |∂_a φ(r)| (ψ(r + s_a e_a) − ψ(r)) = 0,   s_a = sign ∂_a φ(r),

    with ∂_a φ by central differences of the sampled φ; i.e. ψ(r) is the
    |∂_a φ|-weighted mean of its upwind neighbours.  A Taylor expansion of the
    weighted sum gives Σ_a n_a ∂_a ψ = ∂_n ψ, so this is a consistent first-order
    discretisation of ∂_n ψ = 0 with one equation per unknown.  It is solved once:
    upwind neighbours that are themselves ring nodes are eliminated by following
    the chain (at most ``_EXTENSION_STEPS`` steps; the remainder, weights below
    1e-10, goes to the mean of r's neighbours in Ω, the paper's starting value
    p⁽⁰⁾).  Ring nodes with no upwind neighbour in Ω ∪ R take that mean.  Every row
    of E is a convex combination (non-negative, sums to one), so the extension
    reproduces constants exactly and keeps ψ in [0, 1].

    The paper (eq. 30) imposes the condition at the boundary nodes of Ω with
    central differences and solves the resulting under-determined system W p = q
    by steepest descent from p⁽⁰⁾ at every iteration.  W is fixed, so that map too
    is linear in ψ_Ω; the upwind form makes it sparse and monotone and costs one
    sparse product per iteration (folded into the gradient matrix) instead of an
    inner solve.
    """
    m = ring_ijk.shape[0]
    n = omega_internal.shape[0]
    shape = phi.shape
    flat_phi = phi.ravel()
    hi = np.asarray(shape) - 1

    def phi_at(ijk):
        c = np.clip(ijk, 0, hi)
        return flat_phi[(c[:, 0] * shape[1] + c[:, 1]) * shape[2] + c[:, 2]]

    p0_rows, p0_cols = [], []
    o_rows, o_cols, o_w = [], [], []
    r_rows, r_cols, r_w = [], [], []
    weight_sum = np.zeros(m)
    steps = np.eye(3, dtype=np.int64)
    for a in range(3):
        grad_a = 0.5 * (phi_at(ring_ijk + steps[a]) - phi_at(ring_ijk - steps[a]))
        w_a = np.abs(grad_a)
        for s in (1, -1):
            nb = _padded_flat(ring_ijk + s * steps[a], shape)
            io = _lookup(omega_keys, nb, omega_internal)
            in_omega = io >= 0
            p0_rows.append(np.flatnonzero(in_omega))
            p0_cols.append(io[in_omega])
            upwind = (grad_a * s) > 0  # the neighbour on the side where φ grows
            sel_o = upwind & in_omega
            o_rows.append(np.flatnonzero(sel_o))
            o_cols.append(io[sel_o])
            o_w.append(w_a[sel_o])
            ir = _lookup(ring_keys, nb)
            sel_r = upwind & ~in_omega & (ir >= 0)
            r_rows.append(np.flatnonzero(sel_r))
            r_cols.append(ir[sel_r])
            r_w.append(w_a[sel_r])
            weight_sum[sel_o | sel_r] += w_a[sel_o | sel_r]

    r0, c0 = np.concatenate(p0_rows), np.concatenate(p0_cols)
    cnt = np.bincount(r0, minlength=m).astype(np.float64)  # ≥ 1: a ring node touches Ω
    p0 = sp.csr_matrix((1.0 / cnt[r0], (r0, c0)), shape=(m, n))
    good = weight_sum > 0
    inv_sum = np.divide(1.0, weight_sum, out=np.zeros(m), where=good)

    def weights(rows, cols, w, ncols):
        rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        return sp.csr_matrix((w * inv_sum[rows], (rows, cols)), shape=(m, ncols))

    w_o = weights(o_rows, o_cols, o_w, n)
    w_r = weights(r_rows, r_cols, r_w, m)
    # rows without any upwind neighbour take the paper's starting value p0
    base = (w_o + sp.diags((~good).astype(np.float64)) @ p0).tocsr()
    terms = [base]
    y = w_r
    for _ in range(_EXTENSION_STEPS):
        if y.nnz == 0:
            break
        terms.append(y @ base)
        y = y @ w_r
        y.data[y.data < 1e-10] = 0.0
        y.eliminate_zeros()
    if y.nnz:
        terms.append(y @ p0)
    coo = [t.tocoo() for t in terms]
    rows = np.concatenate([c.row for c in coo])
    cols = np.concatenate([c.col for c in coo])
    ext = sp.csr_matrix((np.concatenate([c.data for c in coo]), (rows, cols)), shape=(m, n))  # sums duplicates
    rs = np.asarray(ext.sum(axis=1)).ravel()
    ext = sp.diags(1.0 / rs) @ ext  # restores exact row sums after the pruning
    return ext.tocsr()


def _build_operator(mask: np.ndarray, phi: np.ndarray, boundary: str) -> _Operator:
    """Sparse gradient ``G = D_f [I; E]`` on the nodes of Ω and the rows of ``GᵀG``."""
    if boundary not in ("neumann", "none"):
        raise ValueError(f"boundary must be 'neumann' or 'none', not {boundary!r}")
    shape = mask.shape
    omega_flat = np.flatnonzero(mask.ravel())
    n = omega_flat.size
    ijk = np.stack(np.unravel_index(omega_flat, shape), axis=1).astype(np.int64)
    omega_keys = _padded_flat(ijk, shape)  # ascending, like omega_flat
    # red-black order; the colour is counted from the corner of Ω's bounding box so that
    # padding or shifting the grid does not change the sweep
    parity = (ijk - ijk.min(axis=0)).sum(axis=1) % 2
    perm = np.argsort(parity, kind="stable")
    n_red = int(np.count_nonzero(parity == 0))
    internal = np.empty(n, dtype=np.int64)
    internal[perm] = np.arange(n)
    ijk = ijk[perm]
    keys = omega_keys[perm]
    ps = tuple(int(v) + 2 for v in shape)
    strides = (ps[1] * ps[2], ps[2], 1)
    fwd_keys, fwd_idx, ring_candidates = [], [], []
    for a in range(3):
        for s in (1, -1):
            nk = keys + s * strides[a]
            idx = _lookup(omega_keys, nk, internal)
            ring_candidates.append(nk[idx < 0])
            if s == 1:
                fwd_keys.append(nk)
                fwd_idx.append(idx)
    ring_keys = np.unique(np.concatenate(ring_candidates))
    m = ring_keys.size
    ring_ijk = np.stack(np.unravel_index(ring_keys, ps), axis=1).astype(np.int64) - 1
    if boundary == "neumann" and m:
        ext = _extension_matrix(ring_ijk, ring_keys, omega_keys, internal, phi)
    else:  # 'none': ψ = 0 on the ring
        ext = sp.csr_matrix((m, n))

    # D_f on the extended vector [ψ_Ω; ψ_R] (two entries a row: −1 at the node, +1 at its
    # forward neighbour), then G = D_f [I; E]
    ar = np.arange(n, dtype=np.int64)
    nb = np.concatenate(
        [np.where(idx >= 0, idx, n + _lookup(ring_keys, k)) for idx, k in zip(fwd_idx, fwd_keys)]
    )
    me = np.tile(ar, 3)
    first = np.minimum(me, nb)
    indices = np.stack([first, np.maximum(me, nb)], axis=1).ravel()
    data = np.where(first == me, -1.0, 1.0)
    data = np.stack([data, -data], axis=1).ravel()
    d_f = sp.csr_matrix((data, indices, np.arange(0, 6 * n + 1, 2)), shape=(3 * n, n + m))
    lift = sp.vstack([sp.identity(n, format="csr"), ext], format="csr")
    grad = (d_f @ lift).tocsr()
    grad.eliminate_zeros()
    div_t = grad.T.tocsr()
    lap = (div_t @ grad).tocsr()
    # a node cut off from all others (an isolated node of Ω) has a zero row: it then just
    # follows its data term (a huge step, clipped to 0 or 1)
    inv_diag = 1.0 / np.maximum(lap.diagonal(), 1e-12)
    colours = []
    for s in (slice(0, n_red), slice(n_red, n)):
        colours.append((lap[s], s, inv_diag[s]))
    return _Operator(
        n=n, n_ring=m, perm=perm, grad=grad, div_t=div_t, colours=colours, extension=ext, ring_ijk=ring_ijk
    )


# --------------------------------------------------------------------------- helpers


def _normalise(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each column scaled to unit RMS over the nodes (no centring); returns F and the scales."""
    rms = np.sqrt(np.mean(features * features, axis=0))
    scale = np.where(rms > 0, rms, 1.0)
    return features / scale, rms


def _check_inputs(features, mask, phi, weights, regions):
    feats = np.asarray(features, dtype=np.float64)
    if feats.ndim == 1:
        feats = feats[:, None]
    if feats.ndim != 2:
        raise ValueError(f"features must be (n_omega, Π), got shape {feats.shape}")
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 3:
        raise ValueError(f"mask must be a 3D array, got {mask.ndim}D")
    phi = np.asarray(phi, dtype=np.float64)
    if phi.shape != mask.shape:
        raise ValueError(f"phi has shape {phi.shape}, mask {mask.shape}")
    n = int(np.count_nonzero(mask))
    if feats.shape[0] != n:
        raise ValueError(f"features has {feats.shape[0]} rows but mask has {n} nodes")
    if n == 0:
        raise ValueError("mask is empty")
    if not np.all(np.isfinite(feats)):
        raise ValueError("features contain NaN or infinite values")
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (regions,) or np.any(~(w > 0)):
        raise ValueError(f"weights needs {regions} positive values, got {weights!r}")
    return feats, mask, phi, w


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """Inner product without BLAS (a threaded BLAS dot stalls on a busy machine)."""
    return float(np.einsum("i,i->", a, b))


class _Fidelity:
    """Region means (eqs. 19, 37) and the weighted distances λ_l ‖F − c_l‖² at every node."""

    def __init__(self, feats: np.ndarray, weights: np.ndarray):
        self.ft = np.ascontiguousarray(feats.T)  # (Π, n): one contiguous row per feature
        self.w = weights
        self.k = weights.shape[0]
        self.means: np.ndarray | None = None

    def update(self, labels: np.ndarray) -> np.ndarray:
        """Means of the partition ``labels`` (previous mean kept for an empty region); (k, n) distances."""
        k, ft = self.k, self.ft
        counts = np.bincount(labels, minlength=k).astype(np.float64)
        # the sums of every feature over every region as one matrix product (one BLAS call, not Π
        # bincounts: the update runs once per iteration of every split)
        member = np.zeros((labels.shape[0], k))
        member[np.arange(labels.shape[0]), labels] = 1.0
        sums = (ft @ member).T
        means = sums / np.maximum(counts, 1.0)[:, None]
        empty = counts == 0
        if np.any(empty):
            if self.means is not None:
                means[empty] = self.means[empty]
            else:  # no previous value: a mean no node is close to
                means[empty] = 10.0 * (1.0 + np.abs(ft).max())
        self.means = means
        e = np.empty((k, ft.shape[1]))
        for l in range(k):
            acc = e[l]
            t = ft[0] - means[l, 0]
            np.multiply(t, t, out=acc)
            for a in range(1, ft.shape[0]):
                t = ft[a] - means[l, a]
                t *= t
                acc += t
            acc *= self.w[l]
        return e


class _LevelSet:
    """ψ, d, b of one level-set function and its split-Bregman update (eqs. 26–34)."""

    def __init__(self, op: _Operator, psi0: np.ndarray, mu: float):
        self.op = op
        self.mu = float(mu)
        self.psi = np.array(psi0, dtype=np.float64)
        grad = op.grad @ self.psi
        self.b = np.zeros(3 * op.n)
        self.d_minus_b = np.zeros(3 * op.n)
        self.tv = float(self._norm(grad).sum())

    def _norm(self, v: np.ndarray) -> np.ndarray:
        v3 = v.reshape(3, -1)
        out = v3[0] * v3[0]
        out += v3[1] * v3[1]
        out += v3[2] * v3[2]
        return np.sqrt(out, out=out)

    def step(self, g: np.ndarray) -> float:
        """One split-Bregman iteration with data term g; returns ‖ψⁿ⁺¹ − ψⁿ‖₂²."""
        op, mu = self.op, self.mu
        psi = self.psi
        old = psi.copy()
        # ψ-step: one red-black Gauss-Seidel sweep of μ GᵀG ψ = μ Gᵀ(d − b) − g, projected (eq. 31)
        rhs = op.div_t @ self.d_minus_b
        rhs -= g * (1.0 / mu)
        for rows, s, inv_diag in op.colours:
            res = rows @ psi
            res -= rhs[s]
            res *= inv_diag
            part = psi[s]
            part -= res
            np.clip(part, 0.0, 1.0, out=part)
        # d-step: isotropic shrinkage of v = ∇ψ + b with threshold 1/μ (eq. 34), d = f v with
        # f = max(‖v‖ − 1/μ, 0) / ‖v‖; b-update (eq. 28): b = v − d = (1 − f) v; d − b = (2f − 1) v
        grad = op.grad @ psi
        v = grad + self.b
        nv = self._norm(v)
        f = nv - 1.0 / mu
        np.maximum(f, 0.0, out=f)
        np.divide(f, nv, out=f, where=nv > 0)
        v3 = v.reshape(3, -1)
        np.multiply(v3, 1.0 - f, out=self.b.reshape(3, -1))
        f *= 2.0
        f -= 1.0
        np.multiply(v3, f, out=self.d_minus_b.reshape(3, -1))
        self.tv = float(self._norm(grad).sum())
        old -= psi
        return _dot(old, old)


def _kmeans(feats: np.ndarray, k: int, seed: int = 0, iters: int = 100) -> np.ndarray:
    """Deterministic k-means (k-means++ seeding from ``seed``, Lloyd iterations)."""
    rng = np.random.default_rng(seed)
    n = feats.shape[0]
    centres = [feats[rng.integers(n)]]
    for _ in range(1, k):
        d2 = np.min(((feats[:, None, :] - np.asarray(centres)[None]) ** 2).sum(axis=2), axis=1)
        total = d2.sum()
        if total <= 0:
            centres.append(feats[rng.integers(n)])
        else:
            centres.append(feats[rng.choice(n, p=d2 / total)])
    c = np.asarray(centres)
    labels = np.zeros(n, dtype=np.int64)
    for it in range(iters):
        d2 = ((feats[:, None, :] - c[None]) ** 2).sum(axis=2)
        new = np.argmin(d2, axis=1)
        if it and np.array_equal(new, labels):
            break
        labels = new
        for j in range(k):
            sel = labels == j
            if np.any(sel):
                c[j] = feats[sel].mean(axis=0)
    return labels


def _face_adjacency(graph: tuple[np.ndarray, np.ndarray], labels: np.ndarray, k: int,
                    weights: np.ndarray | None = None) -> np.ndarray:
    """(k, k) number of edges of Ω's :func:`grid_graph` joining label i and label j (labels in C order of Ω);
    with ``weights`` (one per edge) their sum instead."""
    rows, cols = graph
    x, y = labels[rows], labels[cols]
    ok = x != y
    if weights is None:
        adj = np.zeros((k, k), dtype=np.int64)
        np.add.at(adj, (x[ok], y[ok]), 1)
    else:
        adj = np.zeros((k, k), dtype=np.float64)
        np.add.at(adj, (x[ok], y[ok]), np.asarray(weights, dtype=np.float64)[ok])
    return adj + adj.T


def _gray_codes(mask: np.ndarray, clusters: np.ndarray) -> np.ndarray:
    """Map 4 clusters to the region codes 0..3 of eq. 35 so that neighbours differ in one ψ.

    Between regions whose codes differ in both bits the cut is paid twice (once by
    each ψ); the assignment minimising Σ adjacency × Hamming distance avoids that.
    """
    adj = _face_adjacency(grid_graph(mask), clusters, 4)
    ham = np.array([[bin(i ^ j).count("1") for j in range(4)] for i in range(4)])
    best, best_cost = None, None
    for perm in itertools.permutations(range(4)):
        p = np.asarray(perm)
        cost = int(np.sum(adj * ham[p][:, p]))
        if best_cost is None or cost < best_cost:
            best, best_cost = p, cost
    return best[clusters]


def initial_labels(
    features: np.ndarray, regions: int, method: str = "sign", mask: np.ndarray | None = None
) -> np.ndarray:
    """Initial partition of the nodes (region codes as returned by the algorithms).

    Parameters
    ----------
    features : (n, Π) array
        Features at the nodes (normalised or not; only signs and clusters matter).
    regions : {2, 4}
    method : {'sign', 'kmeans'}
        'sign': 2 regions = sign of the first feature (code 0 where f_1 ≥ 0);
        4 regions = signs of the first two features, code ``2 [f_1 < 0] + [f_2 < 0]``,
        or, with a single feature, its sign and the sign of f_1 minus its mean over
        each half (quartile-like split of the one mode).
        'kmeans': k-means of the normalised F (deterministic seed 0); with 4 regions
        the clusters are given the codes that make neighbouring clusters differ in
        one level set only (needs ``mask``).
    mask : 3D bool array, optional
        Ω, needed by 'kmeans' with 4 regions.

    Returns
    -------
    labels : (n,) int64
        0/1 for two regions, 0..3 for four (Ω_1..Ω_4 of eq. 35).
    """
    feats = np.asarray(features, dtype=np.float64)
    if feats.ndim == 1:
        feats = feats[:, None]
    if method == "sign":
        f1 = feats[:, 0]
        b1 = (f1 < 0).astype(np.int64)
        if regions == 2:
            return b1
        if feats.shape[1] >= 2:
            b2 = (feats[:, 1] < 0).astype(np.int64)
        else:
            b2 = np.zeros_like(b1)
            for half in (0, 1):
                sel = b1 == half
                if np.any(sel):
                    b2[sel] = (f1[sel] < f1[sel].mean()).astype(np.int64)
            # keep the two middle quarters adjacent in ψ_2 (Gray order along f_1)
            b2 = np.where(b1 == 1, 1 - b2, b2)
        return 2 * b1 + b2
    if method == "kmeans":
        f, _ = _normalise(feats)
        cl = _kmeans(f, regions)
        if regions == 2:
            # region 1 (code 0) = the cluster with the larger mean of f_1, as with 'sign'
            m0 = f[cl == 0, 0].mean() if np.any(cl == 0) else -np.inf
            m1 = f[cl == 1, 0].mean() if np.any(cl == 1) else -np.inf
            return cl if m0 >= m1 else 1 - cl
        if mask is None:
            raise ValueError("kmeans initialisation with 4 regions needs the mask")
        return _gray_codes(np.asarray(mask, bool), cl)
    raise ValueError(f"init must be 'sign' or 'kmeans', not {method!r}")


def _run(
    level_sets: list[_LevelSet],
    fidelity: _Fidelity,
    tol: float,
    max_iter: int,
    stable_iter: int,
    progress: Progress | None,
):
    """The outer loop shared by Algorithms 1 and 2 (internal node order)."""
    n = level_sets[0].op.n
    four = len(level_sets) == 2

    def codes():
        if not four:
            return (level_sets[0].psi < 0.5).astype(np.int64)
        return 2 * (level_sets[0].psi < 0.5) + (level_sets[1].psi < 0.5)

    def energy(e):
        if not four:
            psi = level_sets[0].psi
            data = _dot(e[0], psi) + _dot(e[1], 1.0 - psi)
        else:
            p1, p2 = level_sets[0].psi, level_sets[1].psi
            q1, q2 = 1.0 - p1, 1.0 - p2
            data = _dot(e[0], p1 * p2) + _dot(e[1], p1 * q2) + _dot(e[2], q1 * p2) + _dot(e[3], q1 * q2)
        return float(data) + sum(ls.tv for ls in level_sets)

    labels = codes()
    e = fidelity.update(labels)  # c⁰ from the initial partition
    energies, changes, flips = [], [], []
    stable = 0
    reason = "max_iter"
    it = 0
    while it < max_iter:
        if not four:
            g = [e[0] - e[1]]  # g of eq. 21
        else:
            p1, p2 = level_sets[0].psi, level_sets[1].psi
            g = [
                (e[0] - e[2]) * p2 + (e[1] - e[3]) * (1.0 - p2),  # eq. 40
                (e[0] - e[1]) * p1 + (e[2] - e[3]) * (1.0 - p1),  # eq. 41
            ]
        change2 = sum(ls.step(gp) for ls, gp in zip(level_sets, g))
        it += 1
        new_labels = codes()
        flipped = int(np.count_nonzero(new_labels != labels))
        labels = new_labels
        if flipped:  # c for the next iteration (eqs. 19, 37); unchanged if no node moved
            e = fidelity.update(labels)
        energies.append(energy(e))
        change = float(np.sqrt(change2 / (n * len(level_sets))))
        changes.append(change)
        flips.append(flipped)
        stable = stable + 1 if flipped == 0 else 0
        if progress is not None and it % _PROGRESS_EVERY == 0:
            progress(it / max_iter, f"split Bregman iteration {it}")
        if change <= tol:
            reason = "tol"
            break
        if stable >= stable_iter:
            reason = "stable_labels"
            break
    history = {
        "energies": np.asarray(energies, dtype=np.float64),
        "changes": np.asarray(changes, dtype=np.float64),
        "label_changes": np.asarray(flips, dtype=np.int64),
        "iterations": it,
        "stop_reason": reason,
        "means": fidelity.means.copy(),
    }
    return labels, history


def _solve(features, mask, phi, weights, regions, mu, tol, max_iter, stable_iter, init_labels, boundary, progress):
    """Validate, normalise, build the operator, run; results in flat C order."""
    feats, mask, phi, w = _check_inputs(features, mask, phi, weights, regions)
    feats, _ = _normalise(feats)
    if init_labels is None:
        init = initial_labels(feats, regions, "sign")
    else:
        init = np.asarray(init_labels).astype(np.int64).ravel()
        if init.shape != (feats.shape[0],) or np.any((init < 0) | (init >= regions)):
            raise ValueError(f"init_labels must be (n_omega,) with values in 0..{regions - 1}")
    for name, value in (("mu", mu), ("tol", tol)):
        if not value > 0:
            raise ValueError(f"{name} must be positive, got {value!r}")
    if int(max_iter) < 1 or int(stable_iter) < 1:
        raise ValueError("max_iter and stable_iter must be at least 1")
    op = _build_operator(mask, phi, boundary)
    perm = op.perm
    init = init[perm]
    if regions == 2:
        level_sets = [_LevelSet(op, init == 0, mu)]
    else:
        level_sets = [_LevelSet(op, init < 2, mu), _LevelSet(op, init % 2 == 0, mu)]  # Ω1∪Ω2, Ω1∪Ω3
    fidelity = _Fidelity(feats[perm], w)
    labels_int, history = _run(level_sets, fidelity, tol, int(max_iter), int(stable_iter), progress)
    labels = np.empty_like(labels_int)
    labels[perm] = labels_int
    psi = np.empty((len(level_sets), op.n))
    for p, ls in enumerate(level_sets):
        psi[p, perm] = ls.psi
    history["ring_nodes"] = op.n_ring
    return labels, (psi[0] if regions == 2 else psi), history


# --------------------------------------------------------------------------- algorithms


def split_bregman_two_phase(
    features,
    mask,
    phi,
    *,
    weights=(1.0, 1.0),
    mu: float = _DEFAULTS.mu,
    tol: float = _DEFAULTS.tol,
    max_iter: int = _DEFAULTS.max_iter,
    stable_iter: int = _DEFAULTS.stable_iter,
    init_labels=None,
    boundary: str = _DEFAULTS.boundary,
    return_history: bool = False,
    progress: Progress | None = None,
):
    """Two-region VPCMS segmentation of Ω by split Bregman (Algorithm 1).

    Minimises, alternately in the region means c_1, c_2 and in ψ, the relaxed
    energy of Theorem 2 (eq. 21)

        ∫_Ω (λ_1 ‖F − c_1‖² − λ_2 ‖F − c_2‖²) ψ dx + ∫_Ω ‖∇ψ‖ dx,   0 ≤ ψ ≤ 1,

    with the Neumann condition ⟨∇ψ, ∇φ⟩ = 0 on ∂Ω; region 1 is {ψ ≥ ½}.

    Parameters
    ----------
    features : (n_omega, Π) array
        F at the nodes of Ω in flat C order (``np.flatnonzero(mask.ravel())``).
        Each column is scaled to unit RMS over the nodes before use (not centred:
        the model is invariant to translating F), so that λ, μ and ``tol`` mean the
        same on every input.  A 1D array is one feature.
    mask : (nx, ny, nz) bool array
        Ω on the grid.
    phi : (nx, ny, nz) array
        φ on the grid; only its gradient at the nodes just outside Ω is used (the
        normal of the Neumann condition, pointing into Ω).
    weights : (2,) sequence of float, optional
        λ_1, λ_2 (eq. 15).  The paper uses 1, 1.
    mu : float, optional
        Split-Bregman penalty μ (eq. 24).  It does not change the minimiser, only
        the path: a small μ lets the data term move ψ fast (g/μ in eq. 31) and
        shrinks d strongly (threshold 1/μ in eq. 34).
    tol : float, optional
        ε_0: stop when ‖ψⁿ⁺¹ − ψⁿ‖₂ / √n ≤ tol (the RMS change per node, so the
        same tol means the same at every grid size; the paper's ‖·‖₂ unscaled).
    max_iter : int, optional
        N_0, the most iterations.
    stable_iter : int, optional
        Also stop when no node has changed region for this many consecutive
        iterations (ψ need not become stationary: a few nodes keep oscillating
        below the threshold ½ while the partition is fixed).
    init_labels : (n_omega,) int array, optional
        Initial partition: 0 = region 1 (ψ⁰ = 1), 1 = region 2 (ψ⁰ = 0).  Default:
        the sign of the first feature (region 1 where f_1 ≥ 0).
    boundary : {'neumann', 'none'}, optional
        'neumann': ψ on the one-ring R outside Ω is the Neumann extension of ψ
        (see Notes); 'none': ψ = 0 on R (zero padding, the boundary condition
        ignored) — for comparison only.
    return_history : bool, optional
        Also return a dict with the energy and the change of every iteration.
    progress : callable, optional
        ``progress(fraction, message)``, called every few iterations.

    Returns
    -------
    labels : (n_omega,) int64
        0 for region 1 ({ψ ≥ ½}), 1 for region 2.
    psi : (n_omega,) float64
        The final ψ.
    history : dict
        Only if ``return_history``: ``energies`` (iterations,) the relaxed energy
        after each iteration (see Notes); ``changes`` (iterations,) the RMS change of
        ψ; ``label_changes`` (iterations,) the nodes that changed region;
        ``iterations``; ``stop_reason`` ('tol', 'stable_labels' or 'max_iter');
        ``means`` (2, Π) the final c_l of the normalised F.

    Notes
    -----
    Each iteration (Algorithm 1): c_l = region means of F (eq. 19, H(ψ − ½));
    g = λ_1‖F − c_1‖² − λ_2‖F − c_2‖²; ψ-step = one projected red–black
    Gauss–Seidel sweep of eq. 29, which is eq. 31 at nodes whose six neighbours are
    in Ω; d = shrink(∇ψ + b, 1/μ) (eq. 34); b ← b + ∇ψ − d (eq. 28).

    Grid units (h = 1): a node weighs one unit cell and a grid face has unit area,
    so with unit-RMS features the data term is O(1) per node and the cut costs
    about one per grid face it crosses.

    The gradient is the forward difference, the divergence its exact negative
    adjoint.  At the forward neighbours on R, ψ is ``E ψ_Ω`` with E the upwind
    discretisation of ⟨∇ψ, ∇φ⟩ = 0 at the ring nodes, built once (a sparse,
    row-stochastic matrix; see ``_extension_matrix``).  It plays the part of the
    paper's least-squares extension (eq. 30), which solves the central-difference
    form of the same condition at the boundary nodes of Ω at every iteration.

    The energy reported is eq. 21 plus the term ∫ λ_2 ‖F − c_2‖² that eq. 21
    drops because it does not depend on ψ, i.e.
    Σ λ_1‖F − c_1‖² ψ + λ_2‖F − c_2‖² (1 − ψ) + Σ ‖∇ψ‖, evaluated with the
    means of the partition after the iteration.  It is then comparable from one
    iteration to the next although c changes, and equals eq. 15 (the Mumford–Shah
    energy) when ψ is binary.

    References
    ----------
    .. [1] Li, Zhang, Yang, Xu, Xu, "Point cloud surface segmentation based on
           volumetric eigenfunctions of the Laplace–Beltrami operator", CAGD 2019,
           §4.2, Algorithm 1.
    .. [2] Goldstein, Bresson, Osher, "Geometric applications of the split Bregman
           method: segmentation and surface reconstruction", J. Sci. Comput. 45 (2010).
    """
    labels, psi, history = _solve(
        features, mask, phi, weights, 2, mu, tol, max_iter, stable_iter, init_labels, boundary, progress
    )
    if return_history:
        return labels, psi, history
    return labels, psi


def split_bregman_four_phase(
    features,
    mask,
    phi,
    *,
    weights=(1.0, 1.0, 1.0, 1.0),
    mu: float = _DEFAULTS.mu,
    tol: float = _DEFAULTS.tol,
    max_iter: int = _DEFAULTS.max_iter,
    stable_iter: int = _DEFAULTS.stable_iter,
    init_labels=None,
    boundary: str = _DEFAULTS.boundary,
    return_history: bool = False,
    progress: Progress | None = None,
):
    """Four-region VPCMS segmentation of Ω with two level sets (Algorithm 2).

    The regions of eq. 35 are Ω_1 = {ψ_1 ≥ ½, ψ_2 ≥ ½}, Ω_2 = {ψ_1 ≥ ½, ψ_2 < ½},
    Ω_3 = {ψ_1 < ½, ψ_2 ≥ ½}, Ω_4 = {ψ_1 < ½, ψ_2 < ½}.  Each iteration computes
    the region means (eq. 37), g_1 and g_2 from ψ_1ⁿ, ψ_2ⁿ (eqs. 40–41), and one
    split-Bregman update of each ψ_p with its own d_p, b_p (eqs. 43–45), each as in
    :func:`split_bregman_two_phase`.

    Parameters
    ----------
    features : (n_omega, Π) array
        F at the nodes of Ω in flat C order; each column scaled to unit RMS.
    mask : (nx, ny, nz) bool array
        Ω on the grid.
    phi : (nx, ny, nz) array
        φ on the grid (normal of the Neumann condition).
    weights : (4,) sequence of float, optional
        λ_1..λ_4 (eq. 36).
    mu, tol, max_iter, stable_iter, boundary, progress
        As in :func:`split_bregman_two_phase`; the change for ``tol`` is the RMS over
        both level sets, ‖(ψ_1, ψ_2)ⁿ⁺¹ − (ψ_1, ψ_2)ⁿ‖₂ / √(2n).  (The paper runs a
        fixed N_0 iterations; the two other stops are offered as for two regions.)
    init_labels : (n_omega,) int array, optional
        Initial regions 0..3 (Ω_1..Ω_4).  Default: signs of the first two features
        (code 2 [f_1 < 0] + [f_2 < 0]), or with one feature its sign and the sign
        about its mean on each half.
    return_history : bool, optional
        Also return the history dict (as for two regions, ``means`` (4, Π)).

    Returns
    -------
    labels : (n_omega,) int64
        Region 0..3 of each node (Ω_1..Ω_4); some may be empty.
    psi : (2, n_omega) float64
        ψ_1 and ψ_2.
    history : dict
        Only if ``return_history``.

    Notes
    -----
    The energy reported is the multilinear relaxation of eq. 36,
    Σ_l λ_l‖F − c_l‖² M_l(ψ_1, ψ_2) + Σ‖∇ψ_1‖ + Σ‖∇ψ_2‖ with
    M_1 = ψ_1ψ_2, M_2 = ψ_1(1 − ψ_2), M_3 = (1 − ψ_1)ψ_2, M_4 = (1 − ψ_1)(1 − ψ_2);
    g_1 and g_2 are its partial derivatives in ψ_1 and ψ_2.  It equals eq. 36 when
    ψ_1, ψ_2 are binary.  A cut between regions whose codes differ in both level sets
    (Ω_1 | Ω_4, Ω_2 | Ω_3) is paid twice.

    References
    ----------
    .. [1] Li et al., CAGD 2019, §4.3, Algorithm 2.
    .. [2] Vese, Chan, "A multiphase level set framework for image segmentation
           using the Mumford and Shah model", IJCV 50 (2002).
    """
    labels, psi, history = _solve(
        features, mask, phi, weights, 4, mu, tol, max_iter, stable_iter, init_labels, boundary, progress
    )
    if return_history:
        return labels, psi, history
    return labels, psi


# --------------------------------------------------------------------------- any number of regions


def _two_means_threshold(values: np.ndarray) -> float:
    """Threshold of the exact best two-means split of 1-D ``values`` (sorted prefix sums)."""
    s = np.sort(values)
    n = s.size
    if n < 2 or s[0] == s[-1]:
        return float(s[0]) if n else 0.0
    c, c2 = np.cumsum(s), np.cumsum(s * s)
    left_n = np.arange(1, n, dtype=np.float64)
    right_n = n - left_n
    left = c2[:-1] - c[:-1] ** 2 / left_n
    right = (c2[-1] - c2[:-1]) - (c[-1] - c[:-1]) ** 2 / right_n
    cost = left + right
    cost[s[1:] == s[:-1]] = np.inf  # a threshold must fall between distinct values
    j = int(np.argmin(cost))
    return 0.5 * float(s[j] + s[j + 1])


def _principal_split(feats: np.ndarray, at: str = "two-means") -> np.ndarray:
    """Initial two-region partition of a region: best two-means cut of F along its principal axis.

    Returns codes 0 (the side with the larger projection) and 1.  The sign of the
    principal axis is fixed by its largest component, so the codes do not depend on
    the node order.  ``at='median'`` cuts at the median projection instead (two halves of
    the nodes, where the two-means cut would take a few outlying nodes off).
    """
    centred = feats - feats.mean(axis=0)
    cov = centred.T @ centred
    w, v = np.linalg.eigh(cov)
    axis = v[:, -1]
    axis = axis * np.sign(axis[np.argmax(np.abs(axis))])
    proj = centred @ axis
    threshold = float(np.median(proj)) if at == "median" else _two_means_threshold(proj)
    return (proj < threshold).astype(np.int64)


def _sse(feats: np.ndarray) -> float:
    """Σ ‖F − mean‖² over the rows."""
    if feats.shape[0] == 0:
        return 0.0
    centred = feats - feats.mean(axis=0)
    return float(np.einsum("ij,ij->", centred, centred))


def _cut_faces(volume: np.ndarray) -> int:
    """Grid faces between two nodes of the region (value ≥ 0) with different values."""
    cut = 0
    for a in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[a] = slice(0, -1)
        hi[a] = slice(1, None)
        x, y = volume[tuple(lo)], volume[tuple(hi)]
        cut += int(np.count_nonzero((x >= 0) & (y >= 0) & (x != y)))
    return cut


def _min_region_nodes(params: SegmentationParams, n: int) -> int:
    """The fewest nodes a region (or a piece of Ω that starts as one) may have: ``min_region_fraction`` of ``n``."""
    return max(int(np.ceil(params.min_region_fraction * n)), 1)


def _pieces_of_mask(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """The connected piece (6-neighbourhood, 0-based) of every node of ``mask`` in C order, and their count."""
    from scipy import ndimage

    comp, count = ndimage.label(mask, structure=ndimage.generate_binary_structure(3, 1))
    return comp[mask] - 1, int(count)


@dataclass
class _Candidate:
    """The best two-region split of one region: its energy gain and the resulting parts."""

    gain: float
    parts: list  # node positions (into the Ω node list) of each connected part
    iterations: int


class _RecursiveSplitter:
    """Recursive two-region VPCMS splits of Ω into connected regions (any K, automatic K).

    Energy: the piecewise-constant Mumford–Shah energy of the paper (eq. 15 with unit
    λ) for a partition into regions R: ``Σ_R Σ_{p∈R} ‖F_p − c_R‖² + #(grid faces between
    regions)``, in grid units as in :func:`split_bregman_two_phase`.  The split of a
    region is Algorithm 1 on that region alone (its nodes as Ω, φ set to 0 outside it so
    that the Neumann extension points into the region, i.e. ∂ψ/∂n = 0 on its whole
    boundary, the cut included), started from the best two-means cut along the
    principal axis of F in the region.  Pieces of the result smaller than ``min_nodes``
    return to the other side; every remaining connected piece (6-neighbourhood) becomes
    a region.  The gain of the split is the drop of the energy.  At every step the
    region with the largest gain is split (greedy divisive clustering), and each step's
    partition is kept, so one run serves every K.

    A region's split is solved only when it could be the best: no split gains more than
    the region's own data term (``data_weight`` × its SSE; the parts' terms and the cut
    are ≥ 0), so the regions are visited in decreasing order of that bound and the visit
    stops at the first whose bound is below the best gain found.  The choice is exactly
    the exhaustive one (ties included: equal gains go to the lowest region id); the
    regions that never come close (most leaves of a deep hierarchy) are never solved.
    """

    #: False: solve every region's split (the exhaustive search, the tests' reference)
    prune = True

    def __init__(self, feats: np.ndarray, mask: np.ndarray, phi: np.ndarray, params: SegmentationParams,
                 merge_columns: int | None = None, graph: tuple[np.ndarray, np.ndarray] | None = None,
                 pieces: tuple[np.ndarray, int] | None = None):
        from scipy import ndimage

        self.feats = feats
        self.merge_columns = merge_columns
        self._graph = graph  # Ω's grid graph for the merges (the caller's, or built on the first merge)
        self.mask = mask
        self.phi = phi
        self.params = params
        self.n = feats.shape[0]
        self.ijk = np.stack(np.nonzero(mask), axis=1).astype(np.int64)  # C order = feature order
        self.min_nodes = _min_region_nodes(params, self.n)
        self.total_sse = _sse(feats)
        self.data_weight = float(params.data_weight)
        self.iterations = 0
        self._ndimage = ndimage
        self._structure = ndimage.generate_binary_structure(3, 1)
        # initial regions: the connected pieces of Ω (the caller's, or labelled here); tiny ones go
        # with the largest
        comp, count = pieces if pieces is not None else _pieces_of_mask(mask)
        sizes = np.bincount(comp, minlength=count)
        big = np.flatnonzero(sizes >= self.min_nodes)
        if big.size == 0:
            big = np.array([int(np.argmax(sizes))])
        largest = big[np.argmax(sizes[big])]
        comp = np.where(np.isin(comp, big), comp, largest)
        self.regions: dict[int, np.ndarray] = {}
        for c in big:
            self.regions[len(self.regions)] = np.flatnonzero(comp == c)
        self.labels = np.empty(self.n, dtype=np.int64)
        for r, nodes in self.regions.items():
            self.labels[nodes] = r
        self._next_id = len(self.regions)
        self._candidates: dict[int, _Candidate | None] = {}
        self._bounds: dict[int, float] = {}  # data_weight × SSE of each region: no split gains more
        self.solved = 0  # split problems solved

    # ---------------------------------------------------------------- one split
    def _candidate(self, r: int) -> _Candidate | None:
        if r in self._candidates:
            return self._candidates[r]
        nodes = self.regions[r]
        cand = None
        if nodes.size >= 2 * self.min_nodes:
            cand = self._split(nodes)
            self.solved += 1
        self._candidates[r] = cand
        return cand

    def _bound(self, r: int) -> float:
        if r not in self._bounds:
            self._bounds[r] = self.data_weight * _sse(self.feats[self.regions[r]])
        return self._bounds[r]

    def _best(self) -> tuple[int | None, _Candidate | None]:
        """The region whose split gains most (lowest id among equal gains) and that split."""
        order = sorted(self.regions, key=lambda r: (-self._bound(r), r)) if self.prune else sorted(self.regions)
        best_r, best = None, None
        for r in order:
            if self.prune and best is not None and self._bound(r) < best.gain:
                break  # every region after this one has a bound, hence a gain, below best's
            c = self._candidate(r)
            if c is not None and (best is None or c.gain > best.gain or (c.gain == best.gain and r < best_r)):
                best_r, best = r, c
        return best_r, best

    def _split(self, nodes: np.ndarray) -> _Candidate | None:
        p = self.params
        ijk = self.ijk[nodes]
        lo = np.maximum(ijk.min(axis=0) - 2, 0)
        hi = np.minimum(ijk.max(axis=0) + 3, np.asarray(self.mask.shape))
        box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
        local = ijk - lo
        sub = np.zeros(tuple(int(v) for v in hi - lo), dtype=bool)
        sub[local[:, 0], local[:, 1], local[:, 2]] = True
        phi_sub = np.where(sub, self.phi[box], 0.0)
        feats = self.feats[nodes]
        init = _principal_split(feats)
        if init.min() == init.max():
            return None
        op = _build_operator(sub, phi_sub, p.boundary)
        perm = op.perm
        level_sets = [_LevelSet(op, (init == 0)[perm], p.mu)]
        fidelity = _Fidelity(feats[perm], np.full(2, self.data_weight))
        lab_int, hist = _run(level_sets, fidelity, p.tol, p.max_iter, p.stable_iter, None)
        self.iterations += int(hist["iterations"])
        side = np.empty_like(lab_int)
        side[perm] = lab_int
        parts = self._pieces(sub, local, side)
        if len(parts) < 2:
            return None
        vol = np.full(sub.shape, -1, dtype=np.int64)
        part_of = np.empty(nodes.size, dtype=np.int64)
        for j, q in enumerate(parts):
            part_of[q] = j
        vol[local[:, 0], local[:, 1], local[:, 2]] = part_of
        gain = self.data_weight * (_sse(feats) - sum(_sse(feats[q]) for q in parts)) - _cut_faces(vol)
        return _Candidate(float(gain), [nodes[q] for q in parts], int(hist["iterations"]))

    def _pieces(self, sub: np.ndarray, local: np.ndarray, side: np.ndarray) -> list[np.ndarray]:
        """Connected pieces of the two sides (local node positions), tiny ones returned to the other side."""
        label, structure = self._ndimage.label, self._structure
        vol = np.zeros(sub.shape, dtype=bool)
        at = (local[:, 0], local[:, 1], local[:, 2])
        side = side.copy()
        for _ in range(2):
            flip = np.zeros(side.size, dtype=bool)
            for s in (0, 1):
                vol[...] = False
                vol[at] = side == s
                comp, count = label(vol, structure=structure)
                c = comp[at]
                sizes = np.bincount(c, minlength=count + 1)
                flip |= (side == s) & (sizes[c] < self.min_nodes)
            if not np.any(flip):
                break
            side[flip] = 1 - side[flip]
        pieces = []
        for s in (0, 1):
            vol[...] = False
            vol[at] = side == s
            comp, count = label(vol, structure=structure)
            c = comp[at]
            for j in range(1, count + 1):
                pieces.append(np.flatnonzero(c == j))
        if len(pieces) < 2:
            return pieces
        keep = np.array([q.size for q in pieces]) >= self.min_nodes
        if np.count_nonzero(keep) < 2:
            return []
        small = [q for q, k in zip(pieces, keep) if not k]
        pieces = [q for q, k in zip(pieces, keep) if k]
        if small:  # still tiny after the flips (a sliver touching neither side): join the largest piece
            big = int(np.argmax([q.size for q in pieces]))
            pieces[big] = np.sort(np.concatenate([pieces[big]] + small))
        return pieces

    # ---------------------------------------------------------------- the hierarchy
    def run(self, target: int, auto: bool, max_regions: int, threshold: float, progress: Progress | None = None):
        """Split until ``target`` regions, and with ``auto`` until the gain rule stops.

        Below ``target`` the best split is taken even where it raises the energy (a negative
        gain); the splitting stops short of ``target`` only where no region can be split into
        parts of ``min_region_fraction`` of Ω.

        Returns
        -------
        states : list of (n,) int64 arrays
            The partition after 0, 1, 2, … splits (region ids, not renumbered).
        gains : list of float
            Energy drop of each split.
        auto_state : int or None
            Index in ``states`` chosen by the automatic rule: the last partition before
            the best available gain fell below ``threshold`` × (data term of Ω as one
            region), or the first with at least ``max_regions`` regions.
        """
        states = [self.labels.copy()]
        gains: list[float] = []
        auto_state = None
        limit = self.data_weight * self.total_sse * threshold
        goal = max(target, max_regions if auto else 0)
        while True:
            n_regions = len(self.regions)
            if auto and auto_state is None and n_regions >= max_regions:
                auto_state = len(states) - 1
            if n_regions >= target and (not auto or auto_state is not None):
                break
            best_r, best = self._best()
            if auto and auto_state is None and (best is None or best.gain < limit):
                auto_state = len(states) - 1
                if n_regions >= target:
                    break
            # below a given K the best split is taken even where it raises the energy (a cut that costs
            # more than it fits): the caller asked for K regions, and the energy only orders the splits
            if best is None or (best.gain <= 0 and n_regions >= target):
                break
            del self.regions[best_r]
            self._candidates.pop(best_r, None)
            self._bounds.pop(best_r, None)
            for q in best.parts:
                self.regions[self._next_id] = q
                self.labels[q] = self._next_id
                self._next_id += 1
            states.append(self.labels.copy())
            gains.append(best.gain)
            if progress is not None:
                progress(min(len(self.regions) / max(goal, 1), 1.0), f"{len(self.regions)} regions")
        if auto and auto_state is None:
            auto_state = len(states) - 1
        return states, gains, auto_state

    def merge_to(self, labels: np.ndarray, k: int) -> tuple[np.ndarray, int]:
        """Merge regions of ``labels`` until ``k`` are left: the adjacent pair of least energy increase.

        The increase of merging a and b is ``n_a n_b / (n_a + n_b) ‖c_a − c_b‖² − cut_ab``
        (data term up, the cut between them gone), the means ``c`` over the first
        ``merge_columns`` features (all when None: the thickness channel, appended last,
        is left out so that a thin connector goes before the parts it joins).  Returns the labels 0..k−1 and the
        number of merges.
        """
        lab, _ = _renumber(labels)
        lab = lab.astype(np.int64)
        merges = 0
        feats = self.feats if self.merge_columns is None else self.feats[:, : self.merge_columns]
        if lab.max() + 1 > k and self._graph is None:
            self._graph = grid_graph(self.mask)
        while lab.max() + 1 > k:
            m = int(lab.max()) + 1
            counts = np.bincount(lab, minlength=m).astype(np.float64)
            sums = np.stack([np.bincount(lab, weights=f, minlength=m) for f in feats.T], axis=1)
            means = sums / counts[:, None]
            adj = _face_adjacency(self._graph, lab, m).astype(np.float64)
            d2 = ((means[:, None, :] - means[None, :, :]) ** 2).sum(axis=2)
            cost = self.data_weight * counts[:, None] * counts[None, :] / (counts[:, None] + counts[None, :]) * d2 - adj
            allowed = adj > 0
            if not np.any(allowed):  # nothing adjacent (pieces of Ω): the closest means
                allowed = ~np.eye(m, dtype=bool)
            cost = np.where(allowed, cost, np.inf)
            np.fill_diagonal(cost, np.inf)
            a, b = np.unravel_index(int(np.argmin(cost)), cost.shape)
            lab[lab == max(a, b)] = min(a, b)
            lab, _ = _renumber(lab)
            lab = lab.astype(np.int64)
            merges += 1
        return lab, merges


# --------------------------------------------------------------------------- coherent parts


def knn_graph(points: np.ndarray, k: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Edges ``(rows, cols)`` of the k-nearest-neighbour graph of ``points`` (each point to its k nearest)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    n = pts.shape[0]
    kk = min(k + 1, n)
    _, nb = cKDTree(pts).query(pts, k=kk)
    nb = nb.reshape(n, kk)
    rows = np.repeat(np.arange(n, dtype=np.int64), kk - 1)
    cols = nb[:, 1:].reshape(-1).astype(np.int64)
    return rows, cols


def _pieces_of_labels(n: int, rows: np.ndarray, cols: np.ndarray, labels: np.ndarray) -> tuple[int, np.ndarray]:
    from scipy.sparse.csgraph import connected_components

    same = labels[rows] == labels[cols]
    g = sp.coo_matrix((np.ones(int(np.count_nonzero(same)), dtype=np.int8), (rows[same], cols[same])), shape=(n, n))
    return connected_components(g.tocsr(), directed=False)


def coherent_parts(
    labels: np.ndarray,
    graph: tuple[np.ndarray, np.ndarray],
    min_points: int,
    max_rounds: int = 50,
    islands_only: bool = False,
) -> tuple[np.ndarray, dict]:
    """Merge every connected piece of a label smaller than ``min_points`` into its largest neighbour.

    Pieces are the connected components of the graph restricted to edges whose two
    ends carry the same label.  In each round every small piece that has a neighbouring
    piece takes the label of its largest neighbour (ties: the neighbour with the lower
    component number) — only neighbours larger than itself, or of equal size and lower
    number, so that no two pieces swap labels; chains are followed to their end.  The
    pieces are recomputed and the rounds repeat until no small piece with a neighbour
    is left.  A piece with no neighbour at all (a separate part of the cloud) stays.

    Parameters
    ----------
    labels : (n,) int array
    graph : (rows, cols)
        Edges of a neighbourhood graph of the n points (e.g. :func:`knn_graph`).
    min_points : int
        Pieces with fewer points are merged.
    max_rounds : int
        At most this many rounds.
    islands_only : bool
        Merge only islands: the largest piece of every label (ties: the lowest component
        number) stays whatever its size, so a small region that is one coherent piece —
        a finger, a table leg — is kept, and only the stray pieces of a label go.

    Returns
    -------
    labels : (n,) int64
        The cleaned labels (values taken from the input's; none new).
    info : dict
        ``merged_pieces``, ``merged_points`` (points whose label changed),
        ``pieces`` (connected pieces left), ``rounds``, ``min_points``.
    """
    rows, cols = graph
    lab = np.asarray(labels, dtype=np.int64).copy()
    n = lab.size
    original = lab.copy()
    merged_pieces = 0
    rounds = 0
    count, comp = _pieces_of_labels(n, rows, cols, lab)
    while rounds < max_rounds:
        sizes = np.bincount(comp, minlength=count)
        small = sizes < min_points
        piece_label = np.empty(count, dtype=np.int64)
        piece_label[comp] = lab
        if islands_only:  # the largest piece of each label (ties: lowest number) is the region itself
            order = np.lexsort((np.arange(count), -sizes, piece_label))
            main = np.zeros(count, dtype=bool)
            first = np.ones(count, dtype=bool)
            first[1:] = piece_label[order][1:] != piece_label[order][:-1]
            main[order[first]] = True
            small &= ~main
        if not np.any(small):
            break
        a, b = comp[rows], comp[cols]
        cross = a != b
        a, b = np.concatenate([a[cross], b[cross]]), np.concatenate([b[cross], a[cross]])
        # only towards a larger piece (or equal size and lower number): no cycles
        up = small[a] & ((sizes[b] > sizes[a]) | ((sizes[b] == sizes[a]) & (b < a)))
        a, b = a[up], b[up]
        if a.size == 0:
            break
        order = np.lexsort((b, -sizes[b], a))
        a, b = a[order], b[order]
        first = np.ones(a.size, dtype=bool)
        first[1:] = a[1:] != a[:-1]
        target = np.arange(count)
        target[a[first]] = b[first]
        for _ in range(count):  # follow the chains (each step goes to a strictly larger key)
            nxt = target[target]
            if np.array_equal(nxt, target):
                break
            target = nxt
        merged_pieces += int(np.count_nonzero(target != np.arange(count)))
        lab = piece_label[target[comp]]
        count, comp = _pieces_of_labels(n, rows, cols, lab)
        rounds += 1
    info = {
        "merged_pieces": merged_pieces,
        "merged_points": int(np.count_nonzero(lab != original)),
        "pieces": int(count),
        "rounds": rounds,
        "min_points": int(min_points),
    }
    return lab, info


def _touching(labels: np.ndarray, graph: tuple[np.ndarray, np.ndarray], region: int, n_labels: int) -> np.ndarray:
    """Edges of ``graph`` from ``region`` to each other label (both directions counted)."""
    rows, cols = graph
    a, b = labels[rows], labels[cols]
    out = np.concatenate([b[(a == region) & (b != region)], a[(b == region) & (a != region)]])
    return np.bincount(out, minlength=n_labels)


def merge_small_regions(
    node_labels: np.ndarray,
    point_labels: np.ndarray,
    node_graph: tuple[np.ndarray, np.ndarray],
    point_graph: tuple[np.ndarray, np.ndarray],
    min_points: int,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Merge every region with fewer than ``min_points`` points into the region it touches most.

    The coherent-parts clean-up (:func:`coherent_parts`, scope ``islands``) keeps a whole
    small region on purpose — a finger, a table leg — and a region of grid nodes can be
    nearest to no point at all (a thin layer of Ω between the surface and a cut).  A region
    of a handful of points, or none, is no part anyone could see, yet it would be listed,
    numbered and coloured.  Smallest first (ties: fewer nodes, then the lower label), each
    such region takes the label of the region that shares the most edges of the points'
    graph with it (ties: the larger region); a region without points, the one sharing the
    most edges of Ω's grid graph.  Its nodes and its points move together, so the nodes and
    the points stay one partition.  A region touching no other (a separate part of the cloud
    that is a region by itself) stays.  The regions are then numbered again by decreasing
    node count (:func:`_renumber`).

    Parameters
    ----------
    node_labels : (n_nodes,) int array
        Region of every node of Ω, in the numbering of ``node_graph``.
    point_labels : (n_points,) int array
        Region of every (distinct) point, in the numbering of ``point_graph``.
    node_graph, point_graph : (rows, cols)
        Edges of Ω's grid graph (:func:`grid_graph`) and of the points' graph (:func:`knn_graph`).
    min_points : int
        Regions with fewer points are merged (0: none; 1: only those without points).

    Returns
    -------
    node_labels, point_labels : int64 arrays
        Labels 0..R'−1, numbered by decreasing node count.
    info : dict
        ``min_points``, ``merged`` (regions merged away), ``merged_points`` and
        ``merged_nodes`` (the points and nodes those regions held).
    """
    nodes = np.asarray(node_labels, dtype=np.int64).copy()
    points = np.asarray(point_labels, dtype=np.int64).copy()
    n_labels = int(max(nodes.max(initial=-1), points.max(initial=-1))) + 1
    original_nodes, original_points = nodes.copy(), points.copy()
    merged: list[int] = []  # the regions merged away (original labels)
    kept: set[int] = set()  # small regions that touch no other region
    while True:
        point_counts = np.bincount(points, minlength=n_labels)
        node_counts = np.bincount(nodes, minlength=n_labels)
        small = [r for r in np.flatnonzero((point_counts + node_counts > 0) & (point_counts < min_points))
                 if int(r) not in kept]
        if not small:
            break
        region = int(min(small, key=lambda r: (point_counts[r], node_counts[r], r)))
        weights = _touching(points, point_graph, region, n_labels) if point_counts[region] else None
        if weights is None or not weights.any():
            weights = _touching(nodes, node_graph, region, n_labels)
        if not weights.any():
            kept.add(region)
            continue
        # the most edges; ties: the region with more points, then more nodes, then the lower label
        touching = np.flatnonzero(weights)
        into = int(touching[np.lexsort((touching, -node_counts[touching], -point_counts[touching],
                                        -weights[touching]))[0]])
        merged.append(region)
        nodes[nodes == region] = into
        points[points == region] = into
    info = {
        "min_points": int(min_points),
        "merged": len(merged),
        "merged_points": int(np.isin(original_points, merged).sum()),
        "merged_nodes": int(np.isin(original_nodes, merged).sum()),
    }
    if merged:
        nodes, points = _renumber_with_points(nodes, points, n_labels)
    return nodes.astype(np.int64), points, info


def _renumber_with_points(nodes: np.ndarray, points: np.ndarray, n_labels: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_renumber` of the node labels, and the same new numbers for the points' labels (< ``n_labels``)."""
    nodes, order = _renumber(nodes)
    remap = np.full(n_labels, -1, dtype=np.int64)
    remap[order] = np.arange(order.size)
    return nodes, remap[points]


def _largest_piece(nodes: np.ndarray, graph: tuple[np.ndarray, np.ndarray], n: int) -> np.ndarray:
    """The largest connected piece of the node set ``nodes`` on ``graph`` (``n`` nodes in all); sorted."""
    inside = np.zeros(n, dtype=bool)
    inside[nodes] = True
    _, piece = _pieces_of_labels(n, graph[0], graph[1], inside)  # no edge joins the set to the rest
    return np.sort(nodes[piece[nodes] == np.argmax(np.bincount(piece[nodes]))])


def split_regions_to_k(
    node_labels: np.ndarray,
    point_labels: np.ndarray,
    point_nodes: np.ndarray,
    feats: np.ndarray,
    node_graph: tuple[np.ndarray, np.ndarray],
    k: int,
    min_points: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Split regions until there are ``k`` of at least ``min_points`` points each, where the points allow it.

    A given K can come out short after the stages that follow the splits: the clean-up
    (:func:`coherent_parts`) can scatter a small region's points into its neighbours, and
    :func:`merge_small_regions` then merges what is left of it; and regions of nodes that
    few points are nearest to (a layer of Ω beside the surface) are merged away the same
    way.  A user who asked for K regions gets them: while there are fewer, the region of
    the largest data term (Σ ‖F − mean‖² over its nodes, the term the splits lower) among
    those with at least ``2 × min_points`` points is cut by the best two-means cut along
    the principal axis of its features (:func:`_principal_split`, the splits' own start),
    and the largest connected piece of one side (on Ω's grid graph; the side of the larger
    projection is tried first) becomes a new region — if it and the rest of the region
    both keep at least ``min_points`` points.  A region that cannot be cut so is passed
    over for the next one; where none can, the same is tried with the cut at the median
    projection (two halves of the region's nodes: a region merged from small ones can hold
    a few outlying nodes that the two-means cut takes off alone), taken only where the rest
    of the region stays one connected piece; when that fails too, fewer than ``k`` regions
    are returned.  The points of the region go with their nearest node; points the clean-up
    gave to the region from elsewhere stay in it.

    Parameters
    ----------
    node_labels : (n,) int array
        Region of every node of Ω (0..R−1), in the numbering of ``node_graph``.
    point_labels : (p,) int array
        Region of every (distinct) point.
    point_nodes : (p,) int array
        The nearest node of Ω of every point, in the numbering of ``node_graph``.
    feats : (n, d) float array
        The features the regions were split by (eigenfunctions, and the thickness channel).
    node_graph : (rows, cols)
        :func:`grid_graph` of Ω.
    k : int
        The number of regions wanted.
    min_points : int
        The fewest points a region may keep (``min_region_points``; at least 1 is used).

    Returns
    -------
    node_labels, point_labels : int64 arrays
        Labels 0..R'−1 (R' ≤ k), numbered by decreasing node count as :func:`_renumber` does.
    added : int
        Regions added (R' − R).
    """
    nodes = np.asarray(node_labels, dtype=np.int64).copy()
    points = np.asarray(point_labels, dtype=np.int64).copy()
    point_nodes = np.asarray(point_nodes, dtype=np.int64)
    n = nodes.size
    least = max(int(min_points), 1)
    regions = int(max(nodes.max(initial=-1), points.max(initial=-1))) + 1
    added = 0

    def first_cut(at: str, order: list[int], point_counts: np.ndarray):
        """(nodes, points) of the first region in ``order`` that a cut ``at`` takes a piece from, or None."""
        for r in order:
            if point_counts[r] < 2 * least:
                continue
            members = np.flatnonzero(nodes == r)
            side = _principal_split(feats[members], at)
            for s in (0, 1):
                if not np.any(side == s) or np.all(side == s):
                    continue
                piece = _largest_piece(members[side == s], node_graph, n)
                moved = (points == r) & np.isin(point_nodes, piece)
                if not least <= np.count_nonzero(moved) <= point_counts[r] - least:
                    continue
                if at == "two-means":
                    return piece, moved
                # the median cut is blunt: it may cut a region across a thin part and leave a piece of
                # the rest cut off, so it is taken only where the rest stays one piece
                rest = np.setdiff1d(members, piece, assume_unique=True)
                if _largest_piece(rest, node_graph, n).size == rest.size:
                    return piece, moved
        return None

    while regions < k:
        point_counts = np.bincount(points, minlength=regions)
        data = [_sse(feats[nodes == r]) for r in range(regions)]
        order = sorted(range(regions), key=lambda r: (-data[r], r))
        # the two-means cut first, on every region; the median cut only where none has one: a region
        # merged from small ones can hold a few outlying nodes that the two-means cut takes alone
        new = first_cut("two-means", order, point_counts) or first_cut("median", order, point_counts)
        if new is None:
            break
        nodes[new[0]] = regions
        points[new[1]] = regions
        regions += 1
        added += 1
    if added:
        nodes, points = _renumber_with_points(nodes, points, regions)
    return nodes.astype(np.int64), points, added


# --------------------------------------------------------------------------- boundaries on creases


def grid_graph(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges ``(rows, cols)`` between 6-neighbouring nodes of ``mask``, nodes numbered in C order."""
    index = np.full(mask.shape, -1, dtype=np.int64)
    index[mask] = np.arange(int(np.count_nonzero(mask)))
    rows, cols = [], []
    for a in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[a], hi[a] = slice(0, -1), slice(1, None)
        i, j = index[tuple(lo)].ravel(), index[tuple(hi)].ravel()
        both = (i >= 0) & (j >= 0)
        rows.append(i[both])
        cols.append(j[both])
    return np.concatenate(rows), np.concatenate(cols)


def _min_cut_side(
    weights: sp.csr_matrix, band: np.ndarray, source: np.ndarray, sink: np.ndarray
) -> np.ndarray:
    """Source side of the minimum cut of ``weights`` (symmetric) between the source and sink nodes.

    Only edges with an end in ``band`` are cut candidates; the terminals hang on a super
    source and sink by edges no cut can afford.  Returns the band nodes' side (True =
    source), read from the residual graph of ``scipy.sparse.csgraph.maximum_flow``.
    """
    from scipy.sparse.csgraph import breadth_first_order, maximum_flow

    nodes = np.flatnonzero(band | source | sink)
    local = weights[nodes][:, nodes].tocoo()
    inner = band[nodes[local.row]] | band[nodes[local.col]]
    w = local.data[inner]
    scale = min(1000.0, 2.0**29 / max(float(w.sum()), 1e-12))  # integer capacities, no int32 overflow
    cap = np.maximum(np.rint(w * scale), 1).astype(np.int64)
    s, t = nodes.size, nodes.size + 1
    pos = np.full(band.size, -1, dtype=np.int64)
    pos[nodes] = np.arange(nodes.size)
    src, snk = pos[np.flatnonzero(source)], pos[np.flatnonzero(sink)]
    big = int(min(cap.sum() + 1, 2**31 - 1))
    graph = sp.csr_matrix(
        (
            np.concatenate([cap, np.full(src.size, big), np.full(snk.size, big)]).astype(np.int32),
            (np.concatenate([local.row[inner], np.full(src.size, s), snk]),
             np.concatenate([local.col[inner], src, np.full(snk.size, t)])),
        ),
        shape=(nodes.size + 2, nodes.size + 2),
    )
    flow = maximum_flow(graph, s, t).flow
    residual = (graph - flow).tocsr()
    residual.data[residual.data < 0] = 0
    residual.eliminate_zeros()
    reached = np.zeros(nodes.size + 2, dtype=bool)
    reached[breadth_first_order(residual, s, directed=True, return_predecessors=False)] = True
    return reached[pos[np.flatnonzero(band)]]


def refine_boundaries(
    labels: np.ndarray, graph: tuple[np.ndarray, np.ndarray], capacities: np.ndarray, hops: int = 6
) -> tuple[np.ndarray, dict]:
    """Move every boundary between two labels to the cheapest cut near it (boundaries on creases).

    For each pair (a, b) of adjacent labels, in increasing order: the *band* is the nodes
    of a and b within ``hops`` graph edges of a node whose neighbour carries the other
    label; the nodes of a (b) just outside the band are tied to the source (sink), and
    the band is relabelled by the minimum s–t cut with ``capacities`` as edge costs
    (``scipy.sparse.csgraph.maximum_flow``).  With :func:`crease_capacities` the cut runs
    along concave creases where the band holds one, otherwise along the shortest loop.
    A boundary moves by at most ``hops`` edges; no label is created or removed unless a
    region lies wholly inside a band (it may then shrink away).

    Parameters
    ----------
    labels : (n,) int array
    graph : (rows, cols)
        Edges of a graph on the n nodes (:func:`grid_graph` of Ω, or :func:`knn_graph` of
        points); used undirected.
    capacities : (len(rows),) float
        Positive cost of cutting each edge.
    hops : int
        Band half-width in edges.

    Returns
    -------
    labels : (n,) int64
    info : dict
        ``pairs`` (boundaries refined), ``moved`` (graph nodes whose label changed).
    """
    rows, cols = graph
    lab = np.asarray(labels, dtype=np.int64).copy()
    original = lab.copy()
    n = lab.size
    w = sp.coo_matrix((np.asarray(capacities, dtype=np.float64), (rows, cols)), shape=(n, n)).tocsr()
    w = (w + w.T).tocsr()  # a knn graph is not symmetric; an edge found from both ends counts twice
    a, b = lab[rows], lab[cols]
    cut = a != b
    pairs = sorted(set(zip(np.minimum(a[cut], b[cut]).tolist(), np.maximum(a[cut], b[cut]).tolist())))
    done = 0
    for x, y in pairs:
        pair = np.flatnonzero((lab == x) | (lab == y))
        weights = w[pair][:, pair].tocsr()
        sub = (weights > 0).astype(np.int32)
        side = lab[pair]
        e = sub.tocoo()
        band = np.zeros(pair.size, dtype=bool)
        band[e.row[side[e.row] != side[e.col]]] = True
        if np.count_nonzero(band) < 4:  # the labels only touch
            continue
        for _ in range(int(hops)):
            band |= (sub @ band.astype(np.int32)) > 0
        ring = ((sub @ band.astype(np.int32)) > 0) & ~band
        source, sink = ring & (side == x), ring & (side == y)
        if not source.any() or not sink.any():  # one label lies wholly in the band: leave it
            continue
        on_source = _min_cut_side(weights, band, source, sink)
        lab[pair[np.flatnonzero(band)]] = np.where(on_source, x, y)
        done += 1
    return lab, {"pairs": done, "moved": int(np.count_nonzero(lab != original))}


def shell_thickness(mask: np.ndarray) -> float:
    """Mean thickness of Ω in grid spacings, ``2 |Ω| / |∂Ω|`` (nodes over boundary faces).

    Exact for a flat band of Ω (both sides counted), which Ω around a sampled surface
    is: a region's node count divided by it is its surface area, a boundary's cut faces
    divided by it the boundary's length, both in grid units.
    """
    mask = np.asarray(mask, dtype=bool)
    faces = _cut_faces(np.pad(mask, 1).astype(np.int64))  # faces between Ω (1) and the rest (0)
    return 2.0 * float(np.count_nonzero(mask)) / max(faces, 1)


def merge_non_part_boundaries(
    labels: np.ndarray,
    graph: tuple[np.ndarray, np.ndarray],
    capacities: np.ndarray,
    thickness: np.ndarray,
    shell: float,
    min_capacity: float = 0.6,
    max_thickness_ratio: float = 1.5,
    min_width: float = 0.5,
) -> tuple[np.ndarray, dict]:
    """Merge pairs of adjacent regions whose boundary is no part boundary (one pass).

    People cut shapes into parts along concave creases and where the thickness changes
    (the minima rule of Hoffman and Richards, and necks); the splits of the eigenfunctions
    also cut large bodies that have neither, because the eigenfunctions vary along them.
    A boundary between regions a and b is taken for such a cut when all three hold:

    * it lies on no concave crease: the mean of ``capacities`` over the edges it cuts is
      above ``min_capacity`` (:func:`~volseg.creases.crease_capacities` is 1 on a plane and
      about 0.2 across a concave right angle);
    * a and b are alike in thickness: the ratio of the larger to the smaller median of
      ``thickness`` over their nodes is below ``max_thickness_ratio``;
    * it is wide, a cut across a body rather than a neck: its length is at least
      ``min_width`` × the square root of the area of the larger region, both measured on
      Ω as a band of mean thickness ``shell`` (length = cut edges / shell, area = nodes /
      shell; the ratio is scale-free — about 2.5 for a sphere cut in half).

    The qualifying pairs are merged in decreasing order of their mean capacity, each
    region at most once: a region's figures describe it as the splits made it, and
    merging a merged region again by figures it never had joined whole shapes into one
    (docs/method.md §7, "Parts merged across plain boundaries").

    Parameters
    ----------
    labels : (n,) int array
        Region of each node of Ω (C order).
    graph : (rows, cols)
        :func:`grid_graph` of Ω.
    capacities : (len(rows),) float
        Crease capacity of each edge (:func:`~volseg.creases.crease_capacities`).
    thickness : (n,) float
        Local thickness at the nodes (:func:`~volseg.thickness.thickness_channel`'s diameter).
    shell : float
        :func:`shell_thickness` of Ω.
    min_capacity, max_thickness_ratio, min_width : float
        The three thresholds above.

    Returns
    -------
    labels : (n,) int32
        Renumbered as :func:`_renumber` does (largest region first).
    info : dict
        ``merged`` (pairs merged) and ``pairs``: for each merged pair its ``capacity``,
        ``thickness_ratio`` and ``width``.
    """
    lab = np.asarray(labels, dtype=np.int64)
    k = int(lab.max(initial=0)) + 1
    edges = _face_adjacency(graph, lab, k)
    capacity = _face_adjacency(graph, lab, k, capacities)
    nodes = np.bincount(lab, minlength=k).astype(np.float64)
    median = np.array([float(np.median(thickness[lab == r])) if nodes[r] else 0.0 for r in range(k)])
    candidates = []
    for a, b in zip(*np.nonzero(np.triu(edges, 1))):
        mean_capacity = capacity[a, b] / edges[a, b]
        ratio = max(median[a], median[b]) / max(min(median[a], median[b]), 1e-12)
        width = edges[a, b] / np.sqrt(max(nodes[a], nodes[b]) * max(shell, 1e-12))
        if mean_capacity > min_capacity and ratio < max_thickness_ratio and width >= min_width:
            candidates.append((float(mean_capacity), int(a), int(b), float(ratio), float(width)))
    merged, used, out = [], set(), lab.copy()
    for mean_capacity, a, b, ratio, width in sorted(candidates, key=lambda c: (-c[0], c[1], c[2])):
        if a in used or b in used:
            continue
        used.update((a, b))
        out[lab == b] = a
        merged.append({"capacity": mean_capacity, "thickness_ratio": ratio, "width": width})
    renumbered, _ = _renumber(out)
    return renumbered, {"merged": len(merged), "pairs": merged}


def _deeper_regions_inside(lab: np.ndarray, deep: np.ndarray, graph: tuple[np.ndarray, np.ndarray],
                           regions: Sequence[int] | None = None):
    """Each region of ``deep`` but the largest inside the region of ``lab`` that holds most of it.

    Yields ``(region, d, part, cut)``: the region of ``lab``, the deeper region's id, its nodes
    inside that region (bool over the nodes) and the edges of ``graph`` between them and the
    rest of the region (bool over the edges), in increasing region and deeper id; deeper regions
    that touch nothing else of their region are left out.  ``regions`` limits it to those regions
    of ``lab`` (default all).  :func:`add_salient_parts` and :func:`add_regions_to_k` choose
    among these.
    """
    rows, cols = graph
    k, k_deep = int(lab.max(initial=0)) + 1, int(deep.max(initial=0)) + 1
    overlap = np.zeros((k_deep, k), dtype=np.int64)
    np.add.at(overlap, (deep, lab), 1)
    owner = overlap.argmax(axis=1)
    deep_size = overlap.sum(axis=1)
    for region in (range(k) if regions is None else sorted(regions)):
        inside = np.flatnonzero((owner == region) & (deep_size > 0))
        if inside.size < 2:
            continue
        largest = inside[np.argmax(deep_size[inside])]
        in_region = lab == region
        for d in inside:
            if d == largest:
                continue
            part = in_region & (deep == d)
            rest = in_region & ~part
            cut = (part[rows] & rest[cols]) | (rest[rows] & part[cols])
            if np.any(cut):  # touches nothing else of its region (no rest, or apart from it)
                yield region, int(d), part, cut


def add_salient_parts(
    labels: np.ndarray,
    deep_labels: np.ndarray,
    graph: tuple[np.ndarray, np.ndarray],
    capacities: np.ndarray,
    shell: float,
    max_capacity: float = 0.3,
    max_width: float = 2.0,
) -> tuple[np.ndarray, dict]:
    """Split off the parts a deeper partition finds inside a region where a concave crease bounds them.

    The automatic K stops the hierarchy when a split no longer lowers the energy by much,
    and small parts that people draw — a table's legs, an octopus' arms, a head on its
    neck — often come later in it.  People see a part where a concave crease bounds it
    and it stands out from the rest (the minima rule and part salience: Hoffman, D. D.
    and Singh, M. (1997) Salience of visual parts.  Cognition 63(1), 29–78).
    ``deep_labels`` is a deeper partition of the same hierarchy; every region of it is
    taken to lie in the region of ``labels`` that holds most of its nodes.  Within each
    region of ``labels``, each deep region but the largest becomes a region of its own
    (its nodes inside that region) when both hold:

    * a concave crease bounds it: the mean of ``capacities`` over the edges between it and
      the rest of the region is below ``max_capacity`` (1 on a plane, about 0.2 across a
      concave right angle, :func:`~volseg.creases.crease_capacities`);
    * it stands out: the boundary is shorter than ``max_width`` × the square root of its
      own area, both measured on Ω as a band of mean thickness ``shell`` (length = cut
      edges / shell, area = nodes / shell, as in :func:`merge_non_part_boundaries`) — a
      patch bounded all round by a long crease, a shallow dent, is not a part.

    Parameters
    ----------
    labels : (n,) int array
        Region of each node of Ω (C order), after the refinement and the part merge.
    deep_labels : (n,) int array
        A deeper partition of Ω (the hierarchy split further, refined), C order.
    graph : (rows, cols)
        :func:`grid_graph` of Ω.
    capacities : (len(rows),) float
        Crease capacity of each edge (:func:`~volseg.creases.crease_capacities`).
    shell : float
        :func:`shell_thickness` of Ω.
    max_capacity, max_width : float
        The two thresholds above.

    Returns
    -------
    labels : (n,) int32
        Renumbered as :func:`_renumber` does (largest region first).
    info : dict
        ``added`` (parts split off) and ``parts``: for each its ``capacity``, ``width``
        and ``nodes``.
    """
    lab = np.asarray(labels, dtype=np.int64)
    deep = np.asarray(deep_labels, dtype=np.int64)
    caps = np.asarray(capacities, dtype=np.float64)
    out, next_label, added = lab.copy(), int(lab.max(initial=0)) + 1, []
    for _, _, part, cut in _deeper_regions_inside(lab, deep, graph):
        capacity = float(caps[cut].mean())
        width = np.count_nonzero(cut) / np.sqrt(np.count_nonzero(part) * max(shell, 1e-12))
        if capacity < max_capacity and width < max_width:
            out[part] = next_label
            next_label += 1
            added.append({"capacity": capacity, "width": float(width), "nodes": int(np.count_nonzero(part))})
    renumbered, _ = _renumber(out)
    return renumbered, {"added": len(added), "parts": added}


def add_regions_to_k(
    labels: np.ndarray,
    deep_labels: np.ndarray,
    graph: tuple[np.ndarray, np.ndarray],
    capacities: np.ndarray,
    k: int,
    node_points: np.ndarray | None = None,
    min_points: int = 0,
) -> tuple[np.ndarray, dict]:
    """Refine a partition towards ``k`` regions with the regions of a deeper one, most concave boundary first.

    The counterpart of :func:`add_salient_parts` for a given K: every region of
    ``deep_labels`` is taken to lie in the region of ``labels`` that holds most of its
    nodes, and within each region every deeper region but the largest is a candidate (its
    nodes inside that region), ranked by the mean of ``capacities`` over the edges between
    it and the rest of the region — the most concave boundary first, as people cut along
    concave creases (the minima rule), ties by region and deeper region id.  The first
    candidate becomes a region of its own, the candidates left in the region it came from are
    measured again (their boundary with the rest of it has lost the edges to the new region),
    and so on until ``k`` regions are there (or none is left).  Every result is a refinement
    of ``labels``.  With ``node_points``, a candidate that would leave it or the rest of its
    region with fewer than ``min_points`` points is none (:func:`merge_small_regions` would
    merge it away again, and K would not be reached).

    Parameters
    ----------
    labels : (n,) int array
        Region of each node of Ω (C order): the partition to refine.
    deep_labels : (n,) int array
        A deeper partition of Ω (the hierarchy split further, refined), C order.
    graph : (rows, cols)
        :func:`grid_graph` of Ω.
    capacities : (len(rows),) float
        Crease capacity of each edge (:func:`~volseg.creases.crease_capacities`).
    k : int
        Regions wanted.
    node_points : (n,) int array, optional
        Points whose nearest node each node is (C order).
    min_points : int
        The fewest points a new region and the rest of its region keep (with ``node_points``).

    Returns
    -------
    labels : (n,) int32
        Renumbered as :func:`_renumber` does (largest region first); fewer than ``k``
        regions when the candidates ran out.
    info : dict
        ``added`` (regions made) and ``candidates`` (how many there were).
    """
    lab = np.asarray(labels, dtype=np.int64)
    deep = np.asarray(deep_labels, dtype=np.int64)
    caps = np.asarray(capacities, dtype=np.float64)

    def enough(out: np.ndarray, region: int, part: np.ndarray) -> bool:
        if node_points is None:
            return True
        inside = int(node_points[part].sum())
        return inside >= min_points and int(node_points[out == region].sum()) - inside >= min_points

    def measured(out: np.ndarray, regions=None) -> dict[tuple[int, int], float]:
        return {(region, d): float(caps[cut].mean())
                for region, d, part, cut in _deeper_regions_inside(out, deep, graph, regions)
                if enough(out, region, part)}

    out = lab.copy()
    candidates = measured(out)  # (region, deeper id) → mean capacity of its boundary in the region
    n_candidates, start, added = len(candidates), int(np.unique(lab).size), 0
    while start + added < k and candidates:
        region, d = min(candidates, key=lambda key: (candidates[key], *key))
        out[(out == region) & (deep == d)] = int(out.max()) + 1
        added += 1
        # the new region holds only d, so it has no candidates; those left in `region` have a new
        # boundary with its rest, the others are as they were
        candidates = {key: c for key, c in candidates.items() if key[0] != region}
        candidates.update(measured(out, [region]))
    renumbered, _ = _renumber(out)
    return renumbered, {"added": added, "candidates": n_candidates}


# --------------------------------------------------------------------------- pipeline stage


def _renumber(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Labels 0..R−1 by decreasing node count (ties: lower old code first); empty regions dropped."""
    counts = np.bincount(labels)
    present = np.flatnonzero(counts)
    order = present[np.lexsort((present, -counts[present]))]
    remap = np.full(counts.size, -1, dtype=np.int64)
    remap[order] = np.arange(order.size)
    return remap[labels].astype(np.int32), order


def auto_modes(regions: int | str, k: int, params: SegmentationParams) -> list[int]:
    """The modes ``modes='auto'`` picks (1-based over the non-constant eigenfunctions).

    Rule: Algorithm 1 (2 regions) uses mode 1 and Algorithm 2 (4 regions) modes 1 and
    2, as in the paper; recursive splits with ``regions='auto'`` use the first
    ``max_regions − 1`` modes, at most the ``k − 1`` the eigen stage computed, and so does
    every given K with ``fixed_k='from-auto'`` (the default: K comes from the automatic
    partition); with ``fixed_k='hierarchy'`` a given K uses the first ``max(K − 1, 2)``
    (K − 1 eigenvectors separate K clusters in spectral clustering).
    """
    if params.algorithm == "paper" and regions in (2, 4):
        return [1] if regions == 2 else [1, 2]
    if params.fixed_k == "from-auto":  # a given K comes from the automatic partition: its modes
        regions = "auto"
    want = params.max_regions - 1 if regions == "auto" else max(int(regions) - 1, 2)
    return list(range(1, max(min(want, k - 1), 1) + 1))


def _mode_weights(eigenvalues: np.ndarray, modes: Sequence[int], weighting: str) -> np.ndarray:
    """√(λ_first/λ_j) per mode ('eigenvalue') or ones ('none'); λ_first the smallest positive one used."""
    if weighting == "none":
        return np.ones(len(modes))
    lam = np.asarray(eigenvalues, dtype=np.float64)[list(modes)]
    positive = lam[lam > 0]
    if positive.size == 0:
        return np.ones(len(modes))
    ref = positive.min()
    return np.sqrt(ref / np.maximum(lam, ref))


class _StageContext:
    """What every segmentation of one (density, eigen) pair shares: Ω, the node order, the point map."""

    def __init__(self, dens, eig):
        from scipy.spatial import cKDTree

        self.dens, self.eig = dens, eig
        grid = eig.grid
        self.omega_index = np.asarray(eig.omega_index, dtype=np.int64)
        if self.omega_index.size == 0:
            raise NumericalError("Ω has no grid nodes: nothing to segment")
        mask = np.zeros(grid.n_nodes, dtype=bool)
        mask[self.omega_index] = True
        self.mask = mask.reshape(grid.shape)
        self.order = np.argsort(self.omega_index, kind="stable")  # eig order -> C order
        coords = grid.node_coordinates(self.omega_index)
        self.points = np.asarray(dens.points, dtype=np.float64)
        _, self.nearest = cKDTree(coords).query(self.points, k=1)
        self.inverse = np.asarray(dens.inverse)
        self.k = int(eig.node_values.shape[1])
        self._graphs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._capacities: dict[float, np.ndarray | None] = {}
        self._thickness: dict[tuple[int, str, str], tuple[np.ndarray, np.ndarray] | None] = {}
        self._omega_pieces: dict[int, dict] = {}

    def features(self, modes: Sequence[int], weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        raw = np.asarray(self.eig.node_values, dtype=np.float64)[:, list(modes)][self.order]
        feats, rms = _normalise(raw)
        if weights is not None:
            feats = feats * weights
        return feats, rms

    def graph(self, knn: int) -> tuple[np.ndarray, np.ndarray]:
        if knn not in self._graphs:
            self._graphs[knn] = knn_graph(self.points, knn)
        return self._graphs[knn]

    @cached_property
    def node_points(self) -> np.ndarray:
        """How many (distinct) points each node of Ω (C order) is the nearest node of."""
        return np.bincount(self.nearest, minlength=self.omega_index.size)[self.order]

    @cached_property
    def point_nodes(self) -> np.ndarray:
        """The nearest node of Ω of every (distinct) point, as a position in C order."""
        # the label a point takes from the C-order labelling that numbers every node by its position
        return _point_labels(self, np.arange(self.order.size))

    @cached_property
    def node_graph(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`grid_graph` of Ω (C order of the nodes)."""
        return grid_graph(self.mask)

    @cached_property
    def shell(self) -> float:
        """:func:`shell_thickness` of Ω (the part merge and the sub-parts read lengths and areas off it)."""
        return shell_thickness(self.mask)

    @cached_property
    def pieces(self) -> tuple[np.ndarray, int]:
        """:func:`_pieces_of_mask` of Ω: the recursive splits start from these pieces, and every result
        reports them (:func:`_omega_pieces`)."""
        return _pieces_of_mask(self.mask)

    def omega_pieces(self, params: SegmentationParams) -> dict:
        """:func:`_omega_pieces` for ``params``' ``min_region_fraction``, computed (and warned of) once."""
        min_nodes = _min_region_nodes(params, self.omega_index.size)
        if min_nodes not in self._omega_pieces:
            self._omega_pieces[min_nodes] = _omega_pieces(self.pieces, self.omega_index.size, min_nodes)
        return dict(self._omega_pieces[min_nodes])

    @cached_property
    def solid(self) -> np.ndarray | None:
        """:func:`solid_of_shell` of Ω; None when Ω encloses nothing."""
        return solid_of_shell(self.mask)

    @cached_property
    def normals(self) -> np.ndarray | None:
        """:func:`solid_normals` of the solid at the nodes of Ω (C order), for the shape diameter's rays; None
        when Ω encloses no solid."""
        return None if self.solid is None else solid_normals(self.solid, self.mask)

    @cached_property
    def crease_normals(self) -> np.ndarray:
        """:func:`solid_normals` of the filled shape (Ω ∪ solid; Ω alone when it encloses nothing) at the
        nodes of Ω (C order).

        Not the solid's own: where the shell fills a thin part (a leg, a finger) the solid stops
        short of it, its normals there point back at the body along the part's axis and the
        concave crease where the part joins the body is lost; the filled shape's surface is the
        shape's, thin parts included (docs/method.md §7).
        """
        return solid_normals(filled_shape(self.mask, self.solid), self.mask)

    def thickness(self, smoothing: int, measure: str = "local",
                  open_shell: str = "skip") -> tuple[np.ndarray, np.ndarray] | None:
        """:func:`thickness_channel` of Ω (C order) and the thickness; None when there is nothing to measure.

        When Ω encloses no solid the local thickness is Ω's own with ``open_shell="as-filled"``
        (thin walls the noisy shell fills are then measured as the filled parts they are; on an
        open scan it is the shell's), and None with ``"skip"``; the shape diameter needs the
        enclosed solid for its rays and is None either way.
        """
        # where Ω encloses a solid, open_shell changes nothing: one entry serves both values
        key = (int(smoothing), measure, open_shell if self.solid is None else "enclosed")
        if key not in self._thickness:
            if self.solid is None and (measure == "shape-diameter" or open_shell == "skip"):
                self._thickness[key] = None
            else:
                normals = self.normals if measure == "shape-diameter" else None
                self._thickness[key] = thickness_channel(self.solid, self.mask, normals, self.node_graph,
                                                         int(smoothing), measure)
        return self._thickness[key]

    @cached_property
    def scatter(self) -> float:
        """:func:`~volseg.radii.surface_scatter` of the points (``open_shell='auto'`` reads it)."""
        return surface_scatter(self.points)

    def open_shell(self, params: SegmentationParams) -> str:
        """``params.open_shell`` with ``'auto'`` decided: where Ω encloses nothing, ``'as-filled'`` when
        the points scatter off their surface by more than ``open_shell_scatter`` — noise across the
        surface fills thin walls, so the shell is the filled shape — and ``'skip'`` for points on a
        surface, an open scan (docs/method.md §6).  Where Ω encloses a solid the value changes nothing."""
        if params.open_shell != "auto":
            return params.open_shell
        if self.solid is not None:
            return "skip"
        return "as-filled" if self.scatter > params.open_shell_scatter else "skip"

    def nothing_enclosed(self, params: SegmentationParams) -> str:
        """Why the thickness channel, the refinement, the part merge and the sub-parts are left out."""
        if params.open_shell == "auto":
            return (f"the shell encloses nothing and the points lie on a surface (open_shell = 'auto': "
                    f"scatter {self.scatter:.2f} <= {params.open_shell_scatter:g})")
        return "the shell encloses nothing (open_shell = 'skip')"

    def open_shell_stats(self, params: SegmentationParams) -> dict:
        """``enclosed``, and where Ω encloses nothing the ``open_shell`` value used (and with ``'auto'``
        the ``scatter`` it was decided by), for the stats entries."""
        if self.solid is not None:
            return {"enclosed": True}
        info = {"enclosed": False, "open_shell_used": self.open_shell(params)}
        if params.open_shell == "auto":
            info["scatter"] = self.scatter
        return info

    def crease_capacities(self, convex_weight: float, open_shell: str = "skip") -> np.ndarray | None:
        """:func:`crease_capacities` of the node graph with :attr:`crease_normals`; None when Ω encloses no
        solid and ``open_shell`` is ``"skip"``."""
        if self.solid is None and open_shell == "skip":
            return None
        key = float(convex_weight)
        if key not in self._capacities:
            coords = self.eig.grid.node_coordinates(np.flatnonzero(self.mask.ravel()))
            self._capacities[key] = crease_capacities(coords, self.crease_normals, self.node_graph, convex_weight)
        return self._capacities[key]


def _thickness_stats(params: SegmentationParams, reason: str | None = None) -> dict:
    """The ``stats.thickness`` entry before anything was applied (with ``reason``: why it was not)."""
    info = {"enabled": params.thickness_weight > 0, "applied": False, "weight": float(params.thickness_weight),
            "smoothing": int(params.thickness_smoothing), "measure": params.thickness_measure,
            "open_shell": params.open_shell}
    if reason is not None:
        info["reason"] = reason
    return info


def _with_thickness(ctx: _StageContext, params: SegmentationParams, feats: np.ndarray) -> tuple[np.ndarray, dict]:
    """F with the thickness channel appended (weight ``thickness_weight``), and the stats entry."""
    info = _thickness_stats(params)
    if not info["enabled"]:
        return feats, info
    t0 = time.perf_counter()
    found = ctx.thickness(params.thickness_smoothing, params.thickness_measure, ctx.open_shell(params))
    info.update(ctx.open_shell_stats(params))
    if found is None:
        info["reason"] = ("the shell encloses nothing (no solid for the shape diameter's rays)"
                          if params.thickness_measure == "shape-diameter" else
                          ctx.nothing_enclosed(params))
        return feats, info
    channel, diameter = found
    spacing = float(ctx.eig.grid.spacing)
    info.update(applied=True, median_diameter=float(np.median(diameter)) * spacing,
                seconds=time.perf_counter() - t0)
    return np.concatenate([feats, params.thickness_weight * channel[:, None]], axis=1), info


def _check_modes(modes: Sequence[int], k: int) -> None:
    bad = [m for m in modes if m < 1 or m >= k]
    if bad:
        raise InputError(
            f"modes {bad} not available: the eigen stage computed modes 1..{k - 1}",
            code="invalid_parameters",
            where="segmentation.modes",
        )


def _refine(ctx: "_StageContext", params: SegmentationParams, labels: np.ndarray):
    """Boundaries on creases (:func:`refine_boundaries`) on Ω's grid graph; renumbered labels, stats entry."""
    t0 = time.perf_counter()
    info = {"enabled": bool(params.refine), "applied": False, "pairs": 0, "moved_nodes": 0,
            "hops": int(params.refine_hops)}
    if not params.refine or labels.max(initial=0) < 1:
        return labels, info
    info.update(ctx.open_shell_stats(params))
    capacities = ctx.crease_capacities(params.refine_convex_weight, ctx.open_shell(params))
    if capacities is None:
        info["reason"] = ctx.nothing_enclosed(params)
        return labels, info
    refined, moved = refine_boundaries(labels, ctx.node_graph, capacities, params.refine_hops)
    refined, _ = _renumber(refined)
    info.update(applied=True, pairs=moved["pairs"], moved_nodes=moved["moved"], seconds=time.perf_counter() - t0)
    return refined, info


def _merge_parts(ctx: "_StageContext", params: SegmentationParams, labels: np.ndarray):
    """:func:`merge_non_part_boundaries` for ``regions='auto'`` (after the refinement); labels, stats entry."""
    info = {"enabled": bool(params.part_merge) and params.regions == "auto", "applied": False, "merged": 0}
    if not info["enabled"] or labels.max(initial=0) < 1:
        return labels, info
    t0 = time.perf_counter()
    capacities = ctx.crease_capacities(params.refine_convex_weight, ctx.open_shell(params))
    found = ctx.thickness(params.thickness_smoothing, "local", ctx.open_shell(params))
    if capacities is None or found is None:
        info["reason"] = ctx.nothing_enclosed(params)
        return labels, info
    merged, stats = merge_non_part_boundaries(
        labels, ctx.node_graph, capacities, found[1], ctx.shell,
        params.part_merge_crease, params.part_merge_thickness_ratio, params.part_merge_width)
    info.update(applied=True, merged=stats["merged"], pairs=stats["pairs"], seconds=time.perf_counter() - t0)
    return merged, info


def _add_sub_parts(ctx: "_StageContext", params: SegmentationParams, labels: np.ndarray,
                   deep: np.ndarray | None):
    """:func:`add_salient_parts` for ``regions='auto'`` (after the part merge); labels, stats entry.

    ``deep`` is the hierarchy's partition at ``sub_part_split_threshold`` /
    ``sub_part_max_regions``, refined onto the creases like the automatic partition
    (:func:`_refined`; None: not computed, nothing to add).
    """
    info = {"enabled": bool(params.sub_parts) and params.regions == "auto", "applied": False, "added": 0}
    if not info["enabled"]:
        return labels, info
    t0 = time.perf_counter()
    capacities = ctx.crease_capacities(params.refine_convex_weight, ctx.open_shell(params))
    if capacities is None:
        info["reason"] = ctx.nothing_enclosed(params)
        return labels, info
    if deep is None:  # the caller split no further (it does whenever there are capacities)
        return labels, info
    info["deep_regions"] = int(deep.max()) + 1
    added, stats = add_salient_parts(labels, deep, ctx.node_graph, capacities, ctx.shell,
                                     params.sub_part_crease, params.sub_part_width)
    info.update(applied=True, added=stats["added"], parts=stats["parts"], seconds=time.perf_counter() - t0)
    return added, info


def _omega_pieces(pieces: tuple[np.ndarray, int], n: int, min_nodes: int) -> dict:
    """How many pieces Ω falls into, and how many are large enough to be regions of their own.

    Recursive splits start from the pieces of at least ``min_region_fraction`` of Ω's nodes
    (smaller ones go with the largest), so no region spans two of them; with Algorithms 1/2
    the level sets see them only through the eigenfunctions (a constant on each piece).  Where
    the cloud is one object, pieces mean gaps in its sampling wider than the points'
    Gaussians reach (PSB Bearing 353: vertices on the rims of cylinders only, 14 pieces), so
    a job says so instead of returning regions that follow the gaps without a word.

    ``pieces`` is :func:`_pieces_of_mask` of Ω, ``n`` its number of nodes, ``min_nodes``
    :func:`_min_region_nodes` of the parameters.
    """
    comp, count = pieces
    sizes = np.bincount(comp, minlength=count)
    info = {
        "pieces": int(count),
        "pieces_as_regions": int(max(np.count_nonzero(sizes >= min_nodes), 1)),
        "largest_fraction": float(sizes.max() / n) if count else 0.0,
    }
    if info["pieces_as_regions"] > 1:
        log.warning(
            "Ω falls into %d pieces (%d of at least %d nodes, the largest %.0f %% of Ω); on a single object "
            "this means gaps in the sampling wider than the points' Gaussians reach",
            info["pieces"], info["pieces_as_regions"], min_nodes, 100 * info["largest_fraction"])
    return info


def _refined(ctx: _StageContext, params: SegmentationParams, codes: np.ndarray) -> np.ndarray:
    """Node codes (C order) renumbered and refined onto the creases (:func:`_refine`), without its stats."""
    return _refine(ctx, params, _renumber(codes)[0])[0]


def _in_eigen_order(ctx: _StageContext, sorted_labels: np.ndarray) -> np.ndarray:
    """Node labels (C order) → the same labels in the order of ``eig.omega_index``."""
    node_labels = np.empty_like(sorted_labels)
    node_labels[ctx.order] = sorted_labels
    return node_labels


def _point_labels(ctx: _StageContext, sorted_labels: np.ndarray) -> np.ndarray:
    """Node labels (C order) → the label of every distinct point (that of its nearest node of Ω)."""
    return _in_eigen_order(ctx, sorted_labels)[ctx.nearest].astype(np.int64)


def _merge_small(ctx: _StageContext, params: SegmentationParams, sorted_labels: np.ndarray,
                 point_labels: np.ndarray | None = None):
    """:func:`merge_small_regions` with the parameters' ``min_region_points`` on Ω's and the clean-up's
    graphs; the points' labels are those of their nearest nodes unless given."""
    if point_labels is None:
        point_labels = _point_labels(ctx, sorted_labels)
    return merge_small_regions(sorted_labels, point_labels, ctx.node_graph, ctx.graph(params.cleanup_knn),
                               params.min_region_points)


def _revise(ctx: _StageContext, params: SegmentationParams, codes: np.ndarray, deep: np.ndarray | None = None):
    """Node codes (C order) → the labels that go to the points: renumbered, refined onto the creases,
    with ``regions='auto'`` part-merged and with the sub-parts added (from ``deep``, the refined deeper
    partition), and without regions of fewer than ``min_region_points`` points (so that the automatic
    count, from which a given K starts, counts no such region); the four stats entries."""
    sorted_labels, _ = _renumber(codes)
    sorted_labels, refine = _refine(ctx, params, sorted_labels)
    sorted_labels, part_merge = _merge_parts(ctx, params, sorted_labels)
    sorted_labels, sub_parts = _add_sub_parts(ctx, params, sorted_labels, deep)
    sorted_labels, _, small = _merge_small(ctx, params, sorted_labels)
    return sorted_labels, refine, part_merge, sub_parts, small


def _regions_short(params: SegmentationParams, n_regions: int, phases: int | None) -> dict | None:
    """Why a given K came out with fewer regions (``stats.regions_short``); None when it did not.

    ``phases`` is the number of phases Algorithm 1 or 2 left non-empty (None for recursive
    splits, which split back to K where the clean-up took regions, see :func:`split_regions_to_k`).
    """
    if params.regions == "auto" or n_regions >= int(params.regions):
        return None
    k = int(params.regions)
    if phases is not None and phases < k:
        reason = (f"Algorithm {1 if k == 2 else 2} left {k - phases} of its {k} phases empty "
                  "(the paper's algorithms are not split back to K; algorithm 'recursive' is)")
    elif phases is not None:
        reason = "the clean-up and the merge of small regions took what Algorithms 1/2 made"
    else:
        # the split back to K (split_regions_to_k) decides last, and it is bound by min_region_points only
        reason = (f"no region could be split further into parts of at least {params.min_region_points} points "
                  "(min_region_points)")
    return {"requested": k, "found": int(n_regions), "reason": reason}


def _finish(
    ctx: _StageContext,
    params: SegmentationParams,
    codes: np.ndarray,
    feats: np.ndarray,
    rms: np.ndarray,
    modes: list[int],
    solve: dict,
    seconds: dict,
    revised: tuple | None = None,
):
    """Node codes (C order) → SegmentationResult: renumbering, points, coherent parts, stats.

    ``revised`` is :func:`_revise`'s result when the caller has it already (a given K taken
    from the automatic partition, ``fixed_k='from-auto'``); ``codes`` is then not used.
    """
    from .pipeline import SegmentationResult

    t0 = time.perf_counter()
    # Algorithms 1/2 may leave a phase empty; counted before the renumbering drops it
    phases = int(np.unique(codes).size) if solve["algorithm"] == "paper" else None
    if revised is None:
        revised = _revise(ctx, params, codes)
    sorted_labels, refine, part_merge, sub_parts, small_before = revised
    distinct = _point_labels(ctx, sorted_labels)
    graph = ctx.graph(params.cleanup_knn)
    min_points = int(np.ceil(params.cleanup_fraction * distinct.size))
    if params.cleanup and min_points > 1:
        distinct, cleanup = coherent_parts(distinct, graph, min_points,
                                           islands_only=params.cleanup_scope == "islands")
    else:
        count, _ = _pieces_of_labels(distinct.size, graph[0], graph[1], distinct)
        cleanup = {"merged_pieces": 0, "merged_points": 0, "pieces": int(count), "rounds": 0, "min_points": 0}
    cleanup["enabled"] = bool(params.cleanup)
    cleanup["knn"] = int(params.cleanup_knn)
    cleanup["scope"] = params.cleanup_scope
    # the clean-up can leave a region that was scattered in pieces smaller than min_region_points
    sorted_labels, distinct, small_after = _merge_small(ctx, params, sorted_labels, distinct)
    if solve["algorithm"] == "recursive" and params.regions != "auto":
        final_splits = 0
        if sorted_labels.max() + 1 < params.regions:
            # what the clean-up and the merge of small regions took from a given K, split back
            sorted_labels, distinct, final_splits = split_regions_to_k(
                sorted_labels, distinct, ctx.point_nodes, feats, ctx.node_graph, int(params.regions),
                params.min_region_points)
        solve = dict(solve, fixed_k=dict(solve.get("fixed_k") or {}, final_splits=final_splits))
    small_regions = {key: value + small_after[key] if key != "min_points" else value
                     for key, value in small_before.items()}
    node_labels = _in_eigen_order(ctx, sorted_labels)
    n_regions = int(sorted_labels.max()) + 1
    n_pieces, piece = _pieces_of_labels(distinct.size, graph[0], graph[1], distinct)
    labels = distinct[ctx.inverse].astype(np.int32)
    t1 = time.perf_counter()

    node_counts = np.bincount(sorted_labels, minlength=n_regions)
    point_counts = np.bincount(labels, minlength=n_regions)
    first_piece = np.zeros(int(piece.max()) + 1 if piece.size else 0, dtype=np.int64)
    first_piece[piece] = distinct
    parts_per_region = np.bincount(first_piece, minlength=n_regions)
    regions = []
    for r in range(n_regions):
        sel = sorted_labels == r
        regions.append(
            {
                "label": r,
                "points": int(point_counts[r]),
                "nodes": int(node_counts[r]),
                "parts": int(parts_per_region[r]),
                "mean_F": [float(v) for v in feats[sel].mean(axis=0)],
            }
        )
    short = _regions_short(params, n_regions, phases)
    if short is not None:
        log.warning("segmentation: %d of the %d regions asked for: %s", n_regions, params.regions, short["reason"])
    stats = {
        "nodes": int(ctx.omega_index.size),
        "regions_requested": params.regions,
        "regions_found": n_regions,
        "regions_short": short,
        "regions_with_points": int(np.count_nonzero(point_counts)),
        "parts": int(n_pieces),
        "small_regions": small_regions,
        "algorithm": solve["algorithm"],
        "mode_rms": [float(v) for v in rms],
        "cleanup": cleanup,
        "refine": refine,
        "part_merge": part_merge,
        "sub_parts": sub_parts,
        "omega_pieces": ctx.omega_pieces(params),
        **{key: value for key, value in solve.items() if key not in ("algorithm", "energies", "iterations", "stop_reason")},
        **seconds,
        "seconds_map": t1 - t0,
    }
    stats["seconds"] = sum(v for key, v in stats.items() if key.startswith("seconds_") and key != "seconds_per_iteration")
    log.info(
        "segmentation: %d regions (%d below %d points merged), %d parts (%d pieces / %d points merged), "
        "%d iterations (%s), %.3f s",
        n_regions,
        small_regions["merged"],
        small_regions["min_points"],
        n_pieces,
        cleanup["merged_pieces"],
        cleanup["merged_points"],
        solve["iterations"],
        solve["stop_reason"],
        stats["seconds"],
    )
    return SegmentationResult(
        labels=labels,
        node_labels=node_labels.astype(np.int32),
        energies=np.asarray(solve["energies"], dtype=np.float64),
        iterations=int(solve["iterations"]),
        stop_reason=str(solve["stop_reason"]),
        regions=regions,
        modes=list(modes),
        stats=stats,
    )


def _split_on(splitter: _RecursiveSplitter, states: list, gains: list, counts: list, target: int, auto: bool,
              max_regions: int, threshold: float) -> None:
    """:meth:`_RecursiveSplitter.run` on from where the hierarchy stopped (its last state is the new run's
    first), the new states, gains and region counts appended to one greedy sequence's lists."""
    more, more_gains, _ = splitter.run(target, auto, max_regions, threshold)
    states += more[1:]
    gains += more_gains
    counts += [int(np.unique(s).size) for s in more[1:]]


def _deep_state(splitter: _RecursiveSplitter, states: list, gains: list, counts: list,
                params: SegmentationParams) -> np.ndarray:
    """The hierarchy's partition where the automatic rule would stop with ``sub_part_split_threshold``
    and ``sub_part_max_regions``: the first state with that many regions or whose best split gains
    less than that fraction of the data term.  ``states``, ``gains`` and ``counts`` (one greedy
    sequence) are extended in place when the splitter has not yet gone that deep."""
    limit = splitter.data_weight * splitter.total_sse * params.sub_part_split_threshold

    def first() -> int | None:
        for j, count in enumerate(counts):
            if count >= params.sub_part_max_regions or (j < len(gains) and gains[j] < limit):
                return j
        return None

    found = first()
    if found is None:
        _split_on(splitter, states, gains, counts, 1, True, params.sub_part_max_regions,
                  params.sub_part_split_threshold)
        found = first()
    return states[len(states) - 1 if found is None else found]


def _fixed_k_from_auto(ctx: _StageContext, splitter: _RecursiveSplitter, automatic: tuple,
                       deeper: np.ndarray | None, capacities: np.ndarray | None, k: int, min_points: int = 0):
    """K regions from the automatic partition (``fixed_k='from-auto'``): :func:`_revise`'s tuple and the stats.

    ``automatic`` is the automatic partition as :func:`_revise` returned it.  Fewer regions:
    :meth:`_RecursiveSplitter.merge_to` of it (adjacent pairs, least energy increase first);
    more: :func:`add_regions_to_k` with the refined ``deeper`` partition.  The tuple is None
    (the caller takes the hierarchy's partition at K) where more regions are wanted and there
    are no creases to rank by or the deeper partition cannot give K.
    """
    labels = automatic[0]
    k_auto = int(labels.max()) + 1
    info = {"mode": "from-auto", "auto_regions": k_auto, "merged": 0, "added": 0, "fallback": None}
    if k < k_auto:
        merged, info["merged"] = splitter.merge_to(labels, k)
        return (_renumber(merged)[0], *automatic[1:]), info
    if k == k_auto:
        return automatic, info
    if capacities is None or deeper is None:
        info["fallback"] = "no creases to rank the deeper regions by (the shell encloses nothing)"
        return None, info
    refined, added = add_regions_to_k(labels, deeper, ctx.node_graph, capacities, k, ctx.node_points, min_points)
    if int(refined.max()) + 1 < k:
        info["fallback"] = f"the deeper partition gives {int(refined.max()) + 1} regions, not {k}"
        return None, info
    info["added"] = added["added"]
    return (refined, *automatic[1:]), info


def segment_eigenfunctions_many(
    dens,
    eig,
    params: SegmentationParams,
    regions: Sequence[int | str],
    progress: Progress | None = None,
) -> list:
    """Segmentations of one eigen stage for several region counts, sharing the work.

    Every requested count is segmented as :func:`segment_eigenfunctions` would with
    ``params.model_copy(update={'regions': r})``; the requests served by recursive
    splits with the same modes share one run of the splitting (each K is a partition
    of the same greedy hierarchy, brought to exactly K by merges if a split made more
    pieces), and all share the map from points to nodes and the k-nearest-neighbour
    graph of the clean-up.

    Parameters
    ----------
    dens, eig : DensityResult, EigenResult
    params : SegmentationParams
        Everything but ``regions``.
    regions : sequence of int or 'auto'
    progress : callable, optional

    Returns
    -------
    list of SegmentationResult, one per entry of ``regions``.
    """
    report = progress if progress is not None else (lambda f, m: None)
    ctx = _StageContext(dens, eig)
    requests = [params.model_copy(update={"regions": r}) for r in regions]
    results: list = [None] * len(requests)
    groups: dict[tuple, list[int]] = {}
    paper: list[tuple[int, list[int]]] = []
    for i, p in enumerate(requests):
        modes = p.effective_modes if p.modes != "auto" else auto_modes(p.regions, ctx.k, p)
        _check_modes(modes, ctx.k)
        if p.uses_paper_algorithm:
            paper.append((i, modes))
        else:
            groups.setdefault(tuple(modes), []).append(i)
    n_tasks = len(paper) + len(groups)

    def part(task: int) -> Progress:  # progress of one task within its share of [0, 0.95]
        lo, width = 0.95 * task / n_tasks, 0.95 / n_tasks
        return lambda f, m: report(lo + width * min(max(f, 0.0), 1.0), m)

    for task, (i, modes) in enumerate(paper):
        results[i] = _paper_segmentation(ctx, requests[i], modes, part(task))
    for gi, (modes, members) in enumerate(groups.items()):
        t0 = time.perf_counter()
        p0 = requests[members[0]]
        weights = _mode_weights(eig.eigenvalues, modes, p0.mode_weighting)
        feats, rms = ctx.features(modes, weights)
        feats, thickness = _with_thickness(ctx, p0, feats)
        # merges back to K weigh the eigenfunctions only: a thin connector between two parts lies
        # between them in the eigenfunctions but far from both in thickness, and with the thickness
        # channel counted it would outlive a merge of the two parts it joins
        merge_columns = len(modes) if thickness["applied"] else None
        splitter = _RecursiveSplitter(feats, ctx.mask, np.asarray(dens.phi, dtype=np.float64), p0, merge_columns,
                                      ctx.node_graph, ctx.pieces)
        fixed = [int(requests[i].regions) for i in members if requests[i].regions != "auto"]
        auto = any(requests[i].regions == "auto" for i in members)
        from_auto = bool(fixed) and p0.fixed_k == "from-auto"  # a given K from the automatic partition
        states, gains, auto_state = splitter.run(
            max(fixed, default=1),
            auto or from_auto,
            p0.max_regions,
            p0.split_threshold,
            progress=part(len(paper) + gi),
        )
        counts = [int(np.unique(s).size) for s in states]
        capacities = ctx.crease_capacities(p0.refine_convex_weight, ctx.open_shell(p0))
        deep_codes, deep = None, None  # the sub-parts' deeper partition, and refined (once, for both uses)
        if (auto or from_auto) and p0.sub_parts and capacities is not None:
            deep_codes = _deep_state(splitter, states, gains, counts, p0)
            deep = _refined(ctx, p0, deep_codes)
        automatic = None  # regions='auto' as _finish takes it (revised), the merges that made it, its state
        if auto or from_auto:
            s_auto = int(auto_state)
            auto_codes, auto_merges = splitter.merge_to(states[s_auto], min(counts[s_auto], p0.max_regions))
            automatic = (_revise(ctx, p0.model_copy(update={"regions": "auto"}), auto_codes, deep),
                         auto_merges, s_auto)
        deeper = None  # the deeper partition (refined) that regions above the automatic count come from
        if from_auto and capacities is not None and max(fixed) > int(automatic[0][0].max()) + 1:
            wide = p0.model_copy(update={"sub_part_max_regions": max(p0.sub_part_max_regions, max(fixed))})
            deep_k = _deep_state(splitter, states, gains, counts, wide)
            if np.unique(deep_k).size < max(fixed):  # the gain rule stopped it short of K: split on to K
                _split_on(splitter, states, gains, counts, max(fixed), False, p0.max_regions, p0.split_threshold)
                deep_k = states[-1]
            deeper = deep if deep_k is deep_codes else _refined(ctx, p0, deep_k)
        t1 = time.perf_counter()
        energy = splitter.total_sse - np.concatenate([[0.0], np.cumsum(gains)])
        for i in members:
            t2 = time.perf_counter()
            p = requests[i]
            codes, revised, fixed_k = None, None, None
            if p.regions == "auto":
                revised, merges, s = automatic
                reason = "auto"
            elif from_auto:
                revised, fixed_k = _fixed_k_from_auto(ctx, splitter, automatic[0], deeper, capacities,
                                                      int(p.regions), p.min_region_points)
                merges, s = fixed_k["merged"], automatic[2]
                reason = "regions"
            if revised is None:  # the hierarchy's own partition at K
                target = int(p.regions)
                reachable = [j for j, c in enumerate(counts) if c >= target]
                s = reachable[0] if reachable else len(states) - 1
                reason = "regions" if reachable else "no_split"
                codes, merges = splitter.merge_to(states[s], target)
            solve = {
                "algorithm": "recursive",
                "energies": energy[: s + 1],
                "iterations": splitter.iterations,
                "split_solves": splitter.solved,
                "stop_reason": reason,
                "splits": s,
                "merges": merges,
                "split_gains": [float(g / splitter.total_sse) for g in gains[:s]],
                "mode_weights": [float(w) for w in weights],
                "thickness": thickness,
            }
            if p.regions != "auto":
                solve["fixed_k"] = fixed_k or {"mode": p.fixed_k}
            seconds = {"seconds_solve": (t1 - t0) / len(members), "seconds_merge": time.perf_counter() - t2}
            results[i] = _finish(ctx, p, codes, feats, rms, list(modes), solve, seconds, revised=revised)
    report(1.0, "segmentation done")
    return results


def _paper_segmentation(ctx: _StageContext, params: SegmentationParams, modes: list[int], report: Progress):
    """Algorithm 1 (2 regions) or 2 (4 regions) on the whole of Ω."""
    t0 = time.perf_counter()
    feats, rms = ctx.features(modes)
    weights = params.weights if params.weights is not None else [1.0] * params.regions
    report(0.02, "initial partition")
    init = initial_labels(feats, params.regions, params.init, ctx.mask)
    t1 = time.perf_counter()
    solver = split_bregman_two_phase if params.regions == 2 else split_bregman_four_phase
    codes, _psi, hist = solver(
        feats,
        ctx.mask,
        ctx.dens.phi,
        weights=weights,
        mu=params.mu,
        tol=params.tol,
        max_iter=params.max_iter,
        stable_iter=params.stable_iter,
        init_labels=init,
        boundary=params.boundary,
        return_history=True,
        progress=lambda f, m: report(0.05 + 0.85 * f, m),
    )
    t2 = time.perf_counter()
    solve = {
        "algorithm": "paper",
        "energies": hist["energies"],
        "iterations": int(hist["iterations"]),
        "stop_reason": str(hist["stop_reason"]),
        "thickness": _thickness_stats(params, "Algorithms 1 and 2 segment the eigenfunctions only (the paper)"),
    }
    seconds = {
        "seconds_init": t1 - t0,
        "seconds_solve": t2 - t1,
        "seconds_per_iteration": (t2 - t1) / max(hist["iterations"], 1),
    }
    return _finish(ctx, params, codes, feats, rms, modes, solve, seconds)


def segment_eigenfunctions(
    dens, eig, params: SegmentationParams = SegmentationParams(), progress: Progress | None = None
):
    """Segment Ω by the chosen eigenfunctions and label every input point (paper §4).

    Parameters
    ----------
    dens : volseg.pipeline.DensityResult
        Stage 1: φ on the grid, the distinct points and the map to input order.
    eig : volseg.pipeline.EigenResult
        Stage 2: ``node_values[:, j]`` is eigenfunction j at the nodes
        ``omega_index`` of Ω (j = 0 the constant mode).
    params : SegmentationParams
        ``regions`` (2 → Algorithm 1, 4 → Algorithm 2, any other K or 'auto' →
        recursive two-region splits, see :class:`_RecursiveSplitter`), ``modes``
        (1-based over the non-constant eigenfunctions: mode m is column m; 'auto' →
        :func:`auto_modes`), ``weights``, ``mu``, ``tol``, ``max_iter``,
        ``stable_iter``, ``init``, ``boundary``, the clean-up options.
    progress : callable, optional
        ``progress(fraction, message)`` with fraction in [0, 1].

    Returns
    -------
    SegmentationResult
        ``node_labels`` per node of Ω and ``labels`` per input point (input order),
        0..R−1 with 0 the largest region by node count (empty regions dropped);
        ``regions`` [{label, points, nodes, parts, mean_F}] with ``points`` counted
        after the clean-up, ``parts`` the connected pieces of the label on the
        points' k-nearest-neighbour graph and ``mean_F`` the region mean of the
        (normalised, weighted) modes, and of the thickness channel last when it was
        applied; ``energies``, ``iterations``, ``stop_reason``
        ('tol', 'stable_labels', 'max_iter' for Algorithms 1/2; 'regions', 'auto' or
        'no_split' for recursive splits), ``modes`` and ``stats`` (seconds, sizes,
        ``cleanup`` = {merged_pieces, merged_points, pieces, min_points, scope, …},
        ``refine``, ``thickness`` = {enabled, applied, weight, smoothing, measure,
        median_diameter | reason}, ``parts``).

    Notes
    -----
    Ω is taken from ``eig.omega_index`` (the nodes the eigenfunctions are sampled
    at), the normal of the Neumann condition from ``dens.phi``.  An input point
    takes the label of the grid node of Ω nearest to it (Euclidean distance,
    ``scipy.spatial.cKDTree``) — the paper's voxel-to-vertex correspondence; the
    distinct points are looked up once and the labels spread to duplicates through
    ``dens.inverse``.  Then, with ``cleanup`` (default), the coherent-parts clean-up
    (:func:`coherent_parts`) runs on the k-nearest-neighbour graph of the distinct
    points; ``node_labels`` are the solver's, before it.
    """
    report = progress if progress is not None else (lambda f, m: None)
    return segment_eigenfunctions_many(dens, eig, params, [params.regions], progress=report)[0]
