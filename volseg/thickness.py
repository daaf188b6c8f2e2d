"""How thick the shape is at every node of Ω: the local thickness of the filled shape.

People cut shapes where the thickness changes — an arm is thinner than the body it joins, a
table leg thinner than the top — and leave a body of one thickness whole.  The eigenfunctions
of the operator know where a shape is narrow but vary smoothly along a thick body, so a
piecewise-constant fit of them alone cuts bodies in halves.  A thickness measure — the local
thickness of Hildebrand and Rüegsegger (1997) or the shape diameter of Shapira, Shamir and
Cohen-Or (2008) — as one more channel of the features
(``SegmentationParams.thickness_weight``) it makes a region of one thickness cheap to keep
whole and a cut at a change of thickness worth more.

* :func:`local_thickness` (default measure, ``SegmentationParams.thickness_measure = "local"``)
  — per node, the diameter of the largest ball inside the filled shape (Ω together with the
  solid it encloses, :func:`filled_shape`) that contains the node (Hildebrand and Rüegsegger
  1997), from Euclidean distance transforms, in grid spacings.  It needs no normals and
  measures the thin parts the shell fills (thin walls, and under noise thin legs) as the
  shell's thickness there, where the shape diameter's rays find no solid of their own: noise
  thickens the filled shape a little everywhere instead of removing the inside of thin parts.
  Where the shell encloses no solid the segmentation skips it on a clean open surface (on an
  open shell, Ω alone, it measures the shell, not the shape, and made the benchmark worse) and
  measures Ω itself where the points scatter off their surface, noisy thin walls the shell
  fills (``SegmentationParams.open_shell``: ``"auto"`` decides, ``"skip"`` and ``"as-filled"``
  force either);
* :func:`shape_diameter` (``"shape-diameter"``) — per node of Ω, the median length of the
  chords a cone of rays around the inward normal cuts from the solid
  (:func:`volseg.creases.solid_of_shell`, normals :func:`volseg.creases.solid_normals`), in
  grid spacings (Shapira, Shamir and Cohen-Or 2008); only where the shell encloses a solid;
* :func:`smooth_on_graph` — repeated neighbour averaging on a graph (the grid graph of Ω),
  which removes the measure's noise without moving a change of thickness far;
* :func:`thickness_channel` — a measure and the smoothing, as the standardised logarithm the
  segmentation appends.

References
----------
Hildebrand, T. and Rüegsegger, P. (1997) A new method for the model-independent assessment of
thickness in three-dimensional images.  Journal of Microscopy 185(1), 67–75.

Shapira, L., Shamir, A. and Cohen-Or, D. (2008) Consistent mesh partitioning and skeletonisation
using the shape diameter function.  The Visual Computer 24(4), 249–259.
"""

from __future__ import annotations

import logging

import numpy as np

from .distance import distance_to_background

log = logging.getLogger(__name__)


def filled_shape(mask: np.ndarray, solid: np.ndarray | None) -> np.ndarray:
    """Ω together with the solid it encloses (:func:`volseg.creases.solid_of_shell`; None: Ω alone)."""
    return mask if solid is None else mask | solid


