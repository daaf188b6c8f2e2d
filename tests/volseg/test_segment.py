"""Tests of the segmentation stage (volseg.segment): Algorithms 1 and 2 of Li et al. 2019.

Most tests run on synthetic grids: Ω is a shell |sdf| ≤ t around an analytic surface
(a dumbbell, four balls in a row, a sphere), φ = 1 + (t − |sdf|)/t has its level set 1
on ∂Ω and grows into Ω, and the features are analytic functions that behave like the
first eigenfunctions.  The full-pipeline tests at the end run only when the eigen stage
(volseg.fem, volseg.eigen) is importable and works.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from volseg import segment as S
from volseg.segment import graphs, hierarchy, parts, split_bregman, stage
from volseg.errors import InputError
from volseg.grid import Grid
from volseg.params import SegmentationParams
from volseg.pipeline import DensityResult, EigenResult, SegmentationResult

# --------------------------------------------------------------------------- synthetic shapes


def _chain_sdf(x: np.ndarray, count: int, radius=1.0, gap=1.0, neck=0.25) -> np.ndarray:
    """Signed distance (exact outside the union up to the min) of ``count`` balls on x joined by a bar."""
    step = 2 * radius + gap
    first = -0.5 * step * (count - 1)
    d = None
    for j in range(count):
        e = np.linalg.norm(x - np.array([first + j * step, 0.0, 0.0]), axis=-1) - radius
        d = e if d is None else np.minimum(d, e)
    q = np.abs(x[..., 0]) + first  # half length of the bar is -first
    r = np.hypot(x[..., 1], x[..., 2]) - neck
    bar = np.hypot(np.maximum(q, 0), np.maximum(r, 0)) + np.minimum(np.maximum(q, r), 0)
    return np.minimum(d, bar)


def _grid_for(half_extent, h, offset=(0.0137, 0.0071, 0.0043)):
    axes = [np.arange(-e, e + h, h) + o for e, o in zip(half_extent, offset)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    origin = tuple(float(a[0]) for a in axes)
    return x, Grid(origin, float(h), tuple(int(len(a)) for a in axes))


def chain_shell(count=2, h=0.08, t=0.15):
    """Shell of thickness 2t around ``count`` balls in a row: (node coordinates, φ, mask, grid, sdf)."""
    half = (0.5 * 3.0 * (count - 1) + 1.0 + 2 * t + 2 * h, 1.0 + 2 * t + 2 * h, 1.0 + 2 * t + 2 * h)
    x, grid = _grid_for(half, h)
    sdf = _chain_sdf(x, count)
    phi = 1.0 + (t - np.abs(sdf)) / t
    return x, phi, phi >= 1.0, grid, sdf


def sphere_shell(h=0.08, radius=1.0, t=0.3):
    half = (radius + t + 2 * h,) * 3
    x, grid = _grid_for(half, h, offset=(0.0137, 0.0071, 0.0243))
    r = np.linalg.norm(x, axis=-1)
    phi = 1.0 + (t - np.abs(r - radius)) / t
    return x, phi, phi >= 1.0, grid


def matched_accuracy(labels: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of agreement after the best one-to-one matching of label values."""
    k = int(max(labels.max(), truth.max())) + 1
    best = 0.0
    for perm in itertools.permutations(range(k)):
        best = max(best, float(np.mean(np.asarray(perm)[labels] == truth)))
    return best


def boundary_nodes(mask: np.ndarray) -> np.ndarray:
    """(n_omega,) bool: nodes of Ω with a 6-neighbour outside Ω."""
    from scipy import ndimage

    return (mask & ~ndimage.binary_erosion(mask, border_value=0))[mask]


@pytest.fixture(scope="module")
def dumbbell_shell():
    x, phi, mask, grid, sdf = chain_shell(2, h=0.08)
    return x[mask], phi, mask, grid, sdf


@pytest.fixture(scope="module")
def four_ball_shell():
    x, phi, mask, grid, sdf = chain_shell(4, h=0.1)
    return x[mask], phi, mask, grid, sdf


def _ball_index(p: np.ndarray, count: int) -> np.ndarray:
    first = -0.5 * 3.0 * (count - 1)
    return np.clip(np.rint((p[:, 0] - first) / 3.0).astype(int), 0, count - 1)


# --------------------------------------------------------------------------- two regions


def test_two_regions_split_the_balls_despite_noise(dumbbell_shell):
    p, phi, mask, _, _ = dumbbell_shell
    rng = np.random.default_rng(0)
    f = np.tanh(p[:, 0] / 0.3) + 0.8 * rng.standard_normal(len(p))
    truth = (p[:, 0] < 0).astype(int)
    # start far from the answer: region 1 is a cap of the left ball only
    init = (p[:, 0] >= -1.0).astype(int)
    labels, psi, hist = S.split_bregman_two_phase(f, mask, phi, init_labels=init, return_history=True)
    acc = matched_accuracy(labels, truth)
    thresholded = matched_accuracy((f < 0).astype(int), truth)
    assert acc >= 0.97, (acc, hist["iterations"], hist["stop_reason"])
    # the area term is what cleans the noise: thresholding F alone is far worse
    assert thresholded < 0.92
    assert acc - thresholded > 0.05
    assert psi.shape == (len(p),) and psi.min() >= 0.0 and psi.max() <= 1.0
    assert np.array_equal(labels, (psi < 0.5).astype(int))


def test_two_regions_default_init_is_sign_of_first_feature(dumbbell_shell):
    p, phi, mask, _, _ = dumbbell_shell
    f = np.tanh(p[:, 0] / 0.3)
    labels, _ = S.split_bregman_two_phase(f, mask, phi)
    # region 1 (label 0) = {ψ ≥ ½} starts where f ≥ 0 and stays there
    assert np.mean(labels == (p[:, 0] < 0)) >= 0.99


def test_two_regions_energy_decreases(dumbbell_shell):
    p, phi, mask, _, _ = dumbbell_shell
    rng = np.random.default_rng(1)
    f = np.tanh(p[:, 0] / 0.3) + 0.5 * rng.standard_normal(len(p))
    _, _, hist = S.split_bregman_two_phase(f, mask, phi, return_history=True)
    e = hist["energies"]
    assert e.shape == (hist["iterations"],) and hist["iterations"] >= 5
    assert np.all(np.isfinite(e))
    assert np.all(np.diff(e) <= 1e-9 * abs(e[0])), np.diff(e).max()
    assert e[-1] < 0.95 * e[0]


def test_energy_matches_its_definition(dumbbell_shell):
    """History energy = Σ λ1‖F−c1‖²ψ + λ2‖F−c2‖²(1−ψ) + Σ‖∇ψ‖ with forward differences."""
    p, phi, mask, _, _ = dumbbell_shell
    f = p[:, 0] / np.sqrt(np.mean(p[:, 0] ** 2))  # already unit RMS
    w = (1.0, 2.0)
    labels, psi, hist = S.split_bregman_two_phase(f, mask, phi, weights=w, max_iter=7, return_history=True)
    c = hist["means"][:, 0]
    assert c[0] == pytest.approx(f[labels == 0].mean()) and c[1] == pytest.approx(f[labels == 1].mean())
    op = split_bregman._build_operator(mask, phi, "neumann")
    grad = (op.grad @ psi[op.perm]).reshape(3, -1)
    tv = np.sqrt((grad**2).sum(axis=0)).sum()
    data = np.sum(w[0] * (f - c[0]) ** 2 * psi + w[1] * (f - c[1]) ** 2 * (1 - psi))
    assert hist["energies"][-1] == pytest.approx(data + tv, rel=1e-10)


