"""volseg.thickness: the shape diameter of the solid a shell bounds, its smoothing and the channel the
recursive splits append to the eigenfunctions."""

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


def test_thickness_channel_is_standardised_and_low_on_the_thin_part():
    mask = sphere_shell(-14, 12) | sphere_shell(16, 6)
    solid, normals = _solid_and_normals(mask)
    channel, diameter = T.thickness_channel(solid, mask, normals, grid_graph(mask), smoothing=10)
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