def local_thickness(shape: np.ndarray, level_factor: float = 1.05) -> np.ndarray:
    """Local thickness of a binary shape: the diameter of the largest inscribed ball containing each node.

    Parameters
    ----------
    shape : (nx, ny, nz) bool
        The shape on the grid (:func:`filled_shape`).
    level_factor : float
        Ball radii are tried at the levels r = 1, f, f², … (f = ``level_factor`` > 1) up
        to the largest distance inside the shape; the result is exact to this factor.

    Returns
    -------
    (nx, ny, nz) float
        ``2 max{r : some node c has d(c) ≥ r and |x − c| ≤ f r}`` at every node x of the
        shape (d = its Euclidean distance transform, the distance to the nearest node
        outside; f = ``level_factor``), 0 outside; grid spacings, at least 2 inside (every
        node has d ≥ 1).

    Notes
    -----
    The definition of Hildebrand and Rüegsegger (1997) with the radii in bins
    [r, f r): for each level r, the centres ``{d ≥ r}`` are grown by f r (the bin's top,
    so that a centre with d just above r still reaches its whole ball) with one more
    distance transform, and a node reached takes r — the bin's bottom, so the value is
    low by less than the factor f, and a node up to f r from a centre of depth r counts.
    On a ball of radius R every node lies in the ball about the centre, so the whole ball
    has 2R (to the level factor and the grid); a slab or a rod has its own width
    everywhere, its ends included — unlike the distance transform itself, which falls to
    zero at the surface.  Each
    level's transform runs on the bounding box of the centres grown by f r, and a level
    with the same centres as the next one is skipped (the next reaches more, with a larger
    value).  Cost (``benchmarks/bench_thickness.py``): one distance transform per level
    kept, at most log(d_max) / log f of them (:func:`volseg.distance.distance_to_background`).
    """
    shape = np.asarray(shape, dtype=bool)
    factor = float(level_factor)
    if factor <= 1.0:
        raise ValueError("level_factor must be > 1")
    result = np.zeros(shape.shape)
    if not shape.any():
        return result
    # everything happens inside the shape's bounding box and one node round it (the outside there
    # is all the distance transform needs, and only nodes of the shape take values)
    where = np.nonzero(shape)
    crop = tuple(slice(max(int(i.min()) - 1, 0), min(int(i.max()) + 2, n)) for i, n in zip(where, shape.shape))
    shape = shape[crop]
    depth = distance_to_background(shape)
    radius = np.zeros(shape.shape)
    values = np.unique(depth[shape])  # the distances that occur (square roots of integers)
    r = 1.0
    top = float(values[-1])
    while r <= top:
        # a level whose centres are those of the next one is dominated by it (same centres grown
        # further, a larger value): skip it — this saves most of the small levels, whose
        # transforms span the whole shape
        nxt = r * factor
        if nxt <= top and values[np.searchsorted(values, r)] >= nxt:
            r = nxt
            continue
        centres = depth >= r
        idx = np.nonzero(centres)
        grow = factor * r
        pad = int(np.ceil(grow)) + 1
        lo = [max(int(i.min()) - pad, 0) for i in idx]
        hi = [min(int(i.max()) + pad + 1, n) for i, n in zip(idx, shape.shape)]
        box = tuple(slice(a, b) for a, b in zip(lo, hi))
        reached = (distance_to_background(~centres[box]) <= grow) & shape[box]
        radius[box][reached] = r  # levels rise, so the last level reaching a node is its largest
        r = nxt
    result[crop] = 2.0 * radius
    return result