def test_stop_on_tolerance(dumbbell_shell):
    p, phi, mask, _, _ = dumbbell_shell
    rng = np.random.default_rng(2)
    f = np.tanh(p[:, 0] / 0.3) + 0.5 * rng.standard_normal(len(p))
    _, _, loose = S.split_bregman_two_phase(f, mask, phi, tol=1e-2, stable_iter=1000, return_history=True)
    _, _, tight = S.split_bregman_two_phase(
        f, mask, phi, tol=1e-6, stable_iter=1000, max_iter=200, return_history=True
    )
    assert loose["stop_reason"] == "tol"
    assert loose["iterations"] < tight["iterations"]
    ch = loose["changes"]
    assert ch[-1] <= 1e-2 and np.all(ch[:-1] > 1e-2)
    assert len(loose["energies"]) == loose["iterations"] == len(ch)


def test_stop_on_stable_labels_and_max_iter(dumbbell_shell):
    p, phi, mask, _, _ = dumbbell_shell
    f = np.tanh(p[:, 0] / 0.3)
    _, _, st = S.split_bregman_two_phase(f, mask, phi, tol=1e-14, stable_iter=4, return_history=True)
    assert st["stop_reason"] == "stable_labels"
    assert np.all(st["label_changes"][-4:] == 0)
    _, _, mx = S.split_bregman_two_phase(f, mask, phi, tol=1e-14, stable_iter=1000, max_iter=3, return_history=True)
    assert mx["stop_reason"] == "max_iter" and mx["iterations"] == 3 and len(mx["energies"]) == 3


def test_rescaling_features_does_not_change_the_result(dumbbell_shell):
    """F is normalised to unit RMS per mode, so μ, λ and tol mean the same on every input."""
    p, phi, mask, _, _ = dumbbell_shell
    rng = np.random.default_rng(3)
    f = np.stack([np.tanh(p[:, 0] / 0.3), p[:, 1]], axis=1) + 0.3 * rng.standard_normal((len(p), 2))
    a, psi_a, ha = S.split_bregman_two_phase(f, mask, phi, return_history=True)
    b, psi_b, hb = S.split_bregman_two_phase(f * np.array([1e-3, 250.0]), mask, phi, return_history=True)
    assert np.array_equal(a, b)
    assert ha["iterations"] == hb["iterations"]
    np.testing.assert_allclose(psi_a, psi_b, atol=1e-9)


def test_grid_shift_gives_the_same_partition(dumbbell_shell):
    p, phi, mask, _, _ = dumbbell_shell
    rng = np.random.default_rng(4)
    f = np.tanh(p[:, 0] / 0.3) + 0.5 * rng.standard_normal(len(p))
    a, _ = S.split_bregman_two_phase(f, mask, phi)
    pad = ((3, 1), (1, 4), (2, 0))  # shift by an odd number of nodes: red and black swap names
    b, _ = S.split_bregman_two_phase(f, np.pad(mask, pad), np.pad(phi, pad, mode="edge"))
    assert np.array_equal(a, b)


# --------------------------------------------------------------------------- four regions


@pytest.mark.parametrize("init", ["sign", "kmeans"])
def test_four_regions_from_two_features(four_ball_shell, init):
    p, phi, mask, _, _ = four_ball_shell
    rng = np.random.default_rng(5)
    f = np.stack([np.tanh(p[:, 0] / 0.5), np.tanh((np.abs(p[:, 0]) - 3.0) / 0.5)], axis=1)
    f += 0.5 * rng.standard_normal(f.shape)
    truth = _ball_index(p, 4)
    init_labels = S.initial_labels(f, 4, init, mask)
    labels, psi, hist = S.split_bregman_four_phase(f, mask, phi, init_labels=init_labels, return_history=True)
    acc = matched_accuracy(labels, truth)
    assert acc >= 0.95, (acc, hist["iterations"], hist["stop_reason"])
    assert acc > matched_accuracy(init_labels, truth) + 0.03  # the iteration did the work
    assert psi.shape == (2, len(p))
    assert np.array_equal(labels, 2 * (psi[0] < 0.5) + (psi[1] < 0.5))
    e = hist["energies"]
    assert np.all(np.diff(e) <= 1e-9 * abs(e[0])) and e[-1] < e[0]


def test_four_regions_one_feature_uses_its_halves(four_ball_shell):
    p, phi, mask, _, _ = four_ball_shell
    f = p[:, 0] / 4.5
    truth = _ball_index(p, 4)
    init = S.initial_labels(f, 4, "sign")
    # quartile-like split in Gray order along f: neighbouring parts differ in one level set
    codes = [np.bincount(init[truth == j], minlength=4).argmax() for j in range(4)]
    assert len(set(codes)) == 4
    assert all(bin(a ^ b).count("1") == 1 for a, b in zip(codes, codes[1:]))
    labels, _ = S.split_bregman_four_phase(f, mask, phi)
    assert matched_accuracy(labels, truth) >= 0.9


def test_kmeans_init_gives_neighbours_codes_one_bit_apart(four_ball_shell):
    p, phi, mask, _, _ = four_ball_shell
    f = np.stack([p[:, 0], np.abs(p[:, 0])], axis=1)
    init = S.initial_labels(f, 4, "kmeans", mask)
    truth = _ball_index(p, 4)
    codes = [np.bincount(init[truth == j], minlength=4).argmax() for j in range(4)]
    assert len(set(codes)) == 4
    assert all(bin(a ^ b).count("1") == 1 for a, b in zip(codes, codes[1:]))
    again = S.initial_labels(f, 4, "kmeans", mask)
    assert np.array_equal(init, again)  # deterministic


def test_empty_region_stays_empty(dumbbell_shell):
    p, phi, mask, _, _ = dumbbell_shell
    f = np.tanh(p[:, 0] / 0.3)
    init = np.where(p[:, 0] < 0, 0, 3)
    labels, _, hist = S.split_bregman_four_phase(f, mask, phi, init_labels=init, return_history=True)
    assert set(np.unique(labels)) <= {0, 1, 2, 3}
    assert np.all(np.isfinite(hist["energies"]))
    assert matched_accuracy(np.unique(labels, return_inverse=True)[1].ravel(), (p[:, 0] >= 0).astype(int)) >= 0.98


# --------------------------------------------------------------------------- boundary condition


def _extension_errors(h):
    """Max and RMS error on the ring of E ψ and of the neighbour mean p⁽⁰⁾, ψ = f(direction)."""
    x, phi, mask, grid = sphere_shell(h=h)
    op = split_bregman._build_operator(mask, phi, "neumann")

    def f(q):
        r = np.linalg.norm(q, axis=1)
        return q[:, 2] / r + 0.5 * q[:, 0] / r

    nodes = x[mask][op.perm]
    ring_xyz = np.asarray(grid.origin) + grid.spacing * op.ring_ijk
    exact = f(ring_xyz)
    ext = op.extension @ f(nodes)
    # p0: mean of the 6-neighbours in Ω
    full = np.full(mask.shape, np.nan)
    full[mask] = f(x[mask])
    padded = np.pad(full, 1, constant_values=np.nan)
    q = op.ring_ijk + 1
    steps = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
    nbr = np.stack([padded[q[:, 0] + a, q[:, 1] + b, q[:, 2] + c] for a, b, c in steps], axis=1)
    p0 = np.nanmean(nbr, axis=1)
    rms = lambda v: float(np.sqrt(np.mean(v**2)))  # noqa: E731
    return np.abs(ext - exact).max(), rms(ext - exact), np.abs(p0 - exact).max(), rms(p0 - exact), op.extension


def test_extension_reproduces_functions_constant_along_the_normal():
    """E ψ on the ring is consistent with ∂ψ/∂n = 0: exact to first order, error O(h²) here.

    ψ = a function of the direction only is constant along the normals of a spherical
    shell, so the Neumann extension must give its values on the ring.  The mean of the
    neighbours in Ω (the paper's starting value p⁽⁰⁾) is off by O(h |∇ψ|).
    """
    max_c, rms_c, max_p0, rms_p0, e = _extension_errors(0.1)
    assert max_c < 0.02
    assert rms_c < 0.2 * rms_p0 and max_c < 0.2 * max_p0
    max_f, rms_f, _, _, _ = _extension_errors(0.05)
    assert max_f < max_c / 2.5 and rms_f < rms_c / 2.5  # better than first order
    assert np.all(e.data >= 0)
    np.testing.assert_allclose(np.asarray(e.sum(axis=1)).ravel(), 1.0, atol=1e-12)


