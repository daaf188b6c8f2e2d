"""Princeton Segmentation Benchmark (PSB) metrics, as the benchmark's C++ evaluator computes them.

Four metrics compare an *evaluated* face segmentation ``S1`` with a *reference*
segmentation ``S2`` of the same triangle mesh (definitions, weights and quirks in
``docs/psb_metrics.md`` of the shared docs; where the paper and the evaluator ``segEval``
differ, the evaluator is followed, because it produced the published numbers):

* Cut Discrepancy (CD): pooled mean, over the cut vertices of both segmentations, of the
  edge-graph (Dijkstra) distance to the other segmentation's cut vertices, divided by the
  area-weighted mean radius r̄ of the mesh. Undefined (``None``) if either side has no cut.
* Hamming Distance (HD) with missing rate Rm and false-alarm rate Rf, area weighted.
* Rand Index error 1 − RI, face-count weighted, with the evaluator's integer-division
  quirk in the denominator.
* Global / Local Consistency Error (GCE, LCE) in the face-count variant and in the
  benchmark's "area" variant (area ratios, uniform average over faces).

Labels may be any integers; they are renumbered 0..K-1 first (the evaluator itself needs
gap-free labels). Labels are **not** split into connected parts here; call
:func:`volseg.mesh.split_into_connected_parts` first to reproduce the benchmark's
pre-processing of algorithm output.

To score many segmentations of one mesh, build a :class:`MeshMetricsContext` once (it
caches edges, edge lengths, the vertex graph and r̄) and :meth:`MeshMetricsContext.prepare`
each segmentation once (it caches label counts, cut vertices and the distance field);
every function here accepts either raw label arrays or prepared segmentations.
"""

from __future__ import annotations

import logging
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from .errors import InputError
from .mesh import TriMesh, face_adjacency, face_areas, mesh_edges, normalize_labels

__all__ = [
    "METRIC_NAMES",
    "MeshMetricsContext",
    "PreparedSegmentation",
    "cut_discrepancy",
    "hamming_distance",
    "rand_index_error",
    "consistency_error",
    "evaluate_pair",
]

log = logging.getLogger(__name__)

#: Keys of :func:`evaluate_pair`, in the column order of the benchmark's reference CSV.
METRIC_NAMES = (
    "CD",
    "GCE_facecount",
    "LCE_facecount",
    "GCE_areaset",
    "LCE_areaset",
    "HD",
    "HD_Rm",
    "HD_Rf",
    "RI_error",
)

# Dense contingency tables up to this many cells, sparse (sort based) above.
_DENSE_CELLS = 1 << 21


class MeshMetricsContext:
    """Per-mesh data the metrics need, computed lazily and once.

    Parameters
    ----------
    mesh : TriMesh
        The mesh all segmentations scored with this context belong to.

    Attributes
    ----------
    mesh : TriMesh
    n_faces : int
    areas : (F,) float64 array
        Face areas.
    total_area : float
    edges : (E, 2) int64 array
        Unique undirected edges.
    edge_lengths : (E,) float64 array
    adjacent_faces : (P, 2) int64 array
        Face pairs sharing an edge.
    adjacent_edge : (P,) int64 array
        The shared edge of each pair in ``adjacent_faces``.
    graph : (V, V) scipy.sparse.csr_matrix
        Vertex–edge graph weighted by Euclidean edge length (for Dijkstra).
    mean_radius : float
        r̄: area-weighted mean distance of face centroids to the (area-weighted)
        mesh centroid.
    """

    def __init__(self, mesh: TriMesh):
        if not isinstance(mesh, TriMesh):
            raise TypeError(f"expected a TriMesh, got {type(mesh).__name__}")
        self.mesh = mesh
        self.n_faces = mesh.n_faces

    @cached_property
    def areas(self) -> np.ndarray:
        return face_areas(self.mesh)

    @cached_property
    def total_area(self) -> float:
        return float(self.areas.sum())

    @cached_property
    def _edge_data(self):
        edges, _ = mesh_edges(self.mesh)
        pairs, eids = face_adjacency(self.mesh, return_edges=True)
        return edges, pairs, eids

    @property
    def edges(self) -> np.ndarray:
        return self._edge_data[0]

    @property
    def adjacent_faces(self) -> np.ndarray:
        return self._edge_data[1]

    @property
    def adjacent_edge(self) -> np.ndarray:
        return self._edge_data[2]

    @cached_property
    def edge_lengths(self) -> np.ndarray:
        v = self.mesh.vertices
        e = self.edges
        return np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)

    @cached_property
    def graph(self) -> sp.csr_matrix:
        e = self.edges
        # csgraph ignores zero weights in sparse input; keep zero-length edges as edges
        w = np.maximum(self.edge_lengths, np.finfo(np.float64).tiny)
        n_v = self.mesh.n_vertices
        g = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n_v, n_v)).tocsr()
        return g

    @cached_property
    def mean_radius(self) -> float:
        a = self.areas
        total = self.total_area
        if not total > 0:
            raise InputError("mesh has zero total area", code="degenerate_mesh")
        centroids = self.mesh.vertices[self.mesh.faces].mean(axis=1)
        center = (a[:, None] * centroids).sum(axis=0) / total
        r = np.linalg.norm(centroids - center, axis=1)
        return float((a * r).sum() / total)

    def prepare(self, labels) -> "PreparedSegmentation":
        """Normalise a face labelling and attach it to this mesh.

        Parameters
        ----------
        labels : (F,) array-like of integers, or PreparedSegmentation

        Returns
        -------
        PreparedSegmentation
        """
        if isinstance(labels, PreparedSegmentation):
            if labels.context is self:
                return labels
            labels = labels.labels
        return PreparedSegmentation(self, labels)


