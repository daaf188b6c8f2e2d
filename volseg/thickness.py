"""How thick the shape is at every node of Ω: the shape diameter of the solid the shell bounds.

People cut shapes where the thickness changes — an arm is thinner than the body it joins, a
table leg thinner than the top — and leave a body of one thickness whole.  The eigenfunctions
of the operator know where a shape is narrow but vary smoothly along a thick body, so a
piecewise-constant fit of them alone cuts bodies in halves.  The shape diameter of Shapira,
Shamir and Cohen-Or (2008) measures the local thickness; as one more channel of the features
(``SegmentationParams.thickness_weight``) it makes a region of one thickness cheap to keep
whole and a cut at a change of thickness worth more.

* :func:`shape_diameter` — per node of Ω, the median length of the chords a cone of rays
  around the inward normal cuts from the solid (:func:`volseg.creases.solid_of_shell`,
  normals :func:`volseg.creases.solid_normals`), in grid spacings;
* :func:`smooth_on_graph` — repeated neighbour averaging on a graph (the grid graph of Ω),
  which removes the rays' noise without moving a change of thickness far;
* :func:`thickness_channel` — both, as the standardised logarithm the segmentation appends.

References
----------
Shapira, L., Shamir, A. and Cohen-Or, D. (2008) Consistent mesh partitioning and skeletonisation
using the shape diameter function.  The Visual Computer 24(4), 249–259.
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)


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
    from scipy import ndimage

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
    clearance = np.where(solid, ndimage.distance_transform_edt(solid),
                         ndimage.distance_transform_edt(~solid)).ravel() - np.sqrt(3.0)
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
    solid: np.ndarray,
    mask: np.ndarray,
    normals: np.ndarray,
    graph: tuple[np.ndarray, np.ndarray],
    smoothing: int = 10,
) -> tuple[np.ndarray, np.ndarray]:
    """The standardised log shape diameter at the nodes of Ω, and the diameter itself.

    Returns
    -------
    channel : (n,) float
        ``(s − mean s) / std s`` with ``s`` = :func:`smooth_on_graph` of log
        :func:`shape_diameter` (``smoothing`` rounds): zero mean, unit RMS, so its weight
        means the same on every shape.  The logarithm makes a change of thickness by a
        factor count alike on thick and thin shapes.  All zeros when the thickness is
        constant.
    diameter : (n,) float
        The shape diameter after the smoothing (exp s), grid spacings.
    """
    log_d = smooth_on_graph(np.log(shape_diameter(solid, mask, normals)), graph, smoothing)
    spread = float(log_d.std())
    channel = (log_d - log_d.mean()) / spread if spread > 1e-12 else np.zeros_like(log_d)
    return channel, np.exp(log_d)