def test_neumann_boundary_keeps_the_cut_perpendicular_to_the_shell():
    """On a spherical shell cut by F = z the answer is the equatorial plane, which meets
    ∂Ω at right angles.  With the Neumann extension the cut stays there across the whole
    thickness.  With ψ = 0 on the ring ('none') region 1 = {ψ ≥ ½} pays for its contact
    with ∂Ω, so the cut is pushed into region 1 and region 2 creeps along the surfaces.
    """
    x, phi, mask, _ = sphere_shell(h=0.08)
    p = x[mask]
    truth = (p[:, 2] < 0).astype(int)
    bnd = boundary_nodes(mask)
    wrong = {}
    for boundary in ("neumann", "none"):
        labels, _ = S.split_bregman_two_phase(p[:, 2], mask, phi, boundary=boundary)
        wrong[boundary] = labels != truth
    assert wrong["neumann"].sum() <= 5
    assert wrong["none"].sum() >= 50
    assert (wrong["none"] & bnd).sum() >= 50
    # one-sided: only region 1 loses nodes, and only near the cut
    assert np.all(truth[wrong["none"]] == 0)
    assert np.abs(p[wrong["none"], 2]).max() < 0.4


def test_neumann_boundary_with_a_tilted_start():
    """From a wrong, tilted initial cut the contour must turn until it meets ∂Ω at right
    angles; 'none' ends with many more boundary nodes on the wrong side."""
    x, phi, mask, _ = sphere_shell(h=0.08)
    p = x[mask]
    f = np.tanh(p[:, 2] / 0.3)
    init = (p[:, 2] + 0.4 * p[:, 0] < 0).astype(int)
    bnd = boundary_nodes(mask)
    truth = (p[:, 2] < 0).astype(int)
    wrong = {}
    for boundary in ("neumann", "none"):
        labels, _ = S.split_bregman_two_phase(f, mask, phi, boundary=boundary, init_labels=init, tol=1e-5)
        wrong[boundary] = int(((labels != truth) & bnd).sum())
    assert wrong["neumann"] * 3 < wrong["none"], wrong


# --------------------------------------------------------------------------- input checks


def test_input_validation(dumbbell_shell):
    p, phi, mask, _, _ = dumbbell_shell
    f = p[:, 0]
    with pytest.raises(ValueError, match="rows"):
        S.split_bregman_two_phase(f[:-1], mask, phi)
    with pytest.raises(ValueError, match="phi"):
        S.split_bregman_two_phase(f, mask, phi[:-1])
    with pytest.raises(ValueError, match="init_labels"):
        S.split_bregman_two_phase(f, mask, phi, init_labels=np.full(len(f), 2))
    with pytest.raises(ValueError, match="boundary"):
        S.split_bregman_two_phase(f, mask, phi, boundary="dirichlet")
    with pytest.raises(ValueError, match="weights"):
        S.split_bregman_four_phase(f, mask, phi, weights=(1, 1))
    with pytest.raises(ValueError, match="NaN"):
        S.split_bregman_two_phase(np.where(f > 0, np.nan, f), mask, phi)


def test_renumber_largest_first_and_drops_empty():
    labels, order = graphs._renumber(np.array([3, 3, 0, 3, 0, 1]))
    assert labels.tolist() == [0, 0, 1, 0, 1, 2]
    assert order.tolist() == [3, 0, 1]


def _chain_graph(n: int, breaks=()) -> tuple[np.ndarray, np.ndarray]:
    """Edges i–(i+1) of a chain of n vertices, except after the vertices in ``breaks``."""
    i = np.array([v for v in range(n - 1) if v not in breaks], dtype=np.int64)
    return i, i + 1


def test_small_regions_merge_into_the_region_they_touch_most_nodes_and_points_alike():
    """A chain of 40 nodes (one point on each node, except the empty region's): A (0–14), B (15–17,
    3 points, between A and C, touching C by three point edges and A by one), E (18–19, nodes no
    point is nearest to), C (20–34), and F (35–39, 5 points cut off from the rest of the chain)."""
    nodes = np.array([0] * 15 + [1] * 3 + [2] * 2 + [3] * 15 + [4] * 5)
    node_graph = _chain_graph(40, breaks=(34,))
    # the points: those of nodes 0..17, 20..39 (E has none); B's three points are joined to C's
    # first point by point-graph edges, and to A's last once
    point_node = np.array([v for v in range(40) if v not in (18, 19)])
    points = nodes[point_node]
    where = {v: i for i, v in enumerate(point_node)}
    rows, cols = _chain_graph(point_node.size, breaks=(where[17], where[34]))
    extra_rows = np.array([where[15], where[16], where[17]])
    extra_cols = np.array([where[20], where[20], where[21]])
    point_graph = (np.concatenate([rows, extra_rows]), np.concatenate([cols, extra_cols]))
    new_nodes, new_points, info = S.merge_small_regions(nodes, points, node_graph, point_graph, min_points=8)
    # E (no points) into C, the larger of its two neighbours; B (3 points) into C, which it touches by
    # three point edges against A's one; C is now the largest region and F stays (it touches nothing)
    expected_nodes = np.array([1] * 15 + [0] * 20 + [2] * 5)
    assert new_nodes.tolist() == expected_nodes.tolist()
    assert new_points.tolist() == expected_nodes[point_node].tolist()  # the points moved with their nodes
    assert info == {"min_points": 8, "merged": 2, "merged_points": 3, "merged_nodes": 5}
    # F (5 points) touches nothing: it stays.  1 merges only the empty region, which touches B and C
    # by one grid edge each: into the larger, C
    only_empty, _, info1 = S.merge_small_regions(nodes, points, node_graph, point_graph, min_points=1)
    assert only_empty.tolist() == [1] * 15 + [3] * 3 + [0] * 17 + [2] * 5
    assert info1 == {"min_points": 1, "merged": 1, "merged_points": 0, "merged_nodes": 2}
    same, same_points, info0 = S.merge_small_regions(nodes, points, node_graph, point_graph, min_points=0)
    assert np.array_equal(same, nodes) and np.array_equal(same_points, points) and info0["merged"] == 0


def test_regions_are_split_back_to_a_given_k_by_their_features_one_connected_piece_at_a_time():
    """A chain of 30 nodes, one point on each: region 0 (nodes 0–19) has the feature 1 on nodes 0–3
    and 13–19 and 0 between, region 1 (20–29) has 0.3 on 20–24 and 0.5 on 25–29; one more point,
    nearest to node 15, was given to region 1 (as the clean-up does).  Region 0 has the larger data
    term (4.95 against 0.1), its two-means cut puts the nodes of value 1 on one side — two pieces —
    and the larger piece (13–19) becomes the new region; the point given to region 1 stays there."""
    nodes = np.array([0] * 20 + [1] * 10)
    feats = np.array([1.0] * 4 + [0.0] * 9 + [1.0] * 7 + [0.3] * 5 + [0.5] * 5)[:, None]
    graph = _chain_graph(30)
    point_nodes = np.concatenate([np.arange(30), [15]])
    points = np.concatenate([nodes, [1]])
    three_nodes, three_points, added = S.split_regions_to_k(nodes, points, point_nodes, feats, graph, 3, 3)
    expected = np.array([0] * 13 + [2] * 7 + [1] * 10)  # numbered by node count: 13, 10, 7
    assert added == 1 and three_nodes.tolist() == expected.tolist()
    assert three_points.tolist() == expected.tolist() + [1]
    # K = 4: the rest of region 0 (nodes 0–12, feature 1 on 0–3) has the largest data term (2.77)
    four_nodes, four_points, added = S.split_regions_to_k(nodes, points, point_nodes, feats, graph, 4, 3)
    expected = np.array([3] * 4 + [1] * 9 + [2] * 7 + [0] * 10)
    assert added == 2 and four_nodes.tolist() == expected.tolist()
    assert four_points.tolist() == expected.tolist() + [0]
    # with 6 points at least, nodes 0–3 (4 points) cannot be a region, nor can the 4 points left if
    # nodes 4–12 went, and the other two regions have fewer than 12 points: three regions, one short
    short_nodes, _, added = S.split_regions_to_k(nodes, points, point_nodes, feats, graph, 4, 6)
    assert added == 1 and short_nodes.tolist() == three_nodes.tolist()
    # K reached already: nothing changes
    same, same_points, added = S.split_regions_to_k(nodes, points, point_nodes, feats, graph, 2, 3)
    assert added == 0 and np.array_equal(same, nodes) and np.array_equal(same_points, points)