class PreparedSegmentation:
    """A face segmentation of one mesh, with cached per-segmentation data.

    Create with :meth:`MeshMetricsContext.prepare`.

    Attributes
    ----------
    context : MeshMetricsContext
    labels : (F,) int64 array
        Labels renumbered 0..K-1.
    n_segments : int
        K.
    counts : (K,) int64 array
        Faces per segment.
    segment_areas : (K,) float64 array
    cut_vertices : (C,) int64 array
        Endpoints of the cut edges (edges whose two faces have different labels),
        sorted, without repetition.
    distance_to_cut : (V,) float64 array or None
        Dijkstra distance along mesh edges from every vertex to the nearest cut vertex;
        ``None`` if there is no cut.
    """

    def __init__(self, context: MeshMetricsContext, labels):
        lab = np.asarray(labels)
        if lab.shape != (context.n_faces,):
            raise InputError(
                f"need one label per face ({context.n_faces}), got shape {lab.shape}",
                code="bad_labels",
            )
        self.context = context
        self.labels, self.n_segments = normalize_labels(lab)
        self.labels.setflags(write=False)

    @cached_property
    def counts(self) -> np.ndarray:
        return np.bincount(self.labels, minlength=self.n_segments)

    @cached_property
    def segment_areas(self) -> np.ndarray:
        return np.bincount(self.labels, weights=self.context.areas, minlength=self.n_segments)

    @cached_property
    def cut_vertices(self) -> np.ndarray:
        ctx = self.context
        pairs = ctx.adjacent_faces
        lab = self.labels
        cut = lab[pairs[:, 0]] != lab[pairs[:, 1]]
        mark = np.zeros(ctx.mesh.n_vertices, dtype=bool)
        mark[ctx.edges[ctx.adjacent_edge[cut]].reshape(-1)] = True
        return np.flatnonzero(mark)

    @cached_property
    def distance_to_cut(self) -> np.ndarray | None:
        src = self.cut_vertices
        if src.size == 0:
            return None
        n_v = self.context.mesh.n_vertices
        if src.size == n_v:
            return np.zeros(n_v)
        return dijkstra(self.context.graph, directed=False, indices=src, min_only=True)


def _as_context(mesh) -> MeshMetricsContext:
    if isinstance(mesh, MeshMetricsContext):
        return mesh
    if isinstance(mesh, TriMesh):
        return MeshMetricsContext(mesh)
    raise TypeError(f"expected a TriMesh or MeshMetricsContext, got {type(mesh).__name__}")


class _Contingency:
    """Non-empty cells of the overlap table of two prepared segmentations."""

    __slots__ = ("i", "j", "n", "w")

    def __init__(self, s1: PreparedSegmentation, s2: PreparedSegmentation, *, areas: bool = True):
        k1, k2 = s1.n_segments, s2.n_segments
        key = s1.labels * k2 + s2.labels
        weights = s1.context.areas if areas else None
        if k1 * k2 <= max(_DENSE_CELLS, 2 * len(key)):
            n = np.bincount(key, minlength=k1 * k2)
            cells = np.flatnonzero(n)
            self.n = n[cells]
            self.w = np.bincount(key, weights=weights, minlength=k1 * k2)[cells] if areas else None
        else:
            cells, inv = np.unique(key, return_inverse=True)
            inv = inv.reshape(-1)
            self.n = np.bincount(inv)
            self.w = np.bincount(inv, weights=weights) if areas else None
        self.i = cells // k2
        self.j = cells % k2


def _pair(mesh, s1, s2) -> tuple[MeshMetricsContext, PreparedSegmentation, PreparedSegmentation]:
    ctx = _as_context(mesh)
    return ctx, ctx.prepare(s1), ctx.prepare(s2)


