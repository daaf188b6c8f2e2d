"""Boundaries on concave creases and the rules on them (docs/method.md §6–§7).

refine_boundaries
    Each boundary moved, by at most a few graph edges, to the cheapest cut near it: a minimum
    s–t cut with crease capacities as edge costs runs along a concave crease where there is one.
merge_non_part_boundaries
    The part merge of the automatic K: two adjacent regions joined when their boundary lies on no
    concave crease, between regions of one thickness, across a body.
add_salient_parts
    The sub-parts of the automatic K: deeper regions of the hierarchy that a concave crease bounds
    and that stand out made regions of their own.
add_regions_to_k
    A given K above the automatic count: deeper regions of concave boundary added.
shell_thickness
    Ω's mean thickness ``2 |Ω| / |∂Ω|`` in grid spacings, which turns node counts into areas and
    cut faces into lengths for the tests above.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import scipy.sparse as sp

from .graphs import _renumber
from .hierarchy import _cut_faces
from .split_bregman import _face_adjacency

__all__ = [
    "refine_boundaries",
    "merge_non_part_boundaries",
    "add_salient_parts",
    "add_regions_to_k",
    "shell_thickness",
]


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
