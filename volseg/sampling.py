"""Points on a mesh's faces where its vertices leave the surface unsampled.

A mesh read as a point cloud is its vertices.  A scanned or remeshed surface has its
vertices everywhere, a few points per point spacing, and its vertices are the cloud.
A CAD export does not: a flat face of any size is two triangles, a cylinder is two
rings of vertices joined by long slivers, so the vertices sample the fillets and the
rims and leave the faces empty.  The union of the points' Gaussians (Ω, docs/method.md
§1) is then a set of tubes around the rims, not the shape, and the segmentation of
those tubes means nothing.  :func:`surface_gap_samples` puts points on the faces where
no vertex is near - at the vertices' median spacing, finer for a mesh of a few vertices,
coarser where the surface would need more than the budget - when such gaps are at least
half of the surface, so that the cloud covers the shape and a well-sampled mesh is left as
it is.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

log = logging.getLogger(__name__)

#: Default most points added to one mesh (``read_cloud``'s ``max_surface_samples``).
DEFAULT_MAX_SURFACE_SAMPLES = 20_000
#: A candidate point is kept when no vertex is within this many sample spacings of it.
DEFAULT_GAP = 1.5
#: The spacing is at most sqrt(area / this): a mesh of a few vertices (a box) still gets a surface.
MIN_SURFACE_POINTS = 2_000
#: Points are added only where at least this share of the surface is a gap (of the candidates).
DEFAULT_MIN_GAP_SHARE = 0.5
# Triangles handled at once: bounds the memory of their corners and candidates.
_CHUNK = 1 << 20
# The plastic number: the R2 sequence (Roberts 2018) built on it spreads any number of
# points evenly over the unit square, without a random generator, so the samples of a
# mesh - and so the id of its cloud - are the same on every machine and every read.
_PLASTIC = 1.324717957244746


@dataclass
class SurfaceSamples:
    """Points added on a mesh's faces (:func:`surface_gap_samples`).

    Attributes
    ----------
    points : (M, 3) float64
        The added points, M >= 0, in the order of the faces they lie on.
    nearest_vertex : (M,) int64
        Index of the corner of its triangle nearest to each added point (that vertex's
        properties are the point's).
    spacing : float
        The sample spacing s (see :func:`surface_gap_samples`; 0 without faces).
    candidates : int
        Points placed on the faces at spacing s before those near a vertex were dropped.
    area : float
        Surface area of the faces.
    gap_share : float
        The share of the candidates with no vertex near: how much of the surface the
        vertices leave unsampled (0 … 1).  Below ``min_gap_share`` nothing is added.
    """

    points: np.ndarray
    nearest_vertex: np.ndarray
    spacing: float
    candidates: int
    area: float
    gap_share: float = 0.0


def surface_gap_samples(
    vertices: np.ndarray,
    faces: np.ndarray,
    max_samples: int = DEFAULT_MAX_SURFACE_SAMPLES,
    gap: float = DEFAULT_GAP,
    min_gap_share: float = DEFAULT_MIN_GAP_SHARE,
) -> SurfaceSamples:
    """Sample a triangle mesh's faces where its vertices leave gaps.

    Parameters
    ----------
    vertices : (N, 3) float
        Vertex coordinates (finite).
    faces : (F, 3) int
        Triangles as indices into ``vertices`` (polygons fan-triangulated by the caller).
    max_samples : int
        Most candidate points placed on the whole surface; the spacing grows to keep
        within it, so the result has at most this many points.
    gap : float
        A candidate is kept when no vertex is within ``gap`` × s of it.
    min_gap_share : float
        Nothing is added unless at least this share of the candidates is kept: a mesh
        whose vertices sample most of its surface is left as it is.

    Returns
    -------
    SurfaceSamples

    Notes
    -----
    The candidates are spaced s: the median distance from a vertex to its nearest
    distinct neighbour (where the vertices are that dense the surface is sampled), but
    at most sqrt(area / 2000), so that a mesh of a few vertices - a box - still gets
    a surface, and at least sqrt(area / ``max_samples``).  Each triangle gets its step
    of ⌊running sum of the areas / s²⌋ (the total is ⌊area / s²⌋ and no triangle's
    share is lost to rounding), placed by the R2 low-discrepancy sequence folded into
    the triangle, so the same mesh gets the same points on every machine.

    A candidate more than ``gap`` × s from every vertex lies in a gap.  On an evenly
    meshed surface no point of a triangle is farther than its circumradius, about
    0.6 s, from a corner; a coarse triangle among fine ones has a gap in its middle.
    That alone is no reason to change the cloud: a few points added to a scanned mesh
    move the segmentation's decisions as much as a small turn of the shape does
    (docs/evaluation-experiments.md), so points are added only where the gaps are most
    of the surface (``min_gap_share``, a half).  That is a CAD export - a flat face's
    corners, a cylinder's rings, close along the ring and far across (a cylinder of 32
    sections: 93 % of its surface a gap, a box 98 %) - and of the 38 PSB meshes the
    two Bearings (72 %, 80 %), the Octopus 125 (66 %: its vertices come in clusters)
    and the Fourleg 398 (52 %); the other 34 have at most 39 %.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    empty_points, empty_nearest = np.empty((0, 3)), np.empty(0, dtype=np.int64)
    if max_samples < 1 or faces.shape[0] == 0 or vertices.shape[0] < 2:
        return SurfaceSamples(empty_points, empty_nearest, 0.0, 0, 0.0)
    # one float per triangle (the corners are what the chunks below bound)
    areas_all = np.concatenate([_triangle_areas(vertices, faces[i:i + _CHUNK])
                                for i in range(0, faces.shape[0], _CHUNK)])
    area = float(areas_all.sum())
    if not np.isfinite(area) or area <= 0.0:
        return SurfaceSamples(empty_points, empty_nearest, 0.0, 0, 0.0)
    tree = cKDTree(vertices)
    spacing = min(_vertex_spacing(tree), float(np.sqrt(area / MIN_SURFACE_POINTS)))
    spacing = max(spacing, float(np.sqrt(area / max_samples)))
    kept_points, kept_nearest = [], []
    running, placed = 0.0, 0
    for start in range(0, faces.shape[0], _CHUNK):
        chunk, areas = faces[start:start + _CHUNK], areas_all[start:start + _CHUNK]
        # Each triangle's count is its step of floor(running area / s²): the counts add up
        # to floor(area / s²) <= max_samples, and small triangles still get their share.
        cumulative = np.floor((running + np.cumsum(areas)) / spacing**2)
        counts = np.diff(np.concatenate(([np.floor(running / spacing**2)], cumulative))).astype(np.int64)
        running += float(areas.sum())
        # never more than max_samples, whatever the rounding of the running sum does
        capped = np.minimum(np.cumsum(counts), max_samples - placed)
        counts = np.diff(np.concatenate(([0], np.maximum(capped, 0))))
        triangle = np.repeat(np.arange(chunk.shape[0]), counts)
        if triangle.size == 0:
            continue
        uv = _r2(placed, triangle.size)
        placed += triangle.size
        outside = uv.sum(axis=1) > 1.0  # fold the square's far half onto the triangle
        uv[outside] = 1.0 - uv[outside]
        a, b, c = (vertices[chunk[triangle, j]] for j in range(3))
        candidates = a + uv[:, :1] * (b - a) + uv[:, 1:] * (c - a)
        far = _far_from_every_vertex(tree, candidates, gap * spacing) & np.all(np.isfinite(candidates), axis=1)
        kept_points.append(candidates[far])
        # the properties of a point come from the nearest corner of its own triangle (the squared
        # distances of coordinates near the doubles' limit overflow to inf; any corner will do there)
        corners = np.stack([a[far], b[far], c[far]], axis=1)
        with np.errstate(over="ignore", invalid="ignore"):
            closest = np.argmin(np.linalg.norm(corners - candidates[far][:, None, :], axis=2), axis=1)
        kept_nearest.append(chunk[triangle[far], closest].astype(np.int64))
    points = np.concatenate(kept_points) if kept_points else empty_points
    nearest = np.concatenate(kept_nearest) if kept_nearest else empty_nearest
    share = points.shape[0] / placed if placed else 0.0
    log.debug("surface gaps: %d of %d candidates (%.0f %%) at spacing %.4g (%d vertices, %d faces)",
              points.shape[0], placed, 100 * share, spacing, vertices.shape[0], faces.shape[0])
    if share < min_gap_share:
        return SurfaceSamples(empty_points, empty_nearest, spacing, placed, area, share)
    return SurfaceSamples(points, nearest, spacing, placed, area, share)


