"""Concave creases of the surface a point cloud samples: inside, outward normals, crease measures.

The volumetric pipeline knows Ω, a shell a few grid spacings thick around the points, but not
which side of it is the inside.  :func:`solid_of_shell` reads that from Ω itself (what the
outside cannot reach), :func:`enclosed_solid` also where a scan's holes make the shell leak
(:func:`sealed_solid`: the inside that a ball too large for the holes cannot reach),
:func:`outward_normals` turns the points' PCA normals to point away from it, and the angular
distance of Katz & Tal (2003) between neighbouring normals — large across a crease, larger
across a concave one — gives

* :func:`crease_capacities`: the cost of cutting each edge of a neighbourhood graph, low
  across concave creases (the boundary refinement of :mod:`volseg.segment`, on the grid graph
  of Ω with the normals of :func:`solid_normals` of the filled shape), and
* :func:`crease_conductivity`: a conductivity per point, low on concave creases, that the
  eigen stage can put into the stiffness (``EigenParams.conductivity = 'crease'``).

References
----------
Katz, S. and Tal, A. (2003) Hierarchical mesh decomposition using fuzzy clustering and cuts.
ACM Trans. Graph. 22(3), 954–961 (the angular distance η(1 − cos α), η small for convex).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .distance import distance_to_background

log = logging.getLogger(__name__)


#: An enclosed volume below this share of Ω's nodes is small (:func:`enclosed_solid`): the thin
#: walls of the benchmark's tables, cups and glasses enclose 0.06–1.2 % of their Ω in pockets
#: within the wall, a closed surface whose shell leaks (the Cyberware horse: 4 nodes of 142,447)
#: as little, and a closed solid's shell 5–190 %.
SMALL_ENCLOSURE = 0.02
#: The radii (grid spacings) of the balls :func:`sealed_solid` rolls, smallest first: the holes of
#: real scans of closed surfaces (the Stanford bunny's reconstruction at res 2, the libigl bunny,
#: the Cyberware horse, the full bunny) stop balls of 2, 2, 3 and 6.
SEAL_RADII = (2, 3, 4, 6, 8, 12)
#: A ball seals a leaky shell when what it cannot reach is at least this share of Ω's nodes …
SEAL_MIN_ENCLOSURE = 0.2
#: … and at least this many times the narrow gaps it cannot enter from outside either (the
#: concavities of the shape narrower than the ball, which stay out of the solid).
SEAL_MIN_GAIN = 4.0


@dataclass
class Enclosure:
    """What Ω's shell encloses (:func:`enclosed_solid`).

    Attributes
    ----------
    solid : (nx, ny, nz) bool or None
        The solid (see :func:`solid_of_shell`); None when Ω encloses nothing.
    fraction : float
        The enclosed nodes that are not in Ω, as a share of Ω's nodes (0 when nothing).
    sealed_radius : int or None
        The radius (grid spacings) of the ball that sealed a leaky shell, None when the
        solid is Ω's own.
    """

    solid: np.ndarray | None
    fraction: float
    sealed_radius: int | None = None


def _unreachable(mask: np.ndarray) -> np.ndarray:
    """Nodes off ``mask`` that the grid's border cannot reach without crossing it (6-neighbourhood)."""
    from scipy import ndimage

    comp, _ = ndimage.label(~mask)
    sides = [comp[0], comp[-1], comp[:, 0], comp[:, -1], comp[:, :, 0], comp[:, :, -1]]
    border = np.unique(np.concatenate([side.ravel() for side in sides]))
    return ~mask & ~np.isin(comp, border[border > 0])


