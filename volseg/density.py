"""The Gaussian density φ of the points on a rectilinear grid (paper §3.1, eq. 6).

``φ(x) = Σ_i exp(−b (‖x − x_i‖² − r_i²))`` and the shape is ``Ω = {φ ≥ 1}``.

Blobbyness
    ``b = κ² b0`` with ``κ = d_atoms / r̄`` (r̄ = mean radius): the protein model's
    ``b0`` is rescaled so that the mean radius of the points plays the part of the
    mean neighbour distance ``d_atoms`` of atoms.  Only the dimensionless product
    ``b r̄² = b0 d_atoms²`` matters; with the defaults it is 1.55.  ``b`` may be
    given directly instead.

Grid
    The grid is centred on the centre of the points' bounding box and padded by the
    Gaussian cut-off radius plus three cells, so φ < 1 on the three outer layers of
    nodes (room for the B-spline supports and the one-ring of ∂Ω).  Centring makes
    the grid move with the points: translating the cloud, or rotating it by a
    symmetry of the grid, maps grid nodes onto grid nodes, and scaling the cloud
    scales the grid (default spacing ``h = spacing_factor · r̄``).

Evaluation
    A Gaussian factorises over the axes, so each point adds an outer product of three
    1-D vectors to a box of nodes around it — the box where its term exceeds
    ``cutoff`` — accumulated with ``numpy.bincount``.  No Python loop over points.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from .errors import LimitExceeded, NumericalError
from .grid import Grid
from .params import DensityParams, GridParams

log = logging.getLogger(__name__)

#: Empty layers of nodes kept around Ω: two for the cubic B-spline supports, one
#: for the one-ring of ∂Ω used by the segmentation's boundary condition.
MARGIN_CELLS = 3
_CHUNK_ENTRIES = 16_000_000


def blobbyness(radii: np.ndarray, params: DensityParams) -> float:
    """b of eq. 6: ``params.b`` if given, else ``(d_atoms / r̄)² b0``."""
    if params.b is not None:
        return float(params.b)
    kappa = params.d_atoms / float(np.mean(radii))
    return kappa * kappa * params.b0


def cutoff_radius(radii: np.ndarray, b: float, cutoff: float) -> np.ndarray:
    """Distance beyond which point i's Gaussian is below ``cutoff``."""
    return np.sqrt(radii**2 + math.log(1.0 / cutoff) / b)


def grid_layout(extent: np.ndarray, mean_radius: float, params: GridParams) -> tuple[float, np.ndarray]:
    """Spacing h and shape (as floats, may be huge or inf) of the grid over a padded box.

    ``extent`` is the size of the bounding box of the points plus the Gaussian cut-off
    radius on every side; the grid adds :data:`MARGIN_CELLS` on each side.  Shared with
    the service's up-front estimate (``service.limits``), which must not overflow on
    absurd input, hence floats.
    """
    extent = np.asarray(extent, dtype=np.float64)
    if params.spacing is not None:
        h = float(params.spacing)
    elif params.resolution is not None:
        h = float(extent.max()) / params.resolution
    else:
        h = params.spacing_factor * float(mean_radius)
    with np.errstate(all="ignore"):
        shape = np.ceil(extent / h) + 2 * MARGIN_CELLS + 1
    return h, shape


