"""The paper's Algorithms 1 and 2: two and four regions by the vectorial piecewise-constant
Mumford–Shah model (paper §4).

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
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp

from ..params import SegmentationParams
from .graphs import grid_graph

__all__ = ["split_bregman_two_phase", "split_bregman_four_phase", "initial_labels"]

Progress = Callable[[float, str], None]
_DEFAULTS = SegmentationParams()
#: Upwind chains of ring nodes are followed this many steps when the extension
#: matrix is built; what is left (weights below 1e-10 of a row) goes to the
#: mean of the ring node's neighbours in Ω.
_EXTENSION_STEPS = 32
_PROGRESS_EVERY = 10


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