def cut_discrepancy(mesh, seg_eval, seg_ref) -> float | None:
    """Cut Discrepancy, the evaluator's pooled-mean form.

    ``CD = [Σ_{p∈C1} d(p, C2) + Σ_{q∈C2} d(q, C1)] / ((|C1| + |C2|) · r̄)`` where ``C`` are
    cut vertices, ``d`` is the shortest-path distance along mesh edges and r̄ the
    area-weighted mean radius. Symmetric.

    Parameters
    ----------
    mesh : TriMesh or MeshMetricsContext
    seg_eval, seg_ref : (F,) array-like of integers or PreparedSegmentation

    Returns
    -------
    float or None
        ``None`` if either segmentation has no cut (a single segment), where the
        benchmark writes no value. ``inf`` if some cut vertex cannot reach the other
        segmentation's cuts (a disconnected mesh).
    """
    ctx, s1, s2 = _pair(mesh, seg_eval, seg_ref)
    c1, c2 = s1.cut_vertices, s2.cut_vertices
    if c1.size == 0 or c2.size == 0:
        return None
    d1, d2 = s1.distance_to_cut, s2.distance_to_cut
    total = float(d2[c1].sum() + d1[c2].sum())
    if not np.isfinite(total):
        log.warning("cut discrepancy is infinite: some cut vertices cannot reach the other cuts")
    return total / ((c1.size + c2.size) * ctx.mean_radius)


def _hamming(ctx: MeshMetricsContext, s1, s2, cont: _Contingency) -> tuple[float, float, float]:
    total = ctx.total_area
    if not total > 0:
        raise InputError("mesh has zero total area", code="degenerate_mesh")
    best_for_ref = np.zeros(s2.n_segments)
    np.maximum.at(best_for_ref, cont.j, cont.w)
    best_for_eval = np.zeros(s1.n_segments)
    np.maximum.at(best_for_eval, cont.i, cont.w)
    rm = (total - best_for_ref.sum()) / total
    rf = (total - best_for_eval.sum()) / total
    rm, rf = float(rm), float(rf)
    return 0.5 * (rm + rf), rm, rf


def hamming_distance(mesh, s1, s2) -> tuple[float, float, float]:
    """Area-weighted Hamming distance with missing and false-alarm rates.

    ``Rm = (A − Σ_j max_i w_ij) / A``, ``Rf = (A − Σ_i max_j w_ij) / A``,
    ``HD = (Rm + Rf) / 2``, with ``w_ij`` the area of ``R1_i ∩ R2_j`` and ``A`` the mesh
    area. HD is symmetric; Rm and Rf swap when ``s1`` and ``s2`` are swapped. With
    ``s1`` evaluated and ``s2`` the reference, Rm grows with over-segmentation of ``s1``.

    Parameters
    ----------
    mesh : TriMesh or MeshMetricsContext
    s1, s2 : (F,) array-like of integers or PreparedSegmentation
        Evaluated and reference segmentation.

    Returns
    -------
    (HD, Rm, Rf) : tuple of float
    """
    ctx, p1, p2 = _pair(mesh, s1, s2)
    return _hamming(ctx, p1, p2, _Contingency(p1, p2))