def test_a_region_cut_across_its_middle_keeps_its_rest_in_one_piece():
    """A chain of 20 nodes, one point on each, one region whose feature is 1 on nodes 6–9 and 0 on the
    rest.  The two-means cut puts nodes 6–9 on one side; taking them alone would leave the rest in two
    pieces, nodes 0–5 and 10–19, so the smaller of those, cut off from the rest by the new region, goes
    with it: the new region is nodes 0–9, the old one 10–19, both connected.  On a region of two
    separate parts only the part that the cut is in is touched."""
    feats = np.array([0.0] * 6 + [1.0] * 4 + [0.0] * 10)[:, None]
    nodes = np.zeros(20, dtype=np.int64)
    graph = _chain_graph(20)
    assert parts._with_cut_off_fragments(np.arange(6, 10), np.arange(20), graph, 20).tolist() == list(range(10))
    two_nodes, two_points, added = S.split_regions_to_k(nodes, nodes, np.arange(20), feats, graph, 2, 3)
    assert added == 1 and two_nodes.tolist() == [1] * 10 + [0] * 10 and two_points.tolist() == two_nodes.tolist()
    # the region in two parts, nodes 0–9 and 12–19 (nodes 10–11 another region): a cut at 3–5 takes 0–2
    # with it, and nodes 12–19 stay where they were
    region = np.concatenate([np.arange(10), np.arange(12, 20)])
    assert parts._with_cut_off_fragments(np.arange(3, 6), region, graph, 20).tolist() == list(range(6))


def test_a_region_whose_two_means_cut_takes_one_outlying_node_is_split_back_at_the_median():
    """A chain of 20 nodes, one point on each, one region: the feature rises evenly from 0 to 1 on
    nodes 1–19 and is 10 on node 0 (a small region merged in, say).  The two-means cut takes node 0
    alone — one point, fewer than the 5 a region keeps — so the cut at the median projection is
    tried: its side of the larger projection is nodes 11–19 and node 0, and the larger connected
    piece, nodes 11–19, becomes the second region."""
    feats = np.concatenate([[10.0], np.linspace(0.0, 1.0, 19)])[:, None]
    assert hierarchy._principal_split(feats).tolist() == [0] + [1] * 19  # the two-means cut: node 0 alone
    nodes = np.zeros(20, dtype=np.int64)
    graph = _chain_graph(20)
    two_nodes, two_points, added = S.split_regions_to_k(nodes, nodes, np.arange(20), feats, graph, 2, 5)
    expected = [0] * 11 + [1] * 9
    assert added == 1 and two_nodes.tolist() == expected and two_points.tolist() == expected
    # with 10 points at least, nodes 11–19 are too few, and nodes 1–10 would leave node 0 cut off
    # from the rest of its region: one region, short
    _, _, added = S.split_regions_to_k(nodes, nodes, np.arange(20), feats, graph, 2, 10)
    assert added == 0


# --------------------------------------------------------------------------- the pipeline stage


def _synthetic_stage_inputs(shell, features, shift=(0.0, 0.0, 0.0), point_order=None):
    """DensityResult/EigenResult around analytic features (no eigen stage needed)."""
    p, phi, mask, grid, sdf = shell
    shift = np.asarray(shift, dtype=np.float64)
    grid = Grid(tuple(np.asarray(grid.origin) + shift), grid.spacing, grid.shape)
    omega_index = np.flatnonzero(mask.ravel())
    # input points: nodes close to the surface, jittered below the spacing, with duplicates
    near = np.flatnonzero(np.abs(sdf[mask]) < 0.6 * grid.spacing)
    rng = np.random.default_rng(7)
    pts = p[near] + shift + 0.3 * grid.spacing * rng.uniform(-1, 1, (len(near), 3))
    inverse = np.concatenate([np.arange(len(pts)), np.arange(0, len(pts), 7)])
    if point_order is not None:
        inverse = inverse[point_order(len(inverse))]
    dens = DensityResult(pts, inverse, np.full(len(pts), grid.spacing), 1.0, grid, phi)
    values = np.column_stack([np.ones(len(p))] + list(features))
    k = values.shape[1]
    eig = EigenResult(
        eigenvalues=np.arange(k, dtype=np.float64),
        bspline_index=omega_index,
        bspline_coefficients=values,
        omega_index=omega_index,
        node_values=values * 0.01,  # eigenfunctions are small (FᵀCF = I): normalisation must undo it
        point_values=np.zeros((len(inverse), k)),
        tangential_fraction=np.full(k, np.nan),
        grid=grid,
    )
    return dens, eig


def test_segment_eigenfunctions_result(dumbbell_shell):
    p = dumbbell_shell[0]
    rng = np.random.default_rng(8)
    f1 = np.tanh(p[:, 0] / 0.3) + 0.3 * rng.standard_normal(len(p))
    f2 = p[:, 1]
    dens, eig = _synthetic_stage_inputs(dumbbell_shell, [f2, f1])
    calls = []
    # the points here fill the shell (grid nodes), so PCA normals mean nothing: no crease refinement
    res = S.segment_eigenfunctions(
        dens, eig, SegmentationParams(regions=2, modes=[2], refine=False), progress=lambda fr, msg: calls.append(fr)
    )
    assert isinstance(res, SegmentationResult)
    n_input = dens.inverse.shape[0]
    assert res.labels.shape == (n_input,) and res.labels.dtype == np.int32
    assert res.node_labels.shape == (len(p),)
    assert res.modes == [2]
    assert res.stop_reason in ("tol", "stable_labels", "max_iter")
    assert res.energies.shape == (res.iterations,)
    assert [r["label"] for r in res.regions] == [0, 1]
    assert sum(r["points"] for r in res.regions) == n_input
    assert sum(r["nodes"] for r in res.regions) == len(p)
    assert res.regions[0]["nodes"] >= res.regions[1]["nodes"]
    # mean_F is the mean of the unit-RMS mode: about ±1 on the two balls
    means = sorted(r["mean_F"][0] for r in res.regions)
    assert means[0] < -0.8 and means[1] > 0.8
    assert res.stats["seconds"] > 0 and res.stats["nodes"] == len(p)
    # points take their nearest node's label; the balls are split
    pts = dens.points[dens.inverse]
    assert matched_accuracy(res.labels, (pts[:, 0] > 0).astype(int)) >= 0.98
    assert calls and calls[-1] == 1.0 and all(0 <= c <= 1 for c in calls)
    assert all(a <= b for a, b in zip(calls, calls[1:]))
    # round trip through the artifact format
    again = SegmentationResult.from_arrays(*res.to_arrays())
    assert np.array_equal(again.labels, res.labels) and again.regions == res.regions


