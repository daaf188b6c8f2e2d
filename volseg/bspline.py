"""Uniform cubic B-splines on the grid, and their values at Gauss points.

The B-spline of node ``j`` is ``B(x/h − j)`` with

    B(t) = (4 − 6t² + 3|t|³) / 6    for |t| < 1,
           (2 − |t|)³ / 6            for 1 ≤ |t| < 2,
           0                         otherwise,

support ``[j − 2, j + 2]`` (eq. 14).  On cell ``[i, i + 1]`` with local coordinate
``s ∈ [0, 1]`` exactly four are non-zero, those of nodes ``i − 1 … i + 2``; we call
them local functions ``a = 0 … 3``.  In 3-D a cell carries 4³ = 64 of them, ordered
C-style over ``(a_x, a_y, a_z)``.  This is also the B-spline of
``scipy.ndimage.spline_filter``, so an interpolating spline of node values uses the
same functions.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


def segments(s: np.ndarray) -> np.ndarray:
    """Values of the 4 local cubic B-splines at local coordinates ``s`` → (4, len(s))."""
    s = np.asarray(s, dtype=np.float64)
    s2, s3 = s * s, s * s * s
    return np.stack(
        [
            (1 - s) ** 3 / 6,
            (3 * s3 - 6 * s2 + 4) / 6,
            (-3 * s3 + 3 * s2 + 3 * s + 1) / 6,
            s3 / 6,
        ]
    )


def segment_derivatives(s: np.ndarray) -> np.ndarray:
    """d/ds of :func:`segments` → (4, len(s))."""
    s = np.asarray(s, dtype=np.float64)
    s2 = s * s
    return np.stack([-((1 - s) ** 2) / 2, (9 * s2 - 12 * s) / 6, (-9 * s2 + 6 * s + 3) / 6, s2 / 2])


#: value of B at the integer offsets −1, 0, 1 (what a coefficient contributes to a node)
NODE_STENCIL = np.array([1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0])


@lru_cache(maxsize=8)
def gauss_rule(n_gauss: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre points and weights on [0, 1] (the weights sum to 1)."""
    x, w = np.polynomial.legendre.leggauss(n_gauss)
    return 0.5 * (x + 1.0), 0.5 * w


def cell_tables(n_gauss: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss rule on the unit cell and the 64 local B-splines at its points.

    Returns
    -------
    weights : (Q,) float64
        Gauss weights on [0, 1]³ (sum 1), Q = n_gauss³, points C-ordered.
    values : (64, Q) float64
        B-spline values.
    gradients : (3, 64, Q) float64
        Derivatives in local coordinates (divide by h for physical ones).
    """
    s, w = gauss_rule(n_gauss)
    b = segments(s)  # (4, g)
    db = segment_derivatives(s)
    weights = np.einsum("i,j,k->ijk", w, w, w).ravel()
    values = np.einsum("ai,bj,ck->abcijk", b, b, b).reshape(64, -1)
    gx = np.einsum("ai,bj,ck->abcijk", db, b, b).reshape(64, -1)
    gy = np.einsum("ai,bj,ck->abcijk", b, db, b).reshape(64, -1)
    gz = np.einsum("ai,bj,ck->abcijk", b, b, db).reshape(64, -1)
    return weights, values, np.stack([gx, gy, gz])


def local_offsets() -> np.ndarray:
    """(64, 3) node offsets ``(−1 … 2)³`` of the local B-splines of a cell, C order."""
    r = np.arange(-1, 3)
    return np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)


def point_tables(local: np.ndarray) -> np.ndarray:
    """Values (N, 64) of a cell's 64 local B-splines at local coordinates (N, 3)."""
    bx, by, bz = (segments(local[:, d]) for d in range(3))  # (4, N) each
    return np.einsum("an,bn,cn->nabc", bx, by, bz).reshape(-1, 64)
