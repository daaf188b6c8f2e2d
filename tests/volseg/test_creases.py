"""volseg.creases: the solid a shell bounds, outward normals, crease capacities and conductivity;
and the crease conductivity in the eigen stage (``EigenParams.conductivity``)."""

from __future__ import annotations

import numpy as np
import pytest

from volseg import creases as C

#: Two unit balls at x = ±1.5, bar of radius 0.25 (fixture two_balls_shell): |x| of the junctions.
JUNCTION = 1.5 - np.sqrt(1 - 0.25**2)

#: Edges across a concave right angle (solid = {z < 0} ∪ {x < 0}), a convex one (∩) and a plane.
E = 0.1
CORNER_POINTS = np.array([[E, 0, 0], [0, 0, E], [-E, 0, 0], [0, 0, -E], [1, 0, 0], [1 + E, 0, 0]])
CORNER_NORMALS = np.array([[0, 0, 1], [1, 0, 0], [0, 0, 1], [1, 0, 0], [0, 0, 1], [0, 0, 1]], dtype=float)
CORNER_GRAPH = (np.array([0, 2, 4]), np.array([1, 3, 5]))


def test_crease_capacities_match_the_angular_distance():
    """Plane edge 1; across a concave right angle 1/(1 + 1/d̄); across a convex one 1/(1 + η/d̄), d̄ the mean."""
    e = 0.1
    points = np.array([[e, 0, 0], [0, 0, e],      # concave corner: solid = {z < 0} ∪ {x < 0}
                       [-e, 0, 0], [0, 0, -e],    # convex corner: solid = {z < 0} ∩ {x < 0}
                       [1, 0, 0], [1 + e, 0, 0]])  # a plane
    normals = np.array([[0, 0, 1], [1, 0, 0], [0, 0, 1], [1, 0, 0], [0, 0, 1], [0, 0, 1]], dtype=float)
    graph = (np.array([0, 2, 4]), np.array([1, 3, 5]))
    cap = C.crease_capacities(points, normals, graph, convex_weight=0.2)
    mean = (1.0 + 0.2 + 0.0) / 3
    np.testing.assert_allclose(cap, [1 / (1 + 1 / mean), 1 / (1 + 0.2 / mean), 1.0])
    np.testing.assert_allclose(C.crease_capacities(points[:, [2, 1, 0]], normals[:, [2, 1, 0]], graph, 0.2), cap)