def make_grid(points: np.ndarray, radii: np.ndarray, b: float, density: DensityParams, params: GridParams) -> Grid:
    """The grid for ``points`` (see module doc); raises LimitExceeded if too large."""
    pad = float(cutoff_radius(radii, b, density.cutoff).max())
    extent = points.max(axis=0) - points.min(axis=0) + 2 * pad
    h, shape_f = grid_layout(extent, float(np.mean(radii)), params)
    n_nodes = float(np.prod(shape_f))
    if not np.isfinite(n_nodes) or n_nodes > params.max_nodes:
        raise LimitExceeded(
            f"the grid would have {n_nodes:,.0f} nodes ({shape_f[0]:.0f}x{shape_f[1]:.0f}x{shape_f[2]:.0f}, "
            f"spacing {h:.4g}); the limit is {params.max_nodes:,} — use a coarser spacing or resolution",
            where="grid",
        )
    shape = tuple(int(v) for v in shape_f)
    n_nodes = int(np.prod(np.asarray(shape, dtype=np.float64)))
    if n_nodes > params.max_nodes:
        raise LimitExceeded(
            f"the grid would have {n_nodes:,} nodes ({shape[0]}x{shape[1]}x{shape[2]}, spacing {h:.4g}); "
            f"the limit is {params.max_nodes:,} — use a coarser spacing or resolution",
            where="grid",
        )
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    origin = centre - 0.5 * h * (np.asarray(shape) - 1)
    return Grid(tuple(float(v) for v in origin), h, shape)


def evaluate_density(points: np.ndarray, radii: np.ndarray, b: float, grid: Grid, cutoff: float) -> np.ndarray:
    """φ (eq. 6) at every node of ``grid``, each Gaussian truncated at ``cutoff``.

    Returns
    -------
    phi : grid.shape float64
    """
    h = grid.spacing
    origin = np.asarray(grid.origin)
    shape = np.asarray(grid.shape)
    reach = cutoff_radius(radii, b, cutoff)
    # node box [lo, lo + m) per point and axis; one common m keeps it vectorised
    lo = np.ceil((points - reach[:, None] - origin) / h).astype(np.int64)
    hi = np.floor((points + reach[:, None] - origin) / h).astype(np.int64)
    lo = np.clip(lo, 0, shape - 1)
    hi = np.clip(hi, 0, shape - 1)
    m = int((hi - lo).max()) + 1
    offsets = np.arange(m)
    flat_phi = np.zeros(grid.n_nodes, dtype=np.float64)
    chunk = max(1, _CHUNK_ENTRIES // m**3)
    log2_peak = b * radii**2
    for start in range(0, points.shape[0], chunk):
        sl = slice(start, start + chunk)
        idx = lo[sl, :, None] + offsets  # (c, 3, m) node indices per axis
        inside = idx <= hi[sl, :, None]
        coord = origin[None, :, None] + h * idx
        e = np.where(inside, np.exp(-b * (coord - points[sl, :, None]) ** 2), 0.0)
        e[:, 0, :] *= np.exp(log2_peak[sl])[:, None]
        vals = e[:, 0, :, None, None] * e[:, 1, None, :, None] * e[:, 2, None, None, :]
        idx = np.minimum(idx, (shape - 1)[None, :, None])
        flat = (idx[:, 0, :, None, None] * shape[1] + idx[:, 1, None, :, None]) * shape[2] + idx[:, 2, None, None, :]
        flat_phi += np.bincount(flat.ravel(), weights=vals.ravel(), minlength=grid.n_nodes)
    phi = flat_phi.reshape(grid.shape)
    phi[phi < cutoff] = 0.0
    return phi


def density_grid(
    points: np.ndarray, radii: np.ndarray, density: DensityParams = DensityParams(), grid: GridParams = GridParams()
) -> tuple[float, Grid, np.ndarray]:
    """Blobbyness, grid and φ on it.

    Parameters
    ----------
    points : (N, 3) float64
        Distinct points.
    radii : (N,) float64
        Their radii (:func:`volseg.radii.point_radii`).

    Returns
    -------
    b : float
    grid : Grid
    phi : grid.shape float64
        φ at the grid nodes; Ω's nodes are ``phi >= 1``.
    """
    b = blobbyness(radii, density)
    g = make_grid(points, radii, b, density, grid)
    phi = evaluate_density(points, radii, b, g, density.cutoff)
    n_omega = int(np.count_nonzero(phi >= 1.0))
    if n_omega == 0:
        raise NumericalError("Ω = {φ ≥ 1} contains no grid node: the grid is too coarse for this b", where="grid")
    log.info("density: b=%.4g h=%.4g grid=%s, %d nodes in Ω", b, g.spacing, g.shape, n_omega)
    return b, g, phi
