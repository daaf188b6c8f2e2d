"""Regions made parts on the points (docs/method.md §7).

coherent_parts
    Every label split into its connected pieces on the k-nearest-neighbour graph, and pieces
    below a size merged into the neighbour they touch most, so that no stray islands are left.
merge_small_regions
    Regions of fewer than ``min_region_points`` points merged into the region they touch most.
split_regions_to_k
    What the clean-up and the merge took from a given K split back: the region of the largest
    data term cut along the principal axis of its features, where both sides keep
    ``min_region_points``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .graphs import _renumber
from .hierarchy import _principal_split, _sse

__all__ = ["coherent_parts", "merge_small_regions", "split_regions_to_k"]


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


def _with_cut_off_fragments(piece: np.ndarray, members: np.ndarray, graph: tuple[np.ndarray, np.ndarray],
                            n: int) -> np.ndarray:
    """``piece`` (connected, part of the region ``members``) with what taking it would cut off.

    Taking ``piece`` out of the connected part of the region that holds it can leave the rest of
    that part in several fragments (a cut across a thin part, or a side that reaches round).
    All but the largest would stay behind as fragments of the old region, away from its body,
    so they go with ``piece``; each touches it (it was joined to the rest through it), so
    both the new region and what is left of that part of the old one are connected.  Other
    parts of the region (a region can be, say, two legs) are left alone.  Sorted node numbers.
    """
    inside = np.zeros(n, dtype=bool)
    inside[members] = True
    _, part = _pieces_of_labels(n, graph[0], graph[1], inside)  # no edge joins the region to the rest
    home = members[part[members] == part[piece[0]]]
    rest = np.setdiff1d(home, piece, assume_unique=True)
    if rest.size == 0:
        return piece
    return np.setdiff1d(home, _largest_piece(rest, graph, n), assume_unique=True)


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
    projection is tried first), with whatever taking it cuts off from the rest of its part
    of the region (:func:`_with_cut_off_fragments`, so that neither side is left in
    fragments), becomes a new region — if it and the rest of the region both keep at least
    ``min_points`` points.  A region that cannot be cut so is passed over for the next one;
    where none can, the same is tried with the cut at the median projection (two halves of
    the region's nodes: a region merged from small ones can hold a few outlying nodes that
    the two-means cut takes off alone); when that fails too, fewer than ``k`` regions are
    returned.  The points of the region go with their nearest node; points the clean-up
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
                piece = _with_cut_off_fragments(_largest_piece(members[side == s], node_graph, n), members,
                                                node_graph, n)
                moved = (points == r) & np.isin(point_nodes, piece)
                if least <= np.count_nonzero(moved) <= point_counts[r] - least:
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