def test_segment_eigenfunctions_permutation_and_translation(dumbbell_shell):
    p = dumbbell_shell[0]
    rng = np.random.default_rng(9)
    f1 = np.tanh(p[:, 0] / 0.3) + 0.3 * rng.standard_normal(len(p))
    params = SegmentationParams(regions=2)
    dens, eig = _synthetic_stage_inputs(dumbbell_shell, [f1])
    base = S.segment_eigenfunctions(dens, eig, params)
    perm = np.random.default_rng(10).permutation(dens.inverse.shape[0])
    dens_p, eig_p = _synthetic_stage_inputs(dumbbell_shell, [f1], point_order=lambda n: perm)
    permuted = S.segment_eigenfunctions(dens_p, eig_p, params)
    assert np.array_equal(permuted.labels, base.labels[perm])
    dens_t, eig_t = _synthetic_stage_inputs(dumbbell_shell, [f1], shift=(12.5, -3.25, 100.0))
    moved = S.segment_eigenfunctions(dens_t, eig_t, params)
    assert np.array_equal(moved.labels, base.labels)
    assert np.array_equal(moved.node_labels, base.node_labels)


def test_segment_eigenfunctions_four_regions_kmeans(four_ball_shell):
    p = four_ball_shell[0]
    rng = np.random.default_rng(11)
    f = [np.tanh(p[:, 0] / 0.5) + 0.3 * rng.standard_normal(len(p)),
         np.tanh((np.abs(p[:, 0]) - 3.0) / 0.5) + 0.3 * rng.standard_normal(len(p))]
    dens, eig = _synthetic_stage_inputs(four_ball_shell, f)
    # points fill the shell here (grid nodes): no crease refinement
    res = S.segment_eigenfunctions(dens, eig, SegmentationParams(regions=4, init="kmeans", refine=False))
    pts = dens.points[dens.inverse]
    assert len(res.regions) == 4
    assert [r["nodes"] for r in res.regions] == sorted((r["nodes"] for r in res.regions), reverse=True)
    assert matched_accuracy(res.labels, _ball_index(pts, 4)) >= 0.95


def test_segment_eigenfunctions_rejects_missing_modes(dumbbell_shell):
    p = dumbbell_shell[0]
    dens, eig = _synthetic_stage_inputs(dumbbell_shell, [p[:, 0]])
    with pytest.raises(InputError, match="modes"):
        S.segment_eigenfunctions(dens, eig, SegmentationParams(regions=2, modes=[2]))


# --------------------------------------------------------------------------- full pipeline


def _eigen_or_skip(dens, k):
    pytest.importorskip("volseg.fem")
    pytest.importorskip("volseg.eigen")
    from volseg.params import EigenParams
    from volseg.pipeline import compute_eigen

    try:
        return compute_eigen(dens, EigenParams(k=k))
    except (ImportError, NotImplementedError) as exc:  # the eigen stage is not there yet
        pytest.skip(f"eigen stage not usable: {exc!r}")


@pytest.fixture(scope="module")
def dumbbell_pipeline():
    pytest.importorskip("volseg.fem")
    from volseg import shapes
    from volseg.pipeline import compute_density

    pts = shapes.dumbbell(3000)
    dens = compute_density(pts)
    return pts, dens, _eigen_or_skip(dens, 6)


@pytest.fixture(scope="module")
def four_balls_pipeline():
    pytest.importorskip("volseg.fem")
    from volseg import shapes
    from volseg.pipeline import compute_density

    pts = shapes.balls_in_a_row(n=4000, count=4)
    dens = compute_density(pts)
    return pts, dens, _eigen_or_skip(dens, 6)


def test_pipeline_dumbbell_two_regions(dumbbell_pipeline):
    from volseg.pipeline import compute_segmentation

    pts, dens, eig = dumbbell_pipeline
    res = compute_segmentation(dens, eig, SegmentationParams(regions=2, modes=[1]))
    assert res.labels.shape == (len(pts),)
    assert len(res.regions) == 2
    assert matched_accuracy(res.labels, (pts[:, 0] > 0).astype(int)) >= 0.95
    assert res.stats["seconds"] < 5


def test_pipeline_dumbbell_kmeans_agrees(dumbbell_pipeline):
    from volseg.pipeline import compute_segmentation

    pts, dens, eig = dumbbell_pipeline
    a = compute_segmentation(dens, eig, SegmentationParams(regions=2, modes=[1], init="sign"))
    b = compute_segmentation(dens, eig, SegmentationParams(regions=2, modes=[1], init="kmeans"))
    assert matched_accuracy(a.labels, b.labels) >= 0.99


def test_pipeline_four_balls_four_regions(four_balls_pipeline):
    from volseg import shapes
    from volseg.pipeline import compute_segmentation

    pts, dens, eig = four_balls_pipeline
    res = compute_segmentation(dens, eig, SegmentationParams(regions=4, modes=[1, 2]))
    assert len(res.regions) == 4
    assert matched_accuracy(res.labels, shapes.ball_of(pts, 4)) >= 0.90


def test_pipeline_permuted_input_gives_permuted_labels(dumbbell_pipeline):
    """Permuting the cloud permutes the labels (checked on the stage with a permuted map)."""
    from volseg.pipeline import compute_segmentation

    pts, dens, eig = dumbbell_pipeline
    perm = np.random.default_rng(12).permutation(len(pts))
    dens_p = DensityResult(dens.points, dens.inverse[perm], dens.radii, dens.b, dens.grid, dens.phi)
    base = compute_segmentation(dens, eig, SegmentationParams(regions=2))
    permuted = compute_segmentation(dens_p, eig, SegmentationParams(regions=2))
    assert np.array_equal(permuted.labels, base.labels[perm])


def test_isolated_nodes_and_tiny_components(dumbbell_shell):
    """Ω may contain stray single nodes (a zero row of the Laplacian): no NaN, data decides."""
    p, phi, mask, _, _ = dumbbell_shell
    mask2 = mask.copy()
    phi2 = phi.copy()
    i, j, k = 1, 1, 1  # a corner far from the shell
    assert not mask[i, j, k]
    mask2[i, j, k] = True
    phi2[i, j, k] = 1.5
    full = np.zeros(mask.shape)
    full[mask] = np.tanh(p[:, 0] / 0.3)
    full[i, j, k] = -5.0  # clearly in the region of negative f
    f = full[mask2]
    labels, psi, hist = S.split_bregman_two_phase(f, mask2, phi2, return_history=True)
    assert np.all(np.isfinite(psi)) and np.all(np.isfinite(hist["energies"]))
    lab_full = np.full(mask.shape, -1)
    lab_full[mask2] = labels
    assert lab_full[i, j, k] == 1  # ψ = 0: region 2 (f < 0)
    assert matched_accuracy(lab_full[mask], (p[:, 0] < 0).astype(int)) >= 0.99


# --------------------------------------------------------------------------- boundaries on creases


JUNCTION = 1.5 - np.sqrt(1 - 0.25**2)  # |x| where the bar meets a ball (fixture two_balls_shell, conftest.py)


def test_refine_moves_a_boundary_onto_the_concave_crease(two_balls_shell):
    pts, dens, grid, mask = two_balls_shell
    from volseg import creases as C

    solid = C.solid_of_shell(mask)
    graph = S.knn_graph(pts, 8)
    cap = C.crease_capacities(pts, C.outward_normals(pts, grid, solid), graph)
    start = (pts[:, 0] > -0.85).astype(np.int64)  # a cut through the left ball, 0.3 off its junction
    labels, info = S.refine_boundaries(start, graph, cap, hops=6)
    rows, cols = graph
    on_cut = np.unique(rows[labels[rows] != labels[cols]])
    assert info["pairs"] == 1 and info["moved"] == int(np.count_nonzero(labels != start)) > 0
    assert np.abs(np.median(pts[on_cut, 0]) + JUNCTION) < 0.12  # the cut now runs round the left junction
    truth = (pts[:, 0] > -JUNCTION).astype(np.int64)
    assert np.mean(labels == truth) > 0.98 > np.mean(start == truth)
    # with equal capacities the cheapest cut is still round the bar, but anywhere along it
    flat, _ = S.refine_boundaries(start, graph, np.ones(rows.size), hops=6)
    assert np.mean(flat == truth) < np.mean(labels == truth)