def fan_triangles(polygons: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """(F, 3) triangles of polygons given as index sequences: (i0, ik, ik+1) for each k.

    ``polygons`` is a list of index sequences of any sizes, or an (P, k) array of polygons of
    one size.  Polygons with fewer than three corners give no triangle.  The triangles come
    polygon after polygon, each polygon's in fan order (int64).
    """
    if isinstance(polygons, np.ndarray) and polygons.ndim == 2:
        # polygons of one size k, at once: the k - 2 triangles of each polygon in a row, polygon after polygon
        k = polygons.shape[1]
        if k < 3:
            return np.empty((0, 3), dtype=np.int64)
        polygons = polygons.astype(np.int64, copy=False)
        if k == 3:
            return polygons
        first = np.broadcast_to(polygons[:, :1], (polygons.shape[0], k - 2))
        return np.stack([first, polygons[:, 1:-1], polygons[:, 2:]], axis=2).reshape(-1, 3)
    return fan_polygons(*ragged_polygons(polygons))


def ragged_polygons(polygons: list) -> tuple[np.ndarray, np.ndarray]:
    """A list of index sequences as one flat int64 array of their indices and their sizes."""
    sizes = np.fromiter(map(len, polygons), dtype=np.int64, count=len(polygons))
    if not sizes.sum():
        return np.empty(0, dtype=np.int64), sizes
    return np.concatenate([np.asarray(p, dtype=np.int64).reshape(-1) for p in polygons]), sizes


def fan_polygons(indices: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """:func:`fan_triangles` of polygons of mixed sizes given flat: polygon p is ``indices[o_p : o_p +
    sizes[p]]``, with o_p the sum of the sizes before it.  All at once, without a loop over the polygons
    (a mesh of triangles, quads and n-gons, as Blender exports them)."""
    indices = np.asarray(indices, dtype=np.int64)
    sizes = np.asarray(sizes, dtype=np.int64)
    starts = np.cumsum(sizes) - sizes
    per_polygon = np.maximum(sizes - 2, 0)  # its number of triangles
    polygon = np.repeat(np.arange(sizes.size), per_polygon)
    # the k-th triangle of a polygon (k = 1 … size - 2) is (i0, ik, ik+1)
    k = ranks_in_groups(per_polygon) + 1
    first = starts[polygon]
    return np.stack([indices[first], indices[first + k], indices[first + k + 1]], axis=1)


def ranks_in_groups(sizes: np.ndarray) -> np.ndarray:
    """0, 1, …, s − 1 for every group of ``sizes`` in turn: each element's place in its group, for
    groups of consecutive elements (int64, ``sizes.sum()`` of them)."""
    sizes = np.asarray(sizes, dtype=np.int64)
    return np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)


def _far_from_every_vertex(tree: cKDTree, candidates: np.ndarray, reach: float) -> np.ndarray:
    """Which candidates have no vertex within ``reach``.

    A nearest-neighbour query from inside a hollow shell of vertices visits most of the tree
    (every vertex is about as far), so the candidates in a cell of side reach / √3 that holds a
    vertex - within reach of it, whatever their place in the cell - are settled first, and only
    the others are queried, with the search bounded by ``reach``.
    """
    vertices = tree.data
    cell = reach / np.sqrt(3.0)
    lo = np.minimum(vertices.min(axis=0), candidates.min(axis=0))
    with np.errstate(all="ignore"):  # coordinates far beyond the cell size: no grid, the queries alone
        v_cells, c_cells = np.floor((vertices - lo) / cell), np.floor((candidates - lo) / cell)
        shape = np.maximum(v_cells.max(axis=0), c_cells.max(axis=0)) + 1
        cells = float(np.prod(shape))
    unsettled = np.ones(candidates.shape[0], dtype=bool)
    if np.isfinite(cells) and cells < 2.0**62:  # one int64 key per cell
        shape = shape.astype(np.int64)
        strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
        unsettled = ~np.isin(c_cells.astype(np.int64) @ strides, np.unique(v_cells.astype(np.int64) @ strides))
    far = np.zeros(candidates.shape[0], dtype=bool)
    if unsettled.any():
        distance, _ = tree.query(candidates[unsettled], distance_upper_bound=reach)
        far[unsettled] = ~np.isfinite(distance)
    return far


def _triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    with np.errstate(over="ignore", invalid="ignore"):  # a triangle too large for doubles gets no point
        areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return np.where(np.isfinite(areas), areas, 0.0)


def _vertex_spacing(tree: cKDTree, sample: int = 100_000, neighbours: int = 8) -> float:
    """Median distance from a vertex to its nearest vertex at another position (0 if none).

    Measured on at most ``sample`` vertices spread through the file (every k-th), against all of
    them: the median of 10⁵ is as good as of 10⁶, at a tenth of the cost.  A vertex repeated (an
    OBJ's seams, a PLY's split normals) is its own nearest neighbour at 0; the first positive
    distance among the ``neighbours`` nearest is taken instead.
    """
    vertices = tree.data
    step = max(1, vertices.shape[0] // sample)
    k = min(neighbours, vertices.shape[0])
    distance, _ = tree.query(vertices[::step], k=k)
    distance = distance.reshape(-1, k)
    positive = np.where(distance > 0, distance, np.inf).min(axis=1)
    positive = positive[np.isfinite(positive)]
    return float(np.median(positive)) if positive.size else 0.0


def _r2(start: int, count: int) -> np.ndarray:
    """Points start … start + count − 1 of the R2 sequence in the unit square."""
    index = np.arange(start + 1, start + count + 1, dtype=np.float64)
    return np.stack([(0.5 + index / _PLASTIC) % 1.0, (0.5 + index / _PLASTIC**2) % 1.0], axis=1)
