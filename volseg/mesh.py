"""Triangle meshes and per-face segmentations (Princeton Segmentation Benchmark data).

This module reads the benchmark's ``.off`` meshes and ``.seg`` label files and provides
the mesh-topology helpers the PSB metrics (:mod:`volseg.metrics`) are built on: unique
edges, face adjacency across shared edges, splitting labels into edge-connected parts
(the benchmark's ``segPreprocess`` step) and transferring per-vertex labels to faces.

All functions are vectorised with numpy / scipy; none loops over faces or vertices in
Python.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .errors import InputError, ParseError

__all__ = [
    "TriMesh",
    "read_off_mesh",
    "read_seg",
    "face_areas",
    "mesh_edges",
    "face_adjacency",
    "normalize_labels",
    "split_into_connected_parts",
    "vertex_labels_to_faces",
]

log = logging.getLogger(__name__)

_COMMENT_RE = re.compile(r"#[^\n]*")


@dataclass
class TriMesh:
    """A triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float64 array
        Vertex positions.
    faces : (F, 3) int64 array
        0-based vertex indices of each triangle.

    Raises
    ------
    InputError
        If the arrays have the wrong shape, contain non-finite coordinates or
        out-of-range vertex indices.
    """

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3:
            raise InputError(f"vertices must have shape (V, 3), got {v.shape}", code="bad_mesh")
        if f.size == 0:
            f = f.reshape(0, 3)
        if f.ndim != 2 or f.shape[1] != 3:
            raise InputError(f"faces must have shape (F, 3), got {f.shape}", code="bad_mesh")
        if f.size and not np.issubdtype(f.dtype, np.integer):
            if not np.all(np.equal(np.mod(f, 1), 0)):
                raise InputError("face indices must be integers", code="bad_mesh")
        f = f.astype(np.int64, copy=False)
        if not np.all(np.isfinite(v)):
            raise InputError("vertex coordinates must be finite", code="bad_mesh")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise InputError(
                f"face vertex indices must lie in 0..{len(v) - 1}, got {f.min()}..{f.max()}",
                code="bad_mesh",
            )
        self.vertices = np.ascontiguousarray(v)
        self.faces = np.ascontiguousarray(f)

    @property
    def n_vertices(self) -> int:
        """Number of vertices V."""
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        """Number of faces F."""
        return int(self.faces.shape[0])


def read_off_mesh(path: str | os.PathLike) -> TriMesh:
    """Read a triangle mesh from an ASCII OFF file (the PSB format).

    The header is the keyword ``OFF`` followed by ``nV nF nE``. The third count is the
    number of edges in PSB files (not 0); it is ignored. Then follow ``nV`` lines
    ``x y z`` and ``nF`` lines ``3 a b c`` with 0-based indices. ``#`` comments are
    allowed.

    Parameters
    ----------
    path : str or path-like
        The ``.off`` file.

    Returns
    -------
    TriMesh
        The mesh, faces in file order.

    Raises
    ------
    ParseError
        If the file is not a triangle-only ASCII OFF file.
    """
    with open(path, "r", encoding="ascii", errors="strict") as fh:
        text = fh.read()
    if "#" in text:
        text = _COMMENT_RE.sub(" ", text)
    tokens = text.split()
    where = os.fspath(path)
    if not tokens or tokens[0] != "OFF":
        raise ParseError("not an OFF file: the first token must be 'OFF'", where=where)
    try:
        n_v, n_f = int(tokens[1]), int(tokens[2])
        int(tokens[3])  # edge count: present in PSB files, value unused
    except (IndexError, ValueError) as exc:
        raise ParseError("OFF header must be 'OFF' then 'nV nF nE'", where=where) from exc
    if n_v < 0 or n_f < 0:
        raise ParseError("negative element counts in OFF header", where=where)
    start = 4
    end_v = start + 3 * n_v
    face_tokens = tokens[end_v:]
    if len(tokens) < end_v or len(face_tokens) < 4 * n_f:
        raise ParseError("OFF file is truncated", where=where)
    try:
        vertices = np.array(tokens[start:end_v], dtype=np.float64).reshape(n_v, 3)
        fdata = np.array(face_tokens[: 4 * n_f], dtype=np.int64).reshape(n_f, 4)
    except ValueError as exc:
        raise ParseError(f"malformed number in OFF file: {exc}", where=where) from exc
    if n_f and not np.all(fdata[:, 0] == 3):
        raise ParseError("only triangle faces ('3 a b c') are supported", where=where)
    if len(face_tokens) > 4 * n_f:
        log.debug("%s: %d trailing tokens after the faces ignored", where, len(face_tokens) - 4 * n_f)
    try:
        return TriMesh(vertices, fdata[:, 1:])
    except InputError as exc:
        raise ParseError(exc.message, where=where) from exc


def read_seg(path: str | os.PathLike) -> np.ndarray:
    """Read a PSB ``.seg`` file: one integer label per line, one line per face.

    Parameters
    ----------
    path : str or path-like
        The ``.seg`` file.

    Returns
    -------
    (F,) int64 array
        The label of each face, in ``.off`` face order (not renumbered).

    Raises
    ------
    ParseError
        If a line is not an integer.
    """
    with open(path, "r", encoding="ascii") as fh:
        tokens = fh.read().split()
    try:
        return np.array(tokens, dtype=np.int64)
    except ValueError as exc:
        raise ParseError(f"malformed label in .seg file: {exc}", where=os.fspath(path)) from exc


def face_areas(mesh: TriMesh) -> np.ndarray:
    """Area of every face.

    Parameters
    ----------
    mesh : TriMesh

    Returns
    -------
    (F,) float64 array
        Half the norm of the cross product of two edge vectors.
    """
    p = mesh.vertices[mesh.faces]
    cr = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return 0.5 * np.sqrt(np.einsum("ij,ij->i", cr, cr))


def mesh_edges(mesh: TriMesh) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges and the edge of each face corner.

    Parameters
    ----------
    mesh : TriMesh

    Returns
    -------
    edges : (E, 2) int64 array
        Vertex pairs ``(u, v)`` with ``u < v``, sorted lexicographically.
    face_edges : (F, 3) int64 array
        ``face_edges[f, k]`` is the index in ``edges`` of the edge from corner ``k`` to
        corner ``(k + 1) % 3`` of face ``f``.
    """
    f = mesh.faces
    half = np.stack([f, np.roll(f, -1, axis=1)], axis=2).reshape(-1, 2)
    half.sort(axis=1)
    n_v = max(mesh.n_vertices, 1)
    keys = half[:, 0] * n_v + half[:, 1]
    ukeys, inverse = np.unique(keys, return_inverse=True)
    edges = np.stack([ukeys // n_v, ukeys % n_v], axis=1)
    return edges, inverse.reshape(-1, 3)


def face_adjacency(mesh: TriMesh, *, return_edges: bool = False):
    """Pairs of faces that share an edge.

    Every unordered pair of distinct faces incident to a common edge is listed once
    (for a manifold edge that is its two faces; a non-manifold edge with k faces gives
    all k(k-1)/2 pairs). Found by sorting the faces' edge keys.

    Parameters
    ----------
    mesh : TriMesh
    return_edges : bool, optional
        Also return, for each pair, the index of the shared edge in
        ``mesh_edges(mesh)[0]``.

    Returns
    -------
    pairs : (P, 2) int64 array
        Face index pairs ``(f, g)`` with ``f < g``.
    edge_ids : (P,) int64 array
        Only if ``return_edges``: the shared edge of each pair. (If two faces share
        more than one edge, the pair appears once per shared edge.)
    """
    edges, face_edges = mesh_edges(mesh)
    eid = face_edges.reshape(-1)
    fid = np.repeat(np.arange(mesh.n_faces, dtype=np.int64), 3)
    order = np.lexsort((fid, eid))
    eid_s, fid_s = eid[order], fid[order]
    counts = np.bincount(eid_s, minlength=len(edges)) if len(eid_s) else np.zeros(0, np.int64)
    max_k = int(counts.max()) if counts.size else 0
    a_parts, b_parts, e_parts = [], [], []
    # offsets d = 1..max_k-1 (max_k is 2 on a manifold mesh): pair sorted entries p and p+d
    for d in range(1, max_k):
        same = eid_s[:-d] == eid_s[d:]
        a_parts.append(fid_s[:-d][same])
        b_parts.append(fid_s[d:][same])
        e_parts.append(eid_s[:-d][same])
    if a_parts:
        a = np.concatenate(a_parts)
        b = np.concatenate(b_parts)
        e = np.concatenate(e_parts)
    else:
        a = b = e = np.zeros(0, dtype=np.int64)
    keep = a != b  # a degenerate face may list the same edge twice
    pairs = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)[keep]
    if return_edges:
        return pairs, e[keep]
    return pairs


def normalize_labels(labels) -> tuple[np.ndarray, int]:
    """Renumber arbitrary integer labels to 0..K-1 (gaps removed, order of value kept).

    Parameters
    ----------
    labels : (N,) array-like of integers

    Returns
    -------
    normalized : (N,) int64 array
    n_labels : int
        K, the number of distinct labels.

    Raises
    ------
    InputError
        If the labels are not one-dimensional or not integer valued.
    """
    arr = np.asarray(labels)
    if arr.ndim != 1:
        raise InputError(f"labels must be one-dimensional, got shape {arr.shape}", code="bad_labels")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.issubdtype(arr.dtype, np.number) or not np.all(np.isfinite(arr)) or not np.all(
            np.equal(np.mod(arr, 1), 0)
        ):
            raise InputError("labels must be integers", code="bad_labels")
    arr = arr.astype(np.int64, copy=False)
    if arr.size == 0:
        return arr, 0
    lo, hi = int(arr.min()), int(arr.max())
    if lo == 0 and hi < 4 * arr.size + 16:
        # fast path (PSB case): bincount instead of a sort
        present = np.bincount(arr, minlength=hi + 1) > 0
        k = int(present.sum())
        if k == hi + 1:
            return arr.copy(), k
        remap = np.cumsum(present) - 1
        return remap[arr].astype(np.int64), k
    uniq, inv = np.unique(arr, return_inverse=True)
    return inv.astype(np.int64).reshape(-1), int(len(uniq))


def _check_face_labels(mesh: TriMesh, face_labels) -> np.ndarray:
    lab = np.asarray(face_labels)
    if lab.shape != (mesh.n_faces,):
        raise InputError(
            f"need one label per face ({mesh.n_faces}), got shape {lab.shape}", code="bad_labels"
        )
    return lab


def split_into_connected_parts(mesh: TriMesh, face_labels) -> np.ndarray:
    """Give every edge-connected part of every label its own label.

    This is the benchmark's ``segPreprocess`` step (after label transfer): faces are
    connected when they share an edge and carry the same label; each connected part
    becomes a segment. Labels are renumbered 0..K-1 in order of each part's first
    (lowest-index) face.

    Parameters
    ----------
    mesh : TriMesh
    face_labels : (F,) array-like of integers

    Returns
    -------
    (F,) int64 array
        New labels 0..K-1, K >= number of distinct input labels.
    """
    lab = _check_face_labels(mesh, face_labels)
    lab, _ = normalize_labels(lab)
    n = mesh.n_faces
    if n == 0:
        return lab
    pairs = face_adjacency(mesh)
    same = lab[pairs[:, 0]] == lab[pairs[:, 1]]
    p = pairs[same]
    graph = sp.coo_matrix((np.ones(len(p), dtype=np.int8), (p[:, 0], p[:, 1])), shape=(n, n)).tocsr()
    _, comp = connected_components(graph, directed=False)
    # renumber in order of first face
    _, first = np.unique(comp, return_index=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first), dtype=np.int64)
    return rank[comp]