def test_refine_leaves_a_cut_on_the_crease_and_is_reported(two_balls_shell):
    pts, dens, grid, mask = two_balls_shell
    from volseg import creases as C

    solid = C.solid_of_shell(mask)
    graph = S.knn_graph(pts, 8)
    cap = C.crease_capacities(pts, C.outward_normals(pts, grid, solid), graph)
    at_crease = (pts[:, 0] > -JUNCTION).astype(np.int64)
    labels, info = S.refine_boundaries(at_crease, graph, cap, hops=6)
    assert np.mean(labels == at_crease) > 0.99
    assert info["moved"] == int(np.count_nonzero(labels != at_crease))
    # only touching labels (no band): nothing to do
    lone = np.zeros(pts.shape[0], dtype=np.int64)
    lone[int(np.argmax(pts[:, 0]))] = 1
    same, info = S.refine_boundaries(lone, graph, cap)
    assert info["pairs"] == 0 and np.array_equal(same, lone)


@pytest.mark.parametrize("start_x", [-0.35, -0.3, -0.25])
def test_refine_finds_the_crease_of_a_thin_part_with_the_filled_shapes_normals(dumbbell_pipeline, start_x):
    """The dumbbell's neck (radius 0.25, 2.5 grid spacings) is mostly filled by the shell, so the solid
    stops short of it and its normals there point along the neck: no crease where the neck meets
    a ball.  The filled shape's normals (what the refinement uses) see it."""
    from volseg import creases as C

    pts, dens, eig = dumbbell_pipeline
    ctx = stage._StageContext(dens, eig)
    xyz = eig.grid.node_coordinates(np.flatnonzero(ctx.mask.ravel()))
    rows, cols = ctx.node_graph
    start = (xyz[:, 0] > start_x).astype(np.int64)  # a cut across the neck, 0.2–0.3 off the left junction

    def cut_x(capacities):
        labels, _ = S.refine_boundaries(start, ctx.node_graph, capacities, hops=6)
        return np.median(xyz[np.unique(rows[labels[rows] != labels[cols]]), 0])

    params = SegmentationParams()
    assert np.abs(cut_x(ctx.crease_capacities(params.refine_convex_weight)) + JUNCTION) < 0.05
    solid_only = C.crease_capacities(xyz, ctx.normals, ctx.node_graph, params.refine_convex_weight)
    assert np.abs(cut_x(solid_only) + JUNCTION) > 0.15  # the solid's normals: the cut stays on the neck


def test_grid_graph_of_a_box_and_of_a_shell():
    box = np.zeros((6, 7, 8), dtype=bool)
    box[1:4, 1:5, 1:7] = True  # 3 × 4 × 6 nodes
    rows, cols = S.grid_graph(box)
    assert rows.size == 2 * 4 * 6 + 3 * 3 * 6 + 3 * 4 * 5
    ijk = np.stack(np.nonzero(box), axis=1)  # the C order the graph numbers the nodes in
    assert np.all(np.abs(ijk[rows] - ijk[cols]).sum(axis=1) == 1)
    assert np.unique(np.concatenate([rows, cols])).size == box.sum()


def test_segmentation_reports_the_refinement_and_can_switch_it_off(dumbbell_pipeline):
    from volseg.pipeline import compute_segmentation

    pts, dens, eig = dumbbell_pipeline
    on = compute_segmentation(dens, eig, SegmentationParams(regions=3))
    off = compute_segmentation(dens, eig, SegmentationParams(regions=3, refine=False))
    r_on, r_off = on.stats["refine"], off.stats["refine"]
    assert r_on["enabled"] and r_on["applied"] and r_on["pairs"] >= 2 and r_on["hops"] == 4
    assert not r_off["enabled"] and not r_off["applied"] and r_off["moved_nodes"] == 0
    # the same regions (labels matched by overlap), r_on["moved_nodes"] nodes of Ω moved between them
    match = {int(a): int(np.bincount(off.node_labels[on.node_labels == a]).argmax()) for a in np.unique(on.node_labels)}
    assert sorted(match.values()) == [0, 1, 2]
    relabelled = np.vectorize(match.get)(on.node_labels)
    assert np.count_nonzero(relabelled != off.node_labels) == r_on["moved_nodes"] > 0
    # the points follow their nearest node, as without the refinement
    assert np.mean(np.vectorize(match.get)(on.labels) == off.labels) > 0.9


# --------------------------------------------------------------------------- part merge


def _band(shape=(40, 10, 2)):
    """A flat band of Ω two nodes thick (the shape Ω has around a sampled surface)."""
    return np.ones(shape, dtype=bool)


def _merge(mask, labels_volume, capacity_of_cut=1.0, thickness_of=None, **kw):
    graph = S.grid_graph(mask)
    labels = labels_volume[mask].astype(np.int64)
    rows, cols = graph
    capacities = np.where(labels[rows] != labels[cols], capacity_of_cut, 1.0)
    thickness = np.full(labels.size, 2.0) if thickness_of is None else thickness_of[labels]
    return S.merge_non_part_boundaries(labels, graph, capacities, thickness, S.shell_thickness(mask), **kw)


def test_shell_thickness_of_a_flat_band_is_its_thickness():
    # 2 |Ω| / |∂Ω| = 2 · 200·200·2 / (2·200² + 4·200·2) = 1.96: the rim is what keeps it from 2
    assert S.shell_thickness(_band((200, 200, 2))) == pytest.approx(2 * 80000 / 81600)
    assert S.shell_thickness(_band((300, 300, 3))) == pytest.approx(2 * 270000 / (2 * 90000 + 4 * 900))


def test_a_plain_cut_across_a_body_is_merged():
    mask = _band()
    halves = np.where(np.arange(40)[:, None, None] < 20, 0, 1) * np.ones(mask.shape, dtype=np.int64)
    labels, info = _merge(mask, halves)
    assert labels.max() == 0 and info["merged"] == 1
    # width = 20 cut edges / √(400 nodes · shell 1.6) = 0.79; capacity 1; thickness ratio 1
    (pair,) = info["pairs"]
    assert pair["width"] == pytest.approx(20 / np.sqrt(400 * S.shell_thickness(mask)))
    assert pair["capacity"] == 1.0 and pair["thickness_ratio"] == 1.0


@pytest.mark.parametrize("why", ["crease", "thickness", "narrow"])
def test_a_part_boundary_is_kept(why):
    mask = _band()
    halves = np.where(np.arange(40)[:, None, None] < 20, 0, 1) * np.ones(mask.shape, dtype=np.int64)
    if why == "crease":  # the cut runs along a concave crease (capacity 0.3 < 0.6)
        labels, info = _merge(mask, halves, capacity_of_cut=0.3)
    elif why == "thickness":  # a part twice as thick as the other
        labels, info = _merge(mask, halves, thickness_of=np.array([2.0, 4.0]))
    else:  # the same cut, but asked to be twice as wide as it is (a neck, relative to the regions)
        labels, info = _merge(mask, halves, min_width=1.6)
    assert labels.max() == 1 and info["merged"] == 0
    # just inside each threshold the pair merges
    if why == "crease":
        assert _merge(mask, halves, capacity_of_cut=0.61)[1]["merged"] == 1
    elif why == "thickness":
        assert _merge(mask, halves, thickness_of=np.array([2.0, 2.9]))[1]["merged"] == 1
    else:
        assert _merge(mask, halves, min_width=0.78)[1]["merged"] == 1


def test_a_neck_between_two_plates_is_kept():
    # two 20 × 20 plates joined by a strip 2 nodes wide: the cut at the strip is short
    mask = np.zeros((44, 20, 2), dtype=bool)
    mask[:20] = True
    mask[24:] = True
    mask[20:24, 9:11] = True
    sides = np.where(np.arange(44)[:, None, None] < 22, 0, 1) * np.ones(mask.shape, dtype=np.int64)
    labels, info = _merge(mask, sides)
    assert labels.max() == 1 and info["merged"] == 0