def _with_inner_half(inside: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``inside`` and the nodes of Ω nearer to it than to the outside (the shell's inner half)."""
    outside = ~mask & ~inside
    nearer_inside = distance_to_background(~inside) < distance_to_background(~outside)
    return inside | (mask & nearer_inside)


def solid_of_shell(mask: np.ndarray) -> np.ndarray | None:
    """The solid a closed shell Ω bounds: what the outside cannot reach, plus the inner half of the shell.

    Parameters
    ----------
    mask : (nx, ny, nz) bool
        Ω on the grid (a shell of a few spacings around the points).

    Returns
    -------
    (nx, ny, nz) bool or None
        Nodes not reachable from the grid's border without crossing Ω (a flood fill of the
        complement, 6-neighbourhood), together with the nodes of Ω nearer to them than to
        the outside; None when Ω encloses nothing (an open or leaky shell).
    """
    inside = _unreachable(mask)
    if not inside.any():
        return None
    return _with_inner_half(inside, mask)


def sealed_solid(
    mask: np.ndarray,
    radii: tuple[int, ...] = SEAL_RADII,
    min_enclosure: float = SEAL_MIN_ENCLOSURE,
    min_gain: float = SEAL_MIN_GAIN,
) -> tuple[np.ndarray | None, int | None]:
    """The solid a leaky shell bounds for a ball too large to pass its holes, and that ball's radius.

    A scan of a closed surface has holes where the scanner saw nothing (the base of the
    Stanford bunny, patches of the Cyberware horse that a few long triangles bridge): the
    shell Ω leaks there and encloses nothing, or a few pockets, and the shape's thickness is
    lost.  A ball of radius r rolled in from the grid's border (its centres: the nodes farther
    than r from Ω that the border reaches through such nodes) does not pass a hole narrower
    than about 2r; what it sweeps is the outside.  Of the rest of the complement, the pieces
    that hold a centre it could not reach are cavities wider than the ball — the inside —
    and the others the shape's concavities narrower than it (gaps between fingers, between a
    thin wall's sides), which stay out.  The smallest r of ``radii`` whose inside is at least
    ``min_enclosure`` × Ω's nodes, and at least ``min_gain`` × those narrow gaps, seals the
    shell.  An open scan, or a thin wall the shell fills, has no such cavity: the inside is
    empty or smaller than the gaps at every radius.

    Parameters
    ----------
    mask : (nx, ny, nz) bool
        Ω on the grid.
    radii : tuple of int
        Ball radii to try, grid spacings, ascending.
    min_enclosure, min_gain : float
        The test above.

    Returns
    -------
    solid : (nx, ny, nz) bool or None
        The inside with the inner half of Ω, as :func:`solid_of_shell`; None when no radius
        passes.
    radius : int or None
        The radius that sealed the shell.
    """
    from scipy import ndimage

    mask = np.asarray(mask, dtype=bool)
    n = int(np.count_nonzero(mask))
    if n == 0 or not radii:
        return None, None
    pad = int(max(radii)) + 1  # the border must be free for the largest ball's centres
    padded = np.pad(mask, pad)
    inner = tuple(slice(pad, -pad) for _ in range(3))
    clearance = distance_to_background(~padded)
    for r in radii:
        centres = clearance > r
        rolled = ~_unreachable(~centres) & centres  # the centres the border reaches
        swept = distance_to_background(~rolled) <= r
        rest = ~padded & ~swept
        pieces, _ = ndimage.label(rest)
        cavities = np.unique(pieces[centres & ~rolled])
        inside = np.isin(pieces, cavities[cavities > 0])
        enclosed = int(np.count_nonzero(inside))
        gaps = int(np.count_nonzero(rest)) - enclosed
        if enclosed >= min_enclosure * n and enclosed >= min_gain * gaps:
            log.info("Ω's shell leaks: a ball of radius %d grid spacings does not pass its holes and leaves "
                     "%d nodes inside (Ω has %d; narrow gaps %d)", r, enclosed, n, gaps)
            return _with_inner_half(inside[inner], mask), int(r)
    return None, None


def enclosed_solid(mask: np.ndarray, small: float = SMALL_ENCLOSURE, seal: bool = True) -> Enclosure:
    """The solid Ω encloses: :func:`solid_of_shell`, or where that is below ``small`` × Ω (a leaky
    shell, or a thin wall) and ``seal`` is true, :func:`sealed_solid` when it seals it."""
    mask = np.asarray(mask, dtype=bool)
    n = max(int(np.count_nonzero(mask)), 1)
    solid = solid_of_shell(mask)
    fraction = 0.0 if solid is None else float(np.count_nonzero(solid & ~mask)) / n
    if seal and fraction < small:
        sealed, radius = sealed_solid(mask)
        if sealed is not None:
            return Enclosure(sealed, float(np.count_nonzero(sealed & ~mask)) / n, radius)
    return Enclosure(solid, fraction)


def outward_normals(points: np.ndarray, grid, solid: np.ndarray, k: int = 12) -> np.ndarray:
    """Unit normals of the points (PCA of the k nearest neighbours), turned away from ``solid``.

    The side is read from the gradient of the solid's indicator smoothed by a Gaussian of
    one grid spacing, by central differences at the points (half a spacing each way).

    Returns
    -------
    (n, 3) float64
    """
    from scipy import ndimage
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    kk = min(k + 1, pts.shape[0])
    _, nb = cKDTree(pts).query(pts, k=kk)
    nb = nb.reshape(pts.shape[0], kk)
    centred = pts[nb] - pts[nb].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
    normals = vecs[:, :, 0]
    smooth = ndimage.gaussian_filter(solid.astype(np.float64), 1.0)
    ijk = (pts - np.asarray(grid.origin)) / grid.spacing
    inward = np.empty_like(pts)
    for a in range(3):
        step = np.zeros(3)
        step[a] = 0.5
        hi = ndimage.map_coordinates(smooth, (ijk + step).T, order=1, mode="nearest")
        lo = ndimage.map_coordinates(smooth, (ijk - step).T, order=1, mode="nearest")
        inward[:, a] = hi - lo
    return normals * np.where(np.einsum("ij,ij->i", normals, inward) > 0, -1.0, 1.0)[:, None]


def solid_normals(solid: np.ndarray, mask: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    """Outward unit normals at the nodes of ``mask`` (C order): −∇(G_σ ∗ χ_solid) / ‖·‖.

    The indicator of the solid smoothed by a Gaussian of ``sigma`` grid spacings is smooth
    across Ω's thickness, so every node of the shell gets the normal of the nearby surface;
    noise in the points reaches it only through Ω, which the density already smooths.
    ``solid`` is any closed body on the grid: the solid the shell bounds (the shape
    diameter's rays) or the filled shape Ω ∪ solid (the boundary refinement: its surface
    follows thin parts the shell fills, where the solid stops short).
    """
    from scipy import ndimage

    smooth = ndimage.gaussian_filter(solid.astype(np.float64), sigma)
    g = np.stack([np.gradient(smooth, axis=a)[mask] for a in range(3)], axis=1)
    return -g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)


def angular_distance(
    points: np.ndarray, normals: np.ndarray, graph: tuple[np.ndarray, np.ndarray], convex_weight: float = 0.2
) -> np.ndarray:
    """``η (1 − n_i·n_j)`` per edge, η = 1 across a concave crease and ``convex_weight`` elsewhere.

    An edge crosses a concave crease when the outward normals turn towards each other,
    ``(n_j − n_i)·(p_j − p_i) < 0``; 0 on a plane, 1 across a concave right angle.
    """
    rows, cols = graph
    d = points[cols] - points[rows]
    cos = np.clip(np.einsum("ij,ij->i", normals[rows], normals[cols]), -1.0, 1.0)
    concave = np.einsum("ij,ij->i", normals[cols] - normals[rows], d) < 0
    return np.where(concave, 1.0, float(convex_weight)) * (1.0 - cos)


def crease_capacities(
    points: np.ndarray, normals: np.ndarray, graph: tuple[np.ndarray, np.ndarray], convex_weight: float = 0.2
) -> np.ndarray:
    """Cost of cutting each edge of ``graph``: ``1 / (1 + d / mean d)``, d the :func:`angular_distance`.

    Values in (0, 1]: 1 on a plane, about 0.2 across a concave right angle on a smooth cloud.
    """
    dist = angular_distance(points, normals, graph, convex_weight)
    return 1.0 / (1.0 + dist / max(float(dist.mean()), 1e-12))


def crease_conductivity(
    points: np.ndarray,
    normals: np.ndarray,
    graph: tuple[np.ndarray, np.ndarray],
    scale: float = 0.05,
    floor: float = 0.02,
    convex_weight: float = 0.2,
) -> np.ndarray:
    """Conductivity per point, ``max(floor, 1 / (1 + d_max / scale))``, low on concave creases.

    ``d_max`` is the largest :func:`angular_distance` of the point's edges.  Unlike
    :func:`crease_capacities` it is not relative to the cloud's mean, so a crease of a given
    angle conducts alike on every shape: with the defaults a concave right angle gives
    0.048, a concave 30° crease 0.28, a plane 1.
    """
    rows, cols = graph
    dist = angular_distance(points, normals, graph, convex_weight)
    d_max = np.zeros(points.shape[0])
    np.maximum.at(d_max, rows, dist)
    np.maximum.at(d_max, cols, dist)
    return np.maximum(1.0 / (1.0 + d_max / float(scale)), float(floor))