def test_solid_of_a_closed_shell_and_none_for_an_open_one():
    n = 41
    x = (np.arange(n) - n // 2)[:, None, None]
    y, z = x.transpose(1, 0, 2), x.transpose(2, 1, 0)
    r = np.sqrt(x**2 + y**2 + z**2)
    shell = np.abs(r - 12) <= 1.5  # a sphere of radius 12 spacings, 3 thick
    solid = C.solid_of_shell(shell)
    assert solid is not None
    assert solid.sum() == pytest.approx(4 / 3 * np.pi * 12**3, rel=0.05)  # the inside and the shell's inner half
    assert not solid[r > 13.6].any() and solid[r < 10].all()
    open_shell = shell & (z < 8)  # a cap cut off: the outside floods in
    assert C.solid_of_shell(open_shell) is None


def _ball_grid(n: int = 41):
    x = (np.arange(n) - n // 2)[:, None, None]
    y, z = x.transpose(1, 0, 2), x.transpose(2, 1, 0)
    return x, y, z, np.sqrt(x**2 + y**2 + z**2)


def test_a_shell_with_a_hole_is_sealed_by_the_smallest_ball_that_does_not_pass_it():
    """A sphere's shell (radius 12 spacings, 3 thick) with a cap of opening radius ~6 cut off leaks: no
    solid of its own.  Balls of radius 2 and 3 pass the hole; the first radius that does not, 4 or 6, seals
    it, and the solid is the ball's, but for the part of the hole the ball still reaches into (its volume
    to 8 %, no node outside the sphere).  With the hole made too wide for the largest ball nothing is
    sealed."""
    x, y, z, r = _ball_grid()
    shell = np.abs(r - 12) <= 1.5
    holed = shell & (z < 10.5)  # the cap above z = 10.5: an opening of radius √(12² − 10.5²) ≈ 5.8
    assert C.solid_of_shell(holed) is None
    found = C.enclosed_solid(holed)
    assert found.sealed_radius in (4, 6) and found.solid is not None
    assert C.sealed_solid(holed, radii=(2, 3)) == (None, None)
    assert C.enclosed_solid(holed, seal=False) == C.Enclosure(None, 0.0)  # SegmentationParams.seal_leaks off
    assert found.solid.sum() == pytest.approx(4 / 3 * np.pi * 12**3, rel=0.08)
    assert not found.solid[r > 13.6].any() and found.solid[(r < 10) & (z < 6)].all()
    assert found.fraction == pytest.approx(np.count_nonzero(found.solid & ~holed) / holed.sum())
    x, y, z, r = _ball_grid(61)
    wide = (np.abs(r - 20) <= 1.5) & (z < 8)  # opening radius √(20² − 8²) ≈ 18.3: the largest ball, 12, passes
    assert C.enclosed_solid(wide) == C.Enclosure(None, 0.0)


def test_a_cavity_smaller_than_the_narrow_gaps_beside_it_is_not_sealed():
    """The second half of the rule: the inside must be at least SEAL_MIN_GAIN × the narrow gaps no ball
    enters either.  The holed sphere alone is sealed (an inside of about 4,900 nodes); beside two plates
    two spacings apart, whose gap (2,592 nodes) outweighs a quarter of that inside, it is not — at any
    radius; with the gain asked for lowered to 1 it is sealed again, at the radius of the sphere alone
    and with the same solid."""
    grid = np.zeros((41, 41, 100), dtype=bool)
    x, y, z, r = _ball_grid()
    grid[:, :, :41] = (np.abs(r - 12) <= 1.5) & (z < 10.5)
    alone, radius = C.sealed_solid(grid)
    assert alone is not None and radius in (4, 6)
    for k in range(2):  # plates at z = 50 and 53: a gap of two layers between them
        grid[2:40, 2:40, 50 + 3 * k] = True
    assert C.sealed_solid(grid) == (None, None)
    beside, again = C.sealed_solid(grid, min_gain=1.0)
    assert again == radius and np.array_equal(beside[:, :, :41], alone[:, :, :41])


def test_a_closed_shell_is_its_own_solid_and_thin_walls_are_not_sealed():
    """A closed shell's solid is solid_of_shell's, not sealed.  A bowl (a hemisphere's shell) and two plates
    two spacings apart (a thin wall's two sides) are not sealed: a ball from outside reaches into the
    bowl at every radius, and the plates' gap is narrower than every ball but no cavity."""
    x, y, z, r = _ball_grid()
    shell = np.abs(r - 12) <= 1.5
    found = C.enclosed_solid(shell)
    assert found.sealed_radius is None and np.array_equal(found.solid, C.solid_of_shell(shell))
    assert found.fraction > C.SMALL_ENCLOSURE
    bowl = shell & (z < 0)
    assert C.enclosed_solid(bowl) == C.Enclosure(None, 0.0)
    plates = np.zeros((40, 40, 40), dtype=bool)
    plates[5:35, 5:35, 18] = plates[5:35, 5:35, 21] = True
    assert C.enclosed_solid(plates) == C.Enclosure(None, 0.0)


def test_outward_normals_point_away_from_the_balls(two_balls_shell):
    pts, dens, grid, mask = two_balls_shell
    solid = C.solid_of_shell(mask)
    assert solid is not None
    normals = C.outward_normals(pts, grid, solid)
    on_ball = np.abs(pts[:, 0]) > 1.2  # away from the bar
    centre = np.where(pts[:, 0:1] > 0, [[1.5, 0, 0]], [[-1.5, 0, 0]])
    radial = (pts - centre) / np.linalg.norm(pts - centre, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", normals, radial)[on_ball]
    assert np.mean(cos > 0.9) > 0.97


def test_solid_normals_at_the_nodes_point_away_from_the_balls(two_balls_shell):
    _, _, grid, mask = two_balls_shell
    normals = C.solid_normals(C.solid_of_shell(mask), mask)
    nodes = grid.node_coordinates(np.flatnonzero(mask.ravel()))
    assert normals.shape == nodes.shape
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    on_ball = np.abs(nodes[:, 0]) > 1.2
    centre = np.where(nodes[:, 0:1] > 0, [[1.5, 0, 0]], [[-1.5, 0, 0]])
    radial = (nodes - centre) / np.linalg.norm(nodes - centre, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", normals, radial)[on_ball]
    assert np.mean(cos > 0.9) > 0.97


def test_crease_conductivity_by_the_sharpest_edge():
    kappa = C.crease_conductivity(CORNER_POINTS, CORNER_NORMALS, CORNER_GRAPH, scale=0.05, floor=0.02)
    np.testing.assert_allclose(kappa, [1 / 21, 1 / 21, 1 / 5, 1 / 5, 1, 1])  # d = 1, 0.2 (η), 0
    floored = C.crease_conductivity(CORNER_POINTS, CORNER_NORMALS, CORNER_GRAPH, scale=0.05, floor=0.1)
    np.testing.assert_allclose(floored, [0.1, 0.1, 1 / 5, 1 / 5, 1, 1])


def test_a_constant_conductivity_scales_the_stiffness_only(two_balls_shell):
    from volseg.fem import assemble
    from volseg.params import EigenParams

    _, dens, grid, _ = two_balls_shell
    plain = assemble(dens.phi, grid, EigenParams())
    half = assemble(dens.phi, grid, EigenParams(), conductivity=lambda x: np.full(len(x), 0.5))
    assert abs(half.stiffness - 0.5 * plain.stiffness).max() <= 1e-12 * abs(plain.stiffness).max()
    assert abs(half.mass - plain.mass).max() == 0


def test_crease_conductivity_decouples_the_balls(two_balls_shell):
    """Low κ at the junctions: λ1 drops and mode 1 is flatter on each ball (closer to ±const)."""
    from volseg.params import EigenParams
    from volseg.pipeline import compute_eigen

    pts, dens, _, _ = two_balls_shell
    plain = compute_eigen(dens, EigenParams(k=4))
    crease = compute_eigen(dens, EigenParams(k=4, conductivity="crease"))
    assert crease.stats["conductivity"] == "crease" and 0 < crease.stats["conductivity_points_below_half"] < 0.2
    assert "conductivity" not in plain.stats
    assert crease.eigenvalues[1] < 0.6 * plain.eigenvalues[1]

    def spread_on_balls(eig):
        f = eig.point_values[:, 1]
        on = [np.abs(pts[:, 0] - c) < 0.9 for c in (-1.5, 1.5)]
        jump = abs(f[on[0]].mean() - f[on[1]].mean())
        return max(f[o].std() for o in on) / jump

    assert spread_on_balls(crease) < 0.6 * spread_on_balls(plain)


def test_crease_conductivity_skips_an_open_shell():
    from volseg.params import EigenParams
    from volseg.pipeline import compute_density, compute_eigen

    from volseg import shapes

    sphere = shapes.sphere(3000, seed=2)
    dens = compute_density(sphere[sphere[:, 2] > 0])  # a hemisphere: the inside is open below
    plain = compute_eigen(dens, EigenParams(k=4))
    crease = compute_eigen(dens, EigenParams(k=4, conductivity="crease"))
    assert crease.stats["conductivity"].startswith("none")
    np.testing.assert_allclose(crease.eigenvalues, plain.eigenvalues, rtol=1e-8, atol=1e-12)