def test_each_region_merges_at_most_once_most_plain_boundary_first():
    mask = _band((60, 10, 2))
    x = np.arange(60)[:, None, None] * np.ones(mask.shape, dtype=np.int64)
    thirds = np.where(x < 20, 0, np.where(x < 40, 1, 2))
    graph = S.grid_graph(mask)
    labels = thirds[mask].astype(np.int64)
    rows, cols = graph
    a, b = labels[rows], labels[cols]
    capacities = np.where((a != b) & (np.minimum(a, b) == 1), 0.8, np.where(a != b, 0.9, 1.0))
    merged, info = S.merge_non_part_boundaries(labels, graph, capacities, np.full(labels.size, 2.0),
                                               S.shell_thickness(mask))
    # 0|1 (capacity 0.9) goes first; 1|2 (0.8) would qualify too but 1 is taken
    assert info["merged"] == 1 and merged.max() == 1
    assert np.array_equal(merged == merged[0], labels <= 1)


# --------------------------------------------------------------------------- sub-parts


def _plate_with_leg():
    """A 30 × 30 plate of Ω two nodes thick with a 4 × 4 stub (a leg, 6 nodes long) on one edge.
    The automatic partition has it all as one region; the deeper one has the plate's two halves and
    the leg."""
    mask = np.zeros((36, 30, 2), dtype=bool)
    mask[:30] = True
    mask[30:, 13:17] = True
    x = np.broadcast_to(np.arange(36)[:, None, None], mask.shape)[mask]
    deep = np.where(x >= 30, 2, np.where(x < 15, 0, 1))
    return mask, x, np.zeros_like(deep), deep


def _sub_parts(mask, auto, deep, capacity_at_leg, **kw):
    """add_salient_parts with capacity 1 everywhere but on the edges where the leg meets the plate."""
    graph = S.grid_graph(mask)
    rows, cols = graph
    at_leg = (deep[rows] == 2) != (deep[cols] == 2)
    capacities = np.where(at_leg, capacity_at_leg, 1.0)
    return S.add_salient_parts(auto, deep, graph, capacities, S.shell_thickness(mask), **kw)


def _leg_width(mask):
    return 8 / np.sqrt(48 * S.shell_thickness(mask))  # 4 × 2 edges where it meets the plate, 48 nodes


def test_a_part_bounded_by_a_concave_crease_is_split_off():
    mask, _, auto, deep = _plate_with_leg()
    labels, info = _sub_parts(mask, auto, deep, capacity_at_leg=0.2)
    # the leg is a region of its own; the plate's halves stay one region (the largest deep region of
    # a region is never split off, and the other half's boundary lies on no crease: mean capacity
    # (60 · 1 + 8 · 0.2) / 68 = 0.91)
    leg = deep == 2
    assert info["added"] == 1 and labels.max() == 1
    assert np.all(labels[leg] == labels[leg][0]) and np.all(labels[~leg] != labels[leg][0])
    (part,) = info["parts"]
    assert part["nodes"] == 48 and part["capacity"] == pytest.approx(0.2)
    assert part["width"] == pytest.approx(_leg_width(mask)) and part["width"] < 2.0
    # with the plate one deep region, its boundary is the leg's crease too (and short for its area):
    # it is the region's largest, which stays the region, so still one part is added
    plate_and_leg = np.where(deep == 2, 2, 0)
    labels, info = _sub_parts(mask, auto, plate_and_leg, capacity_at_leg=0.2)
    assert info["added"] == 1 and info["parts"][0]["nodes"] == 48 and labels.max() == 1


@pytest.mark.parametrize("why", ["plain", "wide"])
def test_a_deeper_region_that_is_no_part_stays(why):
    mask, _, auto, deep = _plate_with_leg()
    if why == "plain":  # no concave crease where the leg meets the plate (capacity 0.31 ≥ 0.3)
        labels, info = _sub_parts(mask, auto, deep, capacity_at_leg=0.31)
        assert _sub_parts(mask, auto, deep, capacity_at_leg=0.29)[1]["added"] == 1
    else:  # its boundary too long for its area (asked for less than the leg's width)
        width = _leg_width(mask)
        labels, info = _sub_parts(mask, auto, deep, capacity_at_leg=0.2, max_width=width - 0.01)
        assert _sub_parts(mask, auto, deep, capacity_at_leg=0.2, max_width=width + 0.01)[1]["added"] == 1
    assert info["added"] == 0 and labels.max() == 0


def test_a_deeper_region_is_split_off_only_inside_the_region_holding_most_of_it():
    mask, x, _, deep = _plate_with_leg()
    leg = deep == 2
    # the automatic boundary crosses the leg at x = 34: 32 of its 48 nodes lie in region 0, which
    # holds it; those become a region, the 16 beyond stay in region 1
    auto = (x >= 34).astype(np.int64)
    labels, info = _sub_parts(mask, auto, deep, capacity_at_leg=0.2)
    assert info["added"] == 1 and info["parts"][0]["nodes"] == 32 and labels.max() == 2
    assert np.unique(labels[leg & (x < 34)]).size == 1 and np.unique(labels[leg]).size == 2
    # at x = 32 most of the leg lies in region 1, where it is the only deep region: nothing to add
    labels, info = _sub_parts(mask, (x >= 32).astype(np.int64), deep, capacity_at_leg=0.2)
    assert info["added"] == 0 and labels.max() == 1


def test_a_given_k_above_the_automatic_count_adds_the_most_concave_deeper_regions_first():
    """add_regions_to_k on the plate: the deeper partition has the plate's halves (0, 1) and the leg (2),
    the automatic one a single region.  The leg's boundary is concave (capacity 0.2), the halves'
    boundary plain (about 0.91 with the leg's edges): K = 2 makes the leg a region, K = 3 also the other
    half, K = 4 cannot be reached; every result refines the automatic partition."""
    mask, x, auto, deep = _plate_with_leg()
    graph = S.grid_graph(mask)
    rows, cols = graph
    capacities = np.where((deep[rows] == 2) != (deep[cols] == 2), 0.2, 1.0)
    leg = deep == 2
    two, info = S.add_regions_to_k(auto, deep, graph, capacities, 2)
    assert info == {"added": 1, "candidates": 2} and two.max() == 1
    assert np.unique(two[leg]).size == 1 and np.all(two[~leg] != two[leg][0])
    # the capacities swapped (the leg's boundary plain, the halves' concave): the second half goes first
    # (the halves tie on size, so the first is the region's largest and stays)
    plain_leg = np.where((deep[rows] == 2) != (deep[cols] == 2), 1.0, 0.2)
    other, _ = S.add_regions_to_k(auto, deep, graph, plain_leg, 2)
    second = (x >= 15) & (x < 30)
    assert np.unique(other[second]).size == 1 and np.all(other[~second] != other[second][0])
    three, info = S.add_regions_to_k(auto, deep, graph, capacities, 3)
    assert info["added"] == 2 and three.max() == 2
    assert all(np.unique(three[deep == d]).size == 1 for d in range(3))
    four, info = S.add_regions_to_k(auto, deep, graph, capacities, 4)
    assert info["added"] == 2 and four.max() == 2  # the largest deeper region of a region stays in it
    # a refinement of a two-region automatic partition: nothing crosses its boundary
    halves = (x >= 15).astype(np.int64)
    refined, info = S.add_regions_to_k(halves, deep, graph, capacities, 3)
    assert refined.max() == 2 and all(np.unique(halves[refined == r]).size == 1 for r in range(3))