def vertex_labels_to_faces(mesh: TriMesh, vertex_labels) -> np.ndarray:
    """Transfer per-vertex labels to faces by majority vote of the 3 corners.

    Rule (deterministic): if at least two corners share a label, the face gets that
    label; if all three differ, the face gets the label of its **first** corner
    (``mesh.faces[f, 0]``).

    Parameters
    ----------
    mesh : TriMesh
    vertex_labels : (V,) array-like of integers

    Returns
    -------
    (F,) int64 array
        Face labels (values as given, not renumbered).
    """
    vl = np.asarray(vertex_labels)
    if vl.shape != (mesh.n_vertices,):
        raise InputError(
            f"need one label per vertex ({mesh.n_vertices}), got shape {vl.shape}", code="bad_labels"
        )
    return majority_face_labels(mesh.faces, vl)


def majority_face_labels(faces: np.ndarray, vertex_labels: np.ndarray) -> np.ndarray:
    """The rule of :func:`vertex_labels_to_faces` on bare arrays.

    Parameters
    ----------
    faces : (F, 3) int array
        Vertex indices of the triangles (each below ``len(vertex_labels)``).
    vertex_labels : (V,) int array

    Returns
    -------
    (F,) int64 array
        The label two or three corners share, else the first corner's.
    """
    c = np.asarray(vertex_labels).astype(np.int64, copy=False)[np.asarray(faces)]
    a, b, d = c[:, 0], c[:, 1], c[:, 2]
    # a wins if a==b or a==c or all differ; only b==c (!= a) makes b win
    return np.where((b == d) & (a != b), b, a)
