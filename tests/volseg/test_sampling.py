"""Points on a mesh's faces where its vertices leave gaps (volseg.sampling)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from volseg.sampling import MIN_SURFACE_POINTS, fan_polygons, fan_triangles, surface_gap_samples


def _box(extents=(2.0, 1.0, 1.0)) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents)


def _distance_to_box_surface(points: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Distance of points inside or on an axis-aligned box (centred at 0) to its surface."""
    return np.min(half - np.abs(points), axis=1)


def test_a_box_of_eight_vertices_gets_its_faces_sampled_evenly():
    box = _box()
    half = np.array([1.0, 0.5, 0.5])
    s = surface_gap_samples(box.vertices, box.faces)
    area = 2 * (2 * 1 + 2 * 1 + 1 * 1)  # 10
    assert s.area == pytest.approx(area)
    # 8 vertices 1 apart: the spacing is the one that gives the surface MIN_SURFACE_POINTS candidates
    assert s.spacing == pytest.approx(np.sqrt(area / MIN_SURFACE_POINTS))
    assert s.candidates in (MIN_SURFACE_POINTS - 1, MIN_SURFACE_POINTS)  # floor(area / s²), rounding
    assert s.gap_share > 0.95 and s.points.shape[0] == pytest.approx(s.gap_share * s.candidates)
    # every point on the box's surface, none within 1.5 spacings of a corner
    np.testing.assert_allclose(_distance_to_box_surface(s.points, half), 0.0, atol=1e-12)
    d, nearest = cKDTree(box.vertices).query(s.points)
    assert d.min() > 1.5 * s.spacing
    np.testing.assert_array_equal(s.nearest_vertex, nearest)
    # the faces' shares follow their areas (2 × 1 faces hold twice what the 1 × 1 ones do)
    on_end = np.isclose(np.abs(s.points[:, 0]), 1.0)  # the two 1 × 1 faces
    assert on_end.mean() == pytest.approx(2 / area, abs=0.02)
    # more even than random points: fewer near-duplicates and no wide holes (uniform random points
    # on this box: 1st percentile of the nearest-neighbour distance 0.06 s, largest 1.6 s)
    nn, _ = cKDTree(s.points).query(s.points, k=2)
    assert np.percentile(nn[:, 1], 1) > 0.15 * s.spacing and nn[:, 1].max() < 1.25 * s.spacing


def test_an_evenly_meshed_sphere_gets_nothing():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    s = surface_gap_samples(sphere.vertices, sphere.faces)
    assert s.points.shape == (0, 3) and s.gap_share == 0.0 and s.candidates > 0


def test_a_cylinder_of_two_rings_gets_covered():
    """A CAD cylinder: 32 vertices on each rim and long slivers between; after the samples every
    point of its surface is near a point of the cloud, before them the middle is far from all."""
    cylinder = trimesh.creation.cylinder(radius=0.2, height=3.0, sections=32)
    s = surface_gap_samples(cylinder.vertices, cylinder.faces)
    assert s.gap_share > 0.9
    surface, _ = trimesh.sample.sample_surface_even(cylinder, 4000, seed=1)
    before, _ = cKDTree(cylinder.vertices).query(surface)
    after, _ = cKDTree(np.vstack([cylinder.vertices, s.points])).query(surface)
    assert before.max() > 1.0  # half the height from the rims
    assert after.max() < 2.5 * s.spacing  # the samples start 1.5 s from a vertex
    # on the side wall (radius 0.2) and the caps (|z| = 1.5), nowhere else
    radius = np.hypot(s.points[:, 0], s.points[:, 1])
    assert np.all(np.isclose(radius, 0.2, atol=1e-3) | (np.isclose(np.abs(s.points[:, 2]), 1.5) & (radius <= 0.2)))


def test_the_samples_are_the_same_on_every_call_and_stay_within_the_budget():
    box = _box()
    first = surface_gap_samples(box.vertices, box.faces)
    again = surface_gap_samples(box.vertices.copy(), box.faces.copy())
    np.testing.assert_array_equal(first.points, again.points)
    small = surface_gap_samples(box.vertices, box.faces, max_samples=100)
    assert small.candidates <= 100 and small.points.shape[0] <= 100
    assert small.spacing == pytest.approx(np.sqrt(10 / 100))
    none = surface_gap_samples(box.vertices, box.faces, max_samples=0)
    assert none.points.shape == (0, 3) and none.candidates == 0