def test_a_given_k_measures_the_candidates_again_after_each_region_it_adds():
    """add_regions_to_k on a hand-made graph: one automatic region, deeper regions D0 (nodes 0–5, the
    largest, stays), D1 (6, 7), D2 (8, 9), D3 (10, 11).  Boundaries in the region, by capacity: D1–D0
    0.7, D1–D2 0.1, D2–D0 0.1, D3–D0 0.5.  D2 (mean 0.1) goes first.  Then D1's boundary with the rest of
    the region is only its edge to D0 (0.7), so D3 (0.5) goes second; measured once, before D2 left,
    D1 would have had (0.7 + 0.1) / 2 = 0.4 and gone instead."""
    inner = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (6, 7), (8, 9), (10, 11)]
    cut = {(0, 6): 0.7, (7, 8): 0.1, (1, 8): 0.1, (2, 10): 0.5}
    edges = inner + list(cut)
    graph = (np.array([a for a, _ in edges]), np.array([b for _, b in edges]))
    capacities = np.array([1.0] * len(inner) + list(cut.values()))
    auto = np.zeros(12, dtype=np.int64)
    deep = np.array([0] * 6 + [1, 1, 2, 2, 3, 3])
    two, info = S.add_regions_to_k(auto, deep, graph, capacities, 2)
    assert info == {"added": 1, "candidates": 3}
    assert np.unique(two[8:10]).size == 1 and np.all(two[:8] != two[8]) and np.all(two[10:] != two[8])
    three, info = S.add_regions_to_k(auto, deep, graph, capacities, 3)
    assert info["added"] == 2 and three.max() == 2
    assert np.unique(three[10:]).size == 1 and three[10] != three[0] and three[10] != three[8]
    assert np.all(three[:8] == three[0])  # D1 stays with D0
    four, info = S.add_regions_to_k(auto, deep, graph, capacities, 4)
    assert info["added"] == 3 and all(np.unique(four[deep == d]).size == 1 for d in range(4))
    assert np.unique(four).size == 4
    # with points on the nodes: D2 is nearest to 3 points, too few for a region of its own at 8, so D1
    # (0.4, its edges to D0 and D2) goes first, then D3 (0.5); D2 is never made a region
    node_points = np.array([10] * 6 + [5, 5, 1, 2, 4, 4])
    two, info = S.add_regions_to_k(auto, deep, graph, capacities, 2, node_points, min_points=8)
    assert info == {"added": 1, "candidates": 2}
    assert np.unique(two[6:8]).size == 1 and np.all(two[:6] != two[6]) and np.all(two[8:] != two[6])
    three, info = S.add_regions_to_k(auto, deep, graph, capacities, 3, node_points, min_points=8)
    assert info["added"] == 2 and np.unique(three).size == 3 and three[8] == three[9] == three[0]
    assert three[10] == three[11] and three[10] not in (three[0], three[6])
    _, info = S.add_regions_to_k(auto, deep, graph, capacities, 4, node_points, min_points=8)
    assert info["added"] == 2  # K = 4 would need D2
    # a region that would leave too few points in the rest of its region is no candidate either: D3
    # holding 80 of the 99 points leaves 19
    heavy = np.array([1] * 6 + [5, 5, 1, 2, 40, 40])
    _, info = S.add_regions_to_k(auto, deep, graph, capacities, 2, heavy, min_points=19)
    assert info == {"added": 1, "candidates": 1}
    _, info = S.add_regions_to_k(auto, deep, graph, capacities, 2, heavy, min_points=20)
    assert info == {"added": 0, "candidates": 0}


def test_thickness_of_an_enclosed_shell_is_computed_once_for_both_open_shell_values(dumbbell_pipeline):
    """open_shell only matters where Ω encloses nothing; on the dumbbell's closed shell both values
    give the one channel, computed once."""
    _, dens, eig = dumbbell_pipeline
    ctx = stage._StageContext(dens, eig)
    assert ctx.solid is not None
    skip = ctx.thickness(20, "local", "skip")
    filled = ctx.thickness(20, "local", "as-filled")
    assert skip is filled and len(ctx._thickness) == 1
    assert skip[1].shape == (int(np.count_nonzero(ctx.mask)),) and np.all(skip[1] > 0)


def test_a_cloud_in_pieces_is_reported_and_a_cloud_in_one_is_not(dumbbell_pipeline, caplog):
    # three spheres far apart (1200, 800 and 20 points): Ω in three pieces, the smallest under
    # min_region_fraction of its nodes, so two pieces are regions of their own; the dumbbell is one
    import logging

    from volseg import shapes
    from volseg.pipeline import compute_density, compute_segmentation

    pts = np.concatenate([shapes.fibonacci_sphere(1200), shapes.fibonacci_sphere(800, 0.8, (6.0, 0.0, 0.0)),
                          shapes.fibonacci_sphere(20, 0.02, (0.0, 6.0, 0.0))])
    dens = compute_density(pts)
    eig = _eigen_or_skip(dens, 6)
    mask = dens.phi >= 1.0
    with caplog.at_level(logging.WARNING, logger="volseg.segment"):
        res = compute_segmentation(dens, eig, SegmentationParams(regions=3, algorithm="recursive"))
    info = res.stats["omega_pieces"]
    from scipy import ndimage

    comp, count = ndimage.label(mask)
    sizes = np.sort(np.bincount(comp[mask])[1:])[::-1]
    assert count == 3 and info["pieces"] == 3
    assert sizes[2] < 0.005 * mask.sum() <= sizes[1]  # the small sphere is below min_region_fraction
    assert info["pieces_as_regions"] == 2
    assert info["largest_fraction"] == pytest.approx(sizes[0] / mask.sum())
    assert any("Ω falls into 3 pieces (2 of at least" in r.getMessage() for r in caplog.records)
    caplog.clear()
    _, ddens, deig = dumbbell_pipeline
    with caplog.at_level(logging.WARNING, logger="volseg.segment"):
        one = compute_segmentation(ddens, deig, SegmentationParams(regions=2))
    assert one.stats["omega_pieces"] == {"pieces": 1, "pieces_as_regions": 1, "largest_fraction": 1.0}
    assert not any("pieces" in r.getMessage() for r in caplog.records)


def test_the_fidelity_means_and_distances_are_the_regions_own():
    rng = np.random.default_rng(4)
    feats = rng.standard_normal((500, 5))
    weights = np.array([1.0, 2.0, 0.5, 1.5])
    fid = split_bregman._Fidelity(feats, weights)
    labels = rng.integers(0, 3, 500)  # region 3 empty
    e = fid.update(labels)
    for r in range(3):
        assert np.allclose(fid.means[r], feats[labels == r].mean(axis=0), rtol=1e-12, atol=1e-14)
        assert np.allclose(e[r], weights[r] * ((feats - fid.means[r]) ** 2).sum(axis=1), rtol=1e-12)
    assert np.all(fid.means[3] > np.abs(feats).max())  # no previous mean: one no node is close to
    previous = fid.means[0].copy()
    fid.update(np.where(labels == 0, 1, labels))  # region 0 empties: it keeps its mean
    assert np.array_equal(fid.means[0], previous)


def test_the_share_of_omega_enclosed_is_reported_against_a_flood_fill_of_its_own():
    """``stats.thickness.enclosed_fraction``: the grid nodes outside Ω that the grid's border cannot
    reach (face neighbours), over Ω's nodes — counted here with a labelling of the complement."""
    from scipy import ndimage

    from volseg.pipeline import compute_density, compute_eigen, compute_segmentation
    from volseg.params import DensityParams, EigenParams, GridParams
    from volseg.shapes import dumbbell

    dens = compute_density(dumbbell(2500, seed=5), DensityParams(), GridParams(spacing_factor=1.2))
    seg = compute_segmentation(dens, compute_eigen(dens, EigenParams(k=6)), SegmentationParams(regions="auto"))
    mask = dens.phi >= 1.0
    comp, _ = ndimage.label(~mask)
    border = set(np.unique(np.concatenate([comp[0].ravel(), comp[-1].ravel(), comp[:, 0].ravel(),
                                           comp[:, -1].ravel(), comp[:, :, 0].ravel(), comp[:, :, -1].ravel()])))
    enclosed = sum(int((comp == c).sum()) for c in np.unique(comp) if c and c not in border)
    assert enclosed > 0
    th = seg.stats["thickness"]
    assert th["enclosed"] is True and th["enclosed_fraction"] == pytest.approx(enclosed / mask.sum(), rel=1e-12)
    assert th["enclosed_fraction"] > stage.SMALL_ENCLOSURE  # two solid balls: not a "small" enclosure
