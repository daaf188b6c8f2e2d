"""Any number of regions by recursive two-region splits (docs/method.md §6).

``_RecursiveSplitter`` keeps a hierarchy of connected regions of Ω: the split of a region is
Algorithm 1 on that region alone (started from the best two-means cut along the principal axis of
its features), and the region split next is the one whose split lowers the Mumford–Shah energy
(data term + cut area) the most.  The automatic K stops where that gain falls below
``split_threshold`` × the data term of Ω as one region; the hierarchy's own partition at a given K
is that of its first splits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..params import SegmentationParams
from .graphs import _renumber, grid_graph
from .split_bregman import Progress, _Fidelity, _LevelSet, _build_operator, _face_adjacency, _run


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
