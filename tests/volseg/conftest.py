"""Fixtures shared by the core's test modules."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def two_balls_shell():
    """Two unit balls at x = ±1.5 joined by a bar of radius 0.25 (concave creases at |x| = 1.5 − √(1 − 0.25²)).

    Returns the points, their density stage, its grid and Ω (φ ≥ 1) on the grid.
    """
    from volseg import shapes
    from volseg.pipeline import compute_density

    pts = shapes.balls_in_a_row(n=2400, count=2, seed=3)
    dens = compute_density(pts)
    return pts, dens, dens.grid, np.asarray(dens.phi) >= 1.0
