"""volseg.thickness: the local thickness of the filled shape, the shape diameter of the solid a shell
bounds, their smoothing and the channel the recursive splits append to the eigenfunctions."""

from __future__ import annotations

import numpy as np
import pytest

from volseg import creases as C
from volseg import thickness as T
from volseg.segment import grid_graph

N = 61
_x = (np.arange(N) - N // 2)[:, None, None].astype(float)
_y, _z = _x.transpose(1, 0, 2), _x.transpose(2, 1, 0)


def sphere_shell(cx: float, radius: float) -> np.ndarray:
    """Nodes within 1.5 spacings of a sphere of ``radius`` spacings centred at (cx, 0, 0)."""
    r = np.sqrt((_x - cx) ** 2 + _y**2 + _z**2)
    return np.abs(r - radius) <= 1.5


def _solid_and_normals(mask):
    solid = C.solid_of_shell(mask)
    assert solid is not None
    return solid, C.solid_normals(solid, mask)


@pytest.mark.parametrize("rays, cone", [(1, 0.0), (7, 0.3), (7, 0.5)])
def test_shape_diameter_of_a_ball_is_its_chord(rays, cone):
    """Radius 12: the inward normal's chord is 2R = 24, a ray at angle α to it 2R cos α (the median of seven)."""
    mask = sphere_shell(0, 12)
    solid, normals = _solid_and_normals(mask)
    d = T.shape_diameter(solid, mask, normals, rays=rays, cone=cone)
    assert d.shape == (int(mask.sum()),)
    expected = 24 * np.cos(cone)
    assert abs(np.median(d) - expected) <= 1.0, (np.median(d), expected)  # grid and march step: ≤ 1 spacing
    assert np.percentile(d, 95) - np.percentile(d, 5) <= 2.0  # the same everywhere on the ball


def test_shape_diameter_tells_a_ball_from_one_half_its_size():
    mask = sphere_shell(-14, 12) | sphere_shell(16, 6)
    solid, normals = _solid_and_normals(mask)
    d = T.shape_diameter(solid, mask, normals)
    big = np.stack(np.nonzero(mask), axis=1)[:, 0] < N // 2 + 2  # x < 2: the ball of radius 12
    assert np.median(d[big]) / np.median(d[~big]) == pytest.approx(2.0, rel=0.08)


def test_nodes_without_a_normal_take_the_median():
    mask = sphere_shell(0, 12)
    solid, normals = _solid_and_normals(mask)
    normals[:10] = 0.0  # a flat indicator: no normal
    d = T.shape_diameter(solid, mask, normals)
    assert np.all(np.isfinite(d)) and np.all(d[:10] == np.median(d[10:]))


def test_smooth_on_graph_averages_each_node_with_its_neighbours():
    graph = (np.array([0, 1]), np.array([1, 2]))  # the path 0 – 1 – 2, each edge once
    once = T.smooth_on_graph(np.array([0.0, 3.0, 6.0]), graph, 1)
    np.testing.assert_allclose(once, [1.5, 3.0, 4.5])  # (0+3)/2, (0+3+6)/3, (3+6)/2
    twice = T.smooth_on_graph(np.array([0.0, 3.0, 6.0]), graph, 2)
    np.testing.assert_allclose(twice, [2.25, 3.0, 3.75])
    np.testing.assert_allclose(T.smooth_on_graph(np.full(3, 7.0), graph, 5), 7.0)  # constants stay
    np.testing.assert_allclose(T.smooth_on_graph(np.array([1.0, 2.0, 4.0]), graph, 0), [1, 2, 4])


def _ball(radius: float, cx: float = 0.0) -> np.ndarray:
    return np.sqrt((_x - cx) ** 2 + _y**2 + _z**2) <= radius


@pytest.mark.parametrize("radius", [4.0, 10.0, 20.0])
def test_local_thickness_of_a_ball_is_its_diameter_everywhere(radius):
    """Every node of a ball lies in the ball about its centre: 2R at the centre and at the surface alike."""
    ball = _ball(radius)
    t = T.local_thickness(ball, level_factor=1.05)
    inside = t[ball]
    # the centre's distance to the nearest node outside is R to R + 1; levels round down by ≤ 5 %
    assert inside.min() >= 2 * radius / 1.05 and inside.max() <= 2 * (radius + 1)
    assert inside.max() - inside.min() < 1e-12  # one value on the whole ball
    assert np.all(t[~ball] == 0)


def test_local_thickness_of_a_slab_is_its_width_up_to_its_faces():
    """A slab 9 nodes thick: the distance transform is 1 on its faces, the local thickness 9 + 1 throughout."""
    slab = np.abs(_z) <= 4
    edt_faces = 1.0
    t = T.local_thickness(slab, level_factor=1.02)
    assert t[slab].min() >= 10 / 1.02 and t[slab].max() <= 10.0
    faces = slab & (np.abs(_z) == 4)
    assert np.all(t[faces] >= 10 / 1.02) and edt_faces < t[faces].min()


def test_local_thickness_matches_the_definition_by_brute_force():
    """Random union of balls: 2 max{level r : some c with d(c) ≥ r has |x − c| ≤ 1.1 r}, with a k-d tree."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(7)
    n = 26
    g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), axis=-1).reshape(-1, 3).astype(float)
    shape = np.zeros(n**3, dtype=bool)
    for _ in range(6):
        c, r = rng.uniform(5, n - 5, 3), rng.uniform(2, 6)
        shape |= np.linalg.norm(g - c, axis=1) <= r
    outside = g[~shape]
    depth = np.zeros(n**3)
    depth[shape] = cKDTree(outside).query(g[shape])[0]  # distance to the nearest node outside
    expected = np.zeros(n**3)
    r = 1.0
    while r <= depth.max():
        centres = g[depth >= r]
        reached = shape & (cKDTree(centres).query(g)[0] <= 1.1 * r)
        expected[reached] = 2 * r
        r *= 1.1
    got = T.local_thickness(shape.reshape(n, n, n), level_factor=1.1).ravel()
    np.testing.assert_array_equal(got, expected)


def test_local_thickness_rejects_a_level_factor_of_one():
    with pytest.raises(ValueError):
        T.local_thickness(_ball(3.0), level_factor=1.0)


def test_local_channel_needs_no_enclosed_solid_and_is_low_on_the_thin_part():
    """Ω alone (an open shape: a thick ball and a thin one, nothing enclosed): the thin ball is thin."""
    mask = _ball(12, -14) | _ball(6, 16)
    assert C.solid_of_shell(mask) is None
    channel, diameter = T.thickness_channel(None, mask, None, grid_graph(mask), smoothing=5)
    big = np.stack(np.nonzero(mask), axis=1)[:, 0] < N // 2 + 2
    assert channel[big].min() > 0 > channel[~big].max()
    assert np.median(diameter[big]) / np.median(diameter[~big]) == pytest.approx(2.0, rel=0.08)
    with pytest.raises(ValueError):
        T.thickness_channel(None, mask, None, grid_graph(mask), measure="shape-diameter")


def test_local_channel_of_shells_measures_the_filled_balls():
    """Shells 3 spacings thick round balls of 12 and 6: the filled balls have radii about 13.5 and 7.5."""
    mask = sphere_shell(-14, 12) | sphere_shell(16, 6)
    solid = C.solid_of_shell(mask)
    channel, diameter = T.thickness_channel(solid, mask, None, grid_graph(mask), smoothing=10)
    big = np.stack(np.nonzero(mask), axis=1)[:, 0] < N // 2 + 2
    assert channel[big].min() > 0 > channel[~big].max()
    assert np.median(diameter[big]) / np.median(diameter[~big]) == pytest.approx(13.5 / 7.5, rel=0.08)


def test_thickness_channel_is_standardised_and_low_on_the_thin_part():
    mask = sphere_shell(-14, 12) | sphere_shell(16, 6)
    solid, normals = _solid_and_normals(mask)
    channel, diameter = T.thickness_channel(solid, mask, normals, grid_graph(mask), smoothing=10,
                                            measure="shape-diameter")
    assert channel.mean() == pytest.approx(0.0, abs=1e-12) and channel.std() == pytest.approx(1.0)
    big = np.stack(np.nonzero(mask), axis=1)[:, 0] < N // 2 + 2
    # two values, log 2 apart: the standardised channel is +a on one ball and −b on the other
    assert channel[big].min() > 0 > channel[~big].max()
    assert np.median(diameter[big]) / np.median(diameter[~big]) == pytest.approx(2.0, rel=0.08)


def _plain_march(solid, start, direction, step=0.5):
    """One ray, sample by sample: the chord from where it first enters the solid to where it leaves."""
    entered = None
    t_max = float(np.linalg.norm(solid.shape))
    t = 0.0
    while t <= t_max:
        node = np.floor(start + t * direction + 0.5).astype(int)
        if np.any(node < 0) or np.any(node >= solid.shape):
            return None if entered is None else t - entered
        inside = bool(solid[tuple(node)])
        if inside and entered is None:
            entered = t
        elif not inside and entered is not None:
            return t - entered
        t += step
    return None


def test_skipping_by_the_clearance_gives_the_plain_march():
    """The skips over samples of one kind change nothing: every ray's chord against a plain march."""
    mask = sphere_shell(-14, 12) | sphere_shell(16, 6)
    solid, normals = _solid_and_normals(mask)
    nodes = np.stack(np.nonzero(mask), axis=1).astype(float)
    pick = np.random.default_rng(0).choice(len(nodes), 60, replace=False)
    for rays, cone in ((1, 0.0), (7, 0.5)):
        d = T.shape_diameter(solid, mask, normals, rays=rays, cone=cone)
        dirs = T._cone_directions(normals, rays, cone)
        for i in pick:
            chords = [c for c in (_plain_march(solid, nodes[i], dirs[r, i]) for r in range(rays)) if c is not None]
            assert d[i] == max(np.median(chords), 1.0)