def test_a_few_wide_triangles_among_fine_ones_are_not_reason_enough():
    """Less than half the surface a gap: nothing is added, the share is reported."""
    sphere = trimesh.creation.icosphere(subdivisions=4)
    coarse = trimesh.creation.icosphere(subdivisions=1)
    coarse.apply_translation((3.0, 0.0, 0.0))  # a coarse ball beside a fine one: 4 % of the area
    mesh = trimesh.util.concatenate([sphere, coarse])
    s = surface_gap_samples(mesh.vertices, mesh.faces)
    assert 0.0 < s.gap_share < 0.5 and s.points.shape[0] == 0
    assert surface_gap_samples(mesh.vertices, mesh.faces, min_gap_share=0.0).points.shape[0] > 0


def test_degenerate_input_gives_nothing():
    flat = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])  # a triangle of zero area
    assert surface_gap_samples(flat, np.array([[0, 1, 2]])).points.shape == (0, 3)
    assert surface_gap_samples(flat, np.empty((0, 3), dtype=int)).points.shape == (0, 3)
    assert surface_gap_samples(flat[:1], np.array([[0, 0, 0]])).points.shape == (0, 3)


def test_fan_polygons_of_mixed_sizes_is_the_fan_of_each_polygon():
    rng = np.random.default_rng(3)
    polygons = [rng.integers(0, 100, size=k) for k in [3, 0, 5, 1, 4, 2, 7, 3]]
    hand = [[p[0], p[j], p[j + 1]] for p in polygons for j in range(1, len(p) - 1)]
    np.testing.assert_array_equal(fan_polygons(np.concatenate(polygons), [len(p) for p in polygons]), hand)
    np.testing.assert_array_equal(fan_triangles(polygons), hand)
    assert fan_polygons(np.empty(0, dtype=int), []).shape == (0, 3)
    assert fan_triangles([]).shape == (0, 3)


def test_fan_triangles():
    np.testing.assert_array_equal(fan_triangles([np.array([0, 1, 2, 3]), np.array([4, 5, 6])]),
                                  [[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    assert fan_triangles([np.array([0, 1])]).shape == (0, 3)
    np.testing.assert_array_equal(fan_triangles(np.array([[0, 1, 2]])), [[0, 1, 2]])
    # polygons of one size as an array: each polygon's fan in a row, as the list gives it
    pentagons = np.random.default_rng(3).integers(0, 100, (50, 5))
    np.testing.assert_array_equal(fan_triangles(pentagons), fan_triangles(list(pentagons)))
    np.testing.assert_array_equal(fan_triangles(np.array([[0, 1, 2, 3]])), [[0, 1, 2], [0, 2, 3]])
    assert fan_triangles(np.empty((4, 2), dtype=int)).shape == (0, 3)


def test_of_the_psb_meshes_only_the_sparsely_meshed_four_get_samples(shared_data):
    """The shares docs/evaluation.md and the sampler's docstring give: the Bearings 342 and 353, the
    Octopus 125 and the Fourleg 398 at least half a gap, every other model at most 0.4."""
    import csv

    from volseg.mesh import read_off_mesh

    psb = shared_data / "psb"
    with open(psb / "models.csv", newline="") as fh:
        ids = [row["model_id"] for row in csv.DictReader(fh)]
    shares = {}
    for model in ids:
        mesh = read_off_mesh(psb / "off" / f"{model}.off")
        shares[model] = surface_gap_samples(mesh.vertices, mesh.faces).gap_share
    assert {m for m, share in shares.items() if share >= 0.5} == {"125", "342", "353", "398"}
    assert max(share for m, share in shares.items() if m not in {"125", "342", "353", "398"}) < 0.4
    assert shares["342"] == pytest.approx(0.72, abs=0.01) and shares["353"] == pytest.approx(0.80, abs=0.01)