def _comb2_sum(x: np.ndarray) -> float:
    x = x.astype(np.int64, copy=False)
    return float((x * (x - 1) // 2).sum())


def _rand_index_error(p1: PreparedSegmentation, p2: PreparedSegmentation, cont: _Contingency) -> float:
    n = len(p1.labels)
    if n < 2:
        return 0.0
    s = _comb2_sum(p1.counts) + _comb2_sum(p2.counts) - 2.0 * _comb2_sum(cont.n)
    # The evaluator divides Σ n(n-1)/(2N) by the C integer (N-1)/2: denominator N·⌊(N-1)/2⌋
    # instead of C(N, 2) (differs for even N). N = 2 would divide by zero there; use C(2,2).
    half = (n - 1) // 2
    denom = float(n) * half if half > 0 else n * (n - 1) / 2.0
    return s / denom


class _LabelsOnly:
    """Minimal stand-in for PreparedSegmentation when no mesh is given (Rand Index)."""

    def __init__(self, labels):
        if isinstance(labels, PreparedSegmentation):
            self.labels, self.n_segments = labels.labels, labels.n_segments
            self.counts = labels.counts
            return
        lab = np.asarray(labels)
        self.labels, self.n_segments = normalize_labels(lab)
        self.counts = np.bincount(self.labels, minlength=self.n_segments)


def rand_index_error(s1, s2) -> float:
    """Rand Index error ``1 − RI`` over face pairs (face counts, no area weighting).

    ``[Σ_i C(n_i,2) + Σ_j C(m_j,2) − 2 Σ_ij C(n_ij,2)] / D`` with the evaluator's
    denominator ``D = N · ⌊(N−1)/2⌋`` (C integer division; equals C(N,2) for odd N, is
    N(N−2)/2 for even N). Symmetric.

    Parameters
    ----------
    s1, s2 : (N,) array-like of integers or PreparedSegmentation

    Returns
    -------
    float
        0 for fewer than 2 faces.
    """
    a, b = _LabelsOnly(s1), _LabelsOnly(s2)
    if a.labels.shape != b.labels.shape:
        raise InputError(
            f"segmentations differ in length: {a.labels.shape[0]} vs {b.labels.shape[0]}",
            code="bad_labels",
        )
    return _rand_index_error(a, b, _Contingency(a, b, areas=False))


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    out = np.zeros_like(num, dtype=np.float64)
    np.divide(num, den, out=out, where=den > 0)
    return out


def _consistency(p1: PreparedSegmentation, p2: PreparedSegmentation, cont: _Contingency) -> dict:
    n = len(p1.labels)
    keys = ("GCE_facecount", "LCE_facecount", "GCE_areaset", "LCE_areaset")
    if n == 0 or p1.n_segments in (1, n) or p2.n_segments in (1, n):
        return dict.fromkeys(keys, 0.0)
    out = {}
    cnt = cont.n.astype(np.float64)
    for suffix, size1, size2, inter in (
        ("facecount", p1.counts.astype(np.float64), p2.counts.astype(np.float64), cnt),
        ("areaset", p1.segment_areas, p2.segment_areas, cont.w),
    ):
        s1i, s2j = size1[cont.i], size2[cont.j]
        e12 = _ratio(s1i - inter, s1i)  # |R1 \ R2| / |R1| for the faces of this cell
        e21 = _ratio(s2j - inter, s2j)
        out["GCE_" + suffix] = float(min((cnt * e12).sum(), (cnt * e21).sum()) / n)
        out["LCE_" + suffix] = float((cnt * np.minimum(e12, e21)).sum() / n)
    return {k: out[k] for k in keys}


def consistency_error(mesh, s1, s2) -> dict:
    """Global and Local Consistency Error, face-count and area-ratio variants.

    Per face ``f`` in ``R1`` (segment of ``s1``) and ``R2`` (segment of ``s2``):
    ``E12 = |R1 \\ R2| / |R1|``, ``E21 = |R2 \\ R1| / |R2|``;
    ``GCE = min(Σ_f E12, Σ_f E21) / N``, ``LCE = Σ_f min(E12, E21) / N``. The
    ``_facecount`` variant measures ``|·|`` in faces, the ``_areaset`` variant (the one
    the benchmark plots) in area, still averaging uniformly over faces. If either
    segmentation has exactly 1 or exactly N segments all four are 0 (as in the
    evaluator). Symmetric.

    Parameters
    ----------
    mesh : TriMesh or MeshMetricsContext
    s1, s2 : (F,) array-like of integers or PreparedSegmentation

    Returns
    -------
    dict
        Keys ``GCE_facecount``, ``LCE_facecount``, ``GCE_areaset``, ``LCE_areaset``.
    """
    _, p1, p2 = _pair(mesh, s1, s2)
    return _consistency(p1, p2, _Contingency(p1, p2))


def evaluate_pair(mesh, s_eval, s_ref) -> dict:
    """All PSB metrics of one (evaluated, reference) pair.

    Parameters
    ----------
    mesh : TriMesh or MeshMetricsContext
        Pass a context (and prepared segmentations) when scoring many pairs of one mesh.
    s_eval, s_ref : (F,) array-like of integers or PreparedSegmentation
        Evaluated and reference (ground-truth) segmentation.

    Returns
    -------
    dict
        Keys exactly :data:`METRIC_NAMES` (the reference CSV's metric columns):
        ``CD`` (float or None), ``GCE_facecount``, ``LCE_facecount``, ``GCE_areaset``,
        ``LCE_areaset``, ``HD``, ``HD_Rm``, ``HD_Rf``, ``RI_error``.
    """
    ctx, p1, p2 = _pair(mesh, s_eval, s_ref)
    cont = _Contingency(p1, p2)
    hd, rm, rf = _hamming(ctx, p1, p2, cont)
    out = {"CD": cut_discrepancy(ctx, p1, p2)}
    out.update(_consistency(p1, p2, cont))
    out.update({"HD": hd, "HD_Rm": rm, "HD_Rf": rf, "RI_error": _rand_index_error(p1, p2, cont)})
    return {k: out[k] for k in METRIC_NAMES}