def _cone_directions(normals: np.ndarray, rays: int, cone: float) -> np.ndarray:
    """(rays, n, 3) unit directions: −n, and rays − 1 evenly round a cone of half-angle ``cone`` about −n."""
    inward = -normals
    helper = np.where(np.abs(inward[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(inward, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(inward, u)
    dirs = [inward]
    for j in range(rays - 1):
        angle = 2.0 * np.pi * j / (rays - 1)
        d = inward + np.tan(cone) * (np.cos(angle) * u + np.sin(angle) * v)
        dirs.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    return np.stack(dirs)


def shape_diameter(
    solid: np.ndarray,
    mask: np.ndarray,
    normals: np.ndarray,
    rays: int = 7,
    cone: float = 0.5,
    step: float = 0.5,
) -> np.ndarray:
    """Shape diameter at the nodes of Ω: the median chord of the solid along a cone of inward rays.

    Parameters
    ----------
    solid : (nx, ny, nz) bool
        The solid the shell bounds (:func:`volseg.creases.solid_of_shell`).
    mask : (nx, ny, nz) bool
        Ω; the result has one value per node of it, in C order.
    normals : (n, 3) float
        Outward unit normals at the nodes of Ω (:func:`volseg.creases.solid_normals`).
    rays : int
        Rays per node: the inward normal and ``rays − 1`` evenly round a cone about it.
    cone : float
        Half-angle of the cone, radians (0.5 ≈ 29°).
    step : float
        March step along a ray, grid spacings.

    Returns
    -------
    (n,) float
        Grid spacings, at least 1.  A ray's chord runs from where it first enters the solid
        (a node of Ω's outer half starts outside it) to where it leaves; rays that meet no
        solid within the grid's diagonal do not count, and a node none of whose rays has a
        chord (or without a normal: a zero vector) gets the median of the others.

    Notes
    -----
    On a ball of radius R (spacings) the inward normal's chord is 2R − (a part of the
    shell's thickness) and a cone ray's 2R cos(cone) − …, so the median of seven is the
    cone rays' chord; on a cylinder of radius ρ about 2ρ for every ray that leaves through
    the side.  Only ratios matter to the segmentation (the channel is the standardised
    logarithm), so the value is not corrected to 2R.  A ray from a part the shell fills (no
    solid of its own) marches on across the gap to the next solid it meets; stopping it where
    it leaves the shape instead was measured on the benchmark (a throw-away script on the
    cached stages) and did no better (auto 1−RI 0.244 against 0.237).

    Cost: one nearest-node look-up per ray and sample, except that a ray skips the samples
    its clearance (the distance to the nearest node of the other kind, solid or not, less
    √3 for the two roundings) proves to be of its current kind — the chords are exactly
    those of the plain march (tested), and the march through a body or across a gap takes
    a few look-ups instead of one per half spacing: on the full Stanford Bunny (102,463
    nodes of Ω, 717,241 rays) 0.53 s (``benchmarks/bench_thickness.py``); the plain march
    took 8.1 s, and 17.2 s with ``scipy.ndimage.map_coordinates`` for the look-ups.
    """
    start = np.stack(np.nonzero(mask), axis=1).astype(np.float64)
    n = start.shape[0]
    normals = np.array(normals, dtype=np.float64)
    # a node where the smoothed indicator is flat has no normal (zero vector): no rays of its own
    no_normal = np.linalg.norm(normals, axis=1) < 0.5
    normals[no_normal] = (0.0, 0.0, 1.0)
    dirs = _cone_directions(normals, int(rays), float(cone)).reshape(-1, 3)
    origin = np.tile(start, (int(rays), 1))
    flat = np.ascontiguousarray(solid).ravel()
    shape = np.asarray(solid.shape, dtype=np.int64)
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    # distance from each node to the nearest node of the other kind (solid / not solid): every
    # sample point within that distance less √3 (two roundings to the nearest node) has the
    # same kind, so a ray may skip those samples — the result is that of the plain march
    clearance = np.where(solid, distance_to_background(solid),
                         distance_to_background(~solid)).ravel() - np.sqrt(3.0)
    n_rays = origin.shape[0]
    chord = np.full(n_rays, np.nan)
    entered_at = np.full(n_rays, np.nan)
    t = np.zeros(n_rays)
    active = np.arange(n_rays)
    t_max = float(np.linalg.norm(solid.shape))
    while active.size:
        ta = t[active]
        node = np.floor(origin[active] + ta[:, None] * dirs[active] + 0.5).astype(np.int64)  # the nearest node
        in_grid = np.all((node >= 0) & (node < shape), axis=1)
        flat_node = node[in_grid] @ strides
        now = np.zeros(active.size, dtype=bool)
        now[in_grid] = flat[flat_node]
        fresh = now & np.isnan(entered_at[active])
        entered_at[active[fresh]] = ta[fresh]
        entered = ~np.isnan(entered_at[active])
        left = ~now & entered
        chord[active[left]] = ta[left] - entered_at[active[left]]
        skip = np.zeros(active.size)
        skip[in_grid] = np.floor(np.maximum(clearance[flat_node], 0.0) / step) * step
        t[active] = ta + np.maximum(skip, step)
        # a ray past the grid's border never comes back (the grid is a box): it meets no solid
        done = left | (~in_grid & ~entered) | (t[active] > t_max)
        active = active[~done]
    per_ray = chord.reshape(int(rays), n)
    per_ray[:, no_normal] = np.nan
    found = np.isfinite(per_ray).any(axis=0)
    diameter = np.full(n, np.nan)
    if found.any():
        diameter[found] = np.nanmedian(per_ray[:, found], axis=0)
        diameter[~found] = np.median(diameter[found])
    else:  # no ray left the solid anywhere (cannot happen for a bounded solid): no information
        diameter[:] = 1.0
    return np.maximum(diameter, 1.0)


def smooth_on_graph(values: np.ndarray, graph: tuple[np.ndarray, np.ndarray], iterations: int) -> np.ndarray:
    """``iterations`` rounds of replacing each value by the mean of itself and its graph neighbours.

    ``graph`` lists every edge once or in both directions (``rows``, ``cols``); it is used
    symmetrically.  Each round spreads a value by one edge, so a change of thickness stays
    sharp to about √iterations edges.
    """
    rows, cols = graph
    rows, cols = np.concatenate([rows, cols]), np.concatenate([cols, rows])
    n = values.shape[0]
    degree = np.bincount(rows, minlength=n) + 1.0
    x = np.asarray(values, dtype=np.float64).copy()
    for _ in range(int(iterations)):
        x = (x + np.bincount(rows, weights=x[cols], minlength=n)) / degree
    return x


def thickness_channel(
    solid: np.ndarray | None,
    mask: np.ndarray,
    normals: np.ndarray | None,
    graph: tuple[np.ndarray, np.ndarray],
    smoothing: int = 20,
    measure: str = "local",
) -> tuple[np.ndarray, np.ndarray]:
    """The standardised log thickness at the nodes of Ω, and the thickness itself.

    Parameters
    ----------
    solid : (nx, ny, nz) bool or None
        The solid Ω encloses (:func:`volseg.creases.solid_of_shell`); None when it encloses
        nothing (only the ``"local"`` measure works then).
    mask : (nx, ny, nz) bool
        Ω.
    normals : (n, 3) float or None
        Outward normals at the nodes of Ω (only the ``"shape-diameter"`` measure uses them).
    graph : (rows, cols)
        Ω's grid graph, nodes in C order.
    smoothing : int
        Rounds of :func:`smooth_on_graph` of the logarithm.
    measure : {"local", "shape-diameter"}
        :func:`local_thickness` of :func:`filled_shape` at the nodes of Ω, or
        :func:`shape_diameter` of the solid.

    Returns
    -------
    channel : (n,) float
        ``(s − mean s) / std s`` with ``s`` = :func:`smooth_on_graph` of the log thickness
        (``smoothing`` rounds): zero mean, unit RMS, so its weight means the same on every
        shape.  The logarithm makes a change of thickness by a factor count alike on thick
        and thin shapes.  All zeros when the thickness is constant.
    diameter : (n,) float
        The thickness after the smoothing (exp s), grid spacings.
    """
    if measure == "local":
        raw = local_thickness(filled_shape(mask, solid))[mask]
    elif measure == "shape-diameter":
        if solid is None or normals is None:
            raise ValueError("the shape diameter needs the enclosed solid and its normals")
        raw = shape_diameter(solid, mask, normals)
    else:
        raise ValueError(f"unknown thickness measure {measure!r}")
    log_d = smooth_on_graph(np.log(raw), graph, smoothing)
    spread = float(log_d.std())
    channel = (log_d - log_d.mean()) / spread if spread > 1e-12 else np.zeros_like(log_d)
    return channel, np.exp(log_d)
