"""The eigen stage: radii, density, matrices and spectra against theory.

Each test compares with an analytic value or an independent computation, so a wrong
sign, a missing term or a broken basis turns it red.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp

from volseg import shapes
from volseg.density import density_grid
from volseg.eigen import solve_eigenpairs
from volseg.fem import assemble
from volseg.params import DensityParams, EigenParams, GridParams
from volseg.pipeline import compute_density, compute_eigen
from volseg import radii as radii_module
from volseg.radii import delaunay_radii, knn_radii, surface_scatter


@pytest.fixture(scope="module")
def sphere_points():
    return shapes.sphere(3000, seed=1)


@pytest.fixture(scope="module")
def sphere_eigen(sphere_points):
    dens = compute_density(sphere_points)
    return dens, compute_eigen(dens, EigenParams(k=10))


# ----------------------------------------------------------------------------- radii and density


def test_radii_measure_sampling_not_the_hollow_inside():
    pts = shapes.fibonacci_sphere(10000)
    spacing = np.sqrt(4 * np.pi / 10000 * 2 / np.sqrt(3))  # hexagonal spacing, ≈ 0.038
    r = delaunay_radii(pts)
    # the literal mean over all Delaunay neighbours gives ≈ 0.22 (the inside's edges)
    assert 0.9 * spacing < r.mean() < 1.3 * spacing
    assert r.max() < 2 * spacing
    # the knn estimate agrees within 10 %
    assert abs(knn_radii(pts).mean() / r.mean() - 1) < 0.1


def test_surface_scatter_of_a_noisy_plane_matches_the_regression_residual():
    """Points on a unit square grid with Gaussian noise σ ≪ 1 across it, 13 neighbours (the point and its
    three full rings: Σ x² = 14 per axis).  The smallest eigenvalue of the neighbourhood's scatter matrix
    is the residual of the plane fitted to the 13 heights, σ² χ² with 13 − 3 = 10 degrees of freedom, so
    the median of √(λ0 / λ1) is σ √(10 / 14) (1 − 2 / 90)^{3/2} (Wilson–Hilferty's median of χ²₁₀)."""
    grid = np.stack(np.meshgrid(np.arange(80.0), np.arange(80.0)), axis=-1).reshape(-1, 2)
    sigma = 0.02
    expected = sigma * np.sqrt(10 / 14) * (1 - 2 / 90) ** 1.5
    for seed in range(3):
        noisy = np.c_[grid, np.random.default_rng(seed).normal(0.0, sigma, len(grid))]
        assert surface_scatter(noisy, 13) == pytest.approx(expected, rel=0.05)
    assert surface_scatter(np.c_[grid, np.zeros(len(grid))]) < 1e-6  # on the plane: nothing across it


def test_surface_scatter_is_scale_free_and_grows_with_the_noise(monkeypatch):
    """A clean sphere is a surface (≪ 0.5), points in a cube have no surface (≈ 0.75); noise of about one
    spacing across the sphere lands in between and above the 'auto' open-shell threshold, and the value
    neither depends on the frame, the scale or the order of the points nor on the chunking."""
    rng = np.random.default_rng(0)
    sphere = shapes.fibonacci_sphere(4000)
    spacing = np.sqrt(4 * np.pi / 4000)
    values = [surface_scatter(sphere + rng.normal(0.0, f * spacing, sphere.shape)) for f in (0.0, 0.25, 0.5, 1.0)]
    assert values[0] < 0.1 and values == sorted(values) and values[-1] > 0.5
    assert 0.65 < surface_scatter(rng.uniform(0, 1, (4000, 3))) < 0.85
    noisy = sphere + rng.normal(0.0, 0.5 * spacing, sphere.shape)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    moved = 7.5 * noisy[rng.permutation(len(noisy))] @ q.T + np.array([3.0, -1.0, 40.0])
    assert surface_scatter(moved) == pytest.approx(surface_scatter(noisy), rel=1e-6)
    # the chunked covariances against one eigen-decomposition per point (numpy's own cov)
    from scipy.spatial import cKDTree
    small = noisy[:1500]
    _, idx = cKDTree(small).query(small, k=16)
    direct = np.median([np.sqrt(max(w[0], 0) / w[1]) for w in (np.linalg.eigvalsh(np.cov(small[i].T)) for i in idx)])
    monkeypatch.setattr(radii_module, "_SCATTER_CHUNK", 97)
    assert surface_scatter(small) == pytest.approx(direct, rel=1e-9)


def test_surface_scatter_of_a_large_cloud_is_the_median_of_a_sample(monkeypatch):
    """Above 20,000 points the median is over 20,000 of them, picked in lexicographic order: the same
    value for any order of the points, and within 0.01 of the median over every point."""
    rng = np.random.default_rng(2)
    sphere = shapes.fibonacci_sphere(60000)
    noisy = sphere + rng.normal(0.0, 0.5 * np.sqrt(4 * np.pi / 60000), sphere.shape)
    sampled = surface_scatter(noisy)
    assert surface_scatter(noisy[rng.permutation(len(noisy))]) == sampled
    monkeypatch.setattr(radii_module, "_SCATTER_SAMPLE", 10**9)
    assert abs(surface_scatter(noisy) - sampled) < 0.01 and 0.2 < sampled < 0.5


def test_density_matches_direct_gaussian_sum(sphere_points):
    r = delaunay_radii(sphere_points)
    b, grid, phi = density_grid(sphere_points, r)
    rng = np.random.default_rng(0)
    idx = rng.choice(np.flatnonzero(phi.ravel() > 1e-3), 50, replace=False)
    x = grid.node_coordinates(idx)
    d2 = ((x[:, None, :] - sphere_points[None]) ** 2).sum(-1)
    direct = np.exp(-b * (d2 - r[None] ** 2)).sum(1)
    # every term below the 1e-6 cut-off is dropped; a few dozen points reach a node
    np.testing.assert_allclose(phi.ravel()[idx], direct, rtol=1e-9, atol=50e-6)
    # Ω stays clear of the three outer layers (B-spline supports and the one-ring)
    assert not (phi[:3] >= 1).any() and not (phi[-3:] >= 1).any()
    # b r̄² = b0 d_atoms²
    assert b * r.mean() ** 2 == pytest.approx(0.3875 * 2.0**2)


def test_grid_options_and_limit(sphere_points):
    r = delaunay_radii(sphere_points)
    _, g, _ = density_grid(sphere_points, r, grid=GridParams(resolution=40))
    assert max(g.shape) - 1 == pytest.approx(40 + 6, abs=1)
    _, g2, _ = density_grid(sphere_points, r, grid=GridParams(spacing=0.05))
    assert g2.spacing == 0.05
    from volseg.errors import LimitExceeded

    with pytest.raises(LimitExceeded, match="nodes"):
        density_grid(sphere_points, r, grid=GridParams(spacing=0.001, max_nodes=10_000_000))


# ----------------------------------------------------------------------------- matrices


@pytest.fixture(scope="module")
def small_system():
    pts = shapes.sphere(600, seed=2)
    dens = compute_density(pts)
    return assemble(dens.phi, dens.grid, EigenParams())


def test_matrix_properties(small_system):
    M, C = small_system.stiffness, small_system.mass
    assert abs(M - M.T).max() <= 1e-14 * abs(M).max()
    assert abs(C - C.T).max() <= 1e-14 * abs(C).max()
    one = np.ones(M.shape[0])
    assert np.abs(M @ one).max() < 1e-10 * abs(M).max()  # constants are in the kernel
    Md, Cd = M.toarray(), C.toarray()
    scipy.linalg.cholesky(Cd)  # C positive definite: raises otherwise
    ev = np.linalg.eigvalsh(Md)
    assert ev.min() > -1e-10 * ev.max()  # M positive semi-definite
    assert (ev < 1e-10 * ev.max()).sum() == 1  # exactly one zero mode on a connected shape


def test_eigenvectors_are_c_orthonormal(small_system):
    M, C = small_system.stiffness, small_system.mass
    vals, vecs, info = solve_eigenpairs(M, C, EigenParams(k=8))
    np.testing.assert_allclose(vecs.T @ (C @ vecs), np.eye(8), atol=1e-8)
    np.testing.assert_allclose(vecs.T @ (M @ vecs), np.diag(vals), atol=1e-8 * vals.max())
    # against a dense generalized solve
    dense = scipy.linalg.eigh(M.toarray(), C.toarray(), eigvals_only=True, subset_by_index=[0, 7])
    np.testing.assert_allclose(vals[1:], dense[1:], rtol=1e-6)
    assert info["max_residual"] < 1e-6


@pytest.mark.parametrize("solver", ["arpack-cholmod", "lobpcg-pardiso", "lobpcg-amg", "scipy"])
def test_solvers_agree(small_system, solver):
    ref, _, _ = solve_eigenpairs(small_system.stiffness, small_system.mass, EigenParams(k=6))
    vals, _, _ = solve_eigenpairs(small_system.stiffness, small_system.mass, EigenParams(k=6, solver=solver))
    np.testing.assert_allclose(vals[1:], ref[1:], rtol=1e-5)


@pytest.mark.parametrize("solver", ["lobpcg-pardiso", "lobpcg-amg"])
def test_lobpcg_on_a_tiny_problem_matches_the_dense_solve(solver):
    # 56 unknowns for 20 pairs: scipy's LOBPCG would switch to a dense solver that refuses the
    # deflated constant (NotImplementedError); ours solves such problems densely itself
    dens = compute_density(shapes.fibonacci_sphere(100), grid=GridParams(spacing_factor=1.5))
    system = assemble(dens.phi, dens.grid, EigenParams())
    M, C = system.stiffness, system.mass
    assert M.shape[0] < 5 * 20
    vals, vecs, _ = solve_eigenpairs(M, C, EigenParams(k=20, solver=solver))
    dense = scipy.linalg.eigh(M.toarray(), C.toarray(), eigvals_only=True, subset_by_index=[0, 19])
    np.testing.assert_allclose(vals[1:], dense[1:], rtol=1e-8)
    np.testing.assert_allclose(vecs.T @ (C @ vecs), np.eye(20), atol=1e-8)


# ----------------------------------------------------------------------------- spectra


def _sphere_checks(eig, shell):
    v = eig.eigenvalues
    l1, l2 = v[1:4], v[4:9]
    assert v[0] / v[1] < 1e-3
    assert np.ptp(l1) / l1.mean() < 0.05
    assert np.ptp(l2) / l2.mean() < 0.06
    assert l2.mean() / l1.mean() == pytest.approx(3.0, rel=0.05)
    r_eff = np.sqrt(2.0 / l1.mean())
    assert shell[0] < r_eff < shell[1]
    # the next group (l = 3, λ ≈ 6/R²) starts at mode 9: no spurious mode among the first ten
    assert v[9] / l1.mean() > 4.5
    # surface modes are mostly tangential
    assert (eig.tangential_fraction[1:] > 0.8).all()
    return l1.mean(), l2.mean()


def _shell(dens):
    r = np.linalg.norm(dens.grid.node_coordinates(np.flatnonzero(dens.omega_mask.ravel())), axis=1)
    return r.min(), r.max()


def test_sphere_spectrum_default_grid(sphere_eigen):
    dens, eig = sphere_eigen
    _sphere_checks(eig, _shell(dens))


@pytest.mark.slow
def test_sphere_spectrum_settles_on_finer_grids(sphere_points, sphere_eigen):
    dens0, eig0 = sphere_eigen
    base = _sphere_checks(eig0, _shell(dens0))
    for factor in (0.68, 0.55):  # about 2x and 4x the default nodes in Ω
        dens = compute_density(sphere_points, grid=GridParams(spacing_factor=factor))
        assert dens.stats["nodes_in_omega"] > 1.7 * dens0.stats["nodes_in_omega"]
        eig = compute_eigen(dens, EigenParams(k=10))
        fine = _sphere_checks(eig, _shell(dens))
        np.testing.assert_allclose(fine, base, rtol=0.03)


@pytest.mark.xfail(strict=True, reason="documented failure mode of the literal method: non-constant λ0, "
                   "through-thickness modes flood the spectrum (docs/method.md)")
def test_sphere_spectrum_paper_operator(sphere_points):
    dens = compute_density(sphere_points)
    eig = compute_eigen(dens, EigenParams(k=10, operator="paper"))
    _sphere_checks(eig, _shell(dens))


def test_paper_operator_has_nonconstant_first_mode(sphere_points):
    dens = compute_density(sphere_points)
    eig = compute_eigen(dens, EigenParams(k=4, operator="paper"))
    assert eig.eigenvalues[0] / eig.eigenvalues[1] > 1e-3  # volseg's basis: 1e-15
    first = eig.point_values[:, 0]
    assert np.std(first) / abs(np.mean(first)) > 1e-3  # not constant


def test_dumbbell_mode_one_separates_the_balls():
    pts = shapes.dumbbell(2500, seed=3)
    dens = compute_density(pts)
    eig = compute_eigen(dens, EigenParams(k=4))
    f1 = eig.point_values[:, 1]
    side = np.sign(pts[:, 0])
    agree = np.mean(np.sign(f1) == side)
    assert max(agree, 1 - agree) > 0.97
    # the constant mode really is constant at the points
    f0 = eig.point_values[:, 0]
    assert np.ptp(f0) < 1e-6 * abs(f0.mean())


# ----------------------------------------------------------------------------- invariances


@pytest.fixture(scope="module")
def dumbbell_base():
    pts = shapes.dumbbell(1500, seed=4)
    eig = compute_eigen(compute_density(pts), EigenParams(k=6))
    return pts, eig


def _same_up_to_sign(a, b, tol):
    for j in range(1, a.shape[1]):
        s = np.sign(a[:, j] @ b[:, j])
        np.testing.assert_allclose(a[:, j], s * b[:, j], atol=tol * np.abs(a[:, j]).max())


def test_translation_and_permutation_invariance(dumbbell_base):
    pts, eig = dumbbell_base
    perm = np.random.default_rng(5).permutation(len(pts))
    moved = pts[perm] + np.array([10.3, -4.7, 2.2])
    eig2 = compute_eigen(compute_density(moved), EigenParams(k=6))
    np.testing.assert_allclose(eig2.eigenvalues[1:], eig.eigenvalues[1:], rtol=1e-6)
    _same_up_to_sign(eig.point_values[perm], eig2.point_values, 1e-5)


def test_grid_rotation_invariance(dumbbell_base):
    pts, eig = dumbbell_base
    rot = pts[:, [1, 0, 2]] * np.array([-1.0, 1.0, 1.0])  # 90° about z
    eig2 = compute_eigen(compute_density(rot), EigenParams(k=6))
    np.testing.assert_allclose(eig2.eigenvalues[1:], eig.eigenvalues[1:], rtol=1e-6)
    _same_up_to_sign(eig.point_values, eig2.point_values, 1e-5)


def test_uniform_scaling_scales_spectrum(dumbbell_base):
    pts, eig = dumbbell_base
    s = 3.7
    eig2 = compute_eigen(compute_density(pts * s), EigenParams(k=6))
    np.testing.assert_allclose(eig2.eigenvalues[1:] * s**2, eig.eigenvalues[1:], rtol=1e-6)


def test_explicit_b_changes_the_shape(dumbbell_base):
    pts, _ = dumbbell_base
    thick = compute_density(pts, DensityParams(b=100.0))
    thin = compute_density(pts, DensityParams(b=400.0))
    assert thick.stats["nodes_in_omega"] > thin.stats["nodes_in_omega"]
    assert thick.b == 100.0


def test_gradient_energies_recombine_to_eigenvalues(small_system):
    # energies computed at the Gauss points, independently of the assembled matrix:
    # fᵀ M f = tangential + ε normal must equal λ for C-normalised eigenvectors
    vals, vecs, _ = solve_eigenpairs(small_system.stiffness, small_system.mass, EigenParams(k=6))
    tangential, normal = small_system.gradient_energies(vecs)
    np.testing.assert_allclose(tangential[1:] + small_system.normal_weight * normal[1:], vals[1:], rtol=1e-8)
    frac = small_system.tangential_fraction(vecs)
    assert np.isnan(frac[0]) and ((frac[1:] > 0) & (frac[1:] < 1)).all()


def test_irregular_sampling_keeps_one_unknown_per_node_of_omega():
    # a sphere sampled densely on one half and sparsely on the other: the sparse points' radii
    # are ~4× the dense ones', so φ peaks at ~1e10 there.  A spline of φ itself rang into stray
    # "Ω" cells far from any node of Ω (21,911 unknowns for 9,767 nodes, a near-singular factor);
    # the spline of log φ does not.
    rng = np.random.default_rng(1)
    pts = shapes.fibonacci_sphere(3000)
    pts = pts[(pts[:, 2] > 0) | (rng.random(len(pts)) < 0.06)]
    dens = compute_density(pts)
    assert dens.phi.max() > 1e9
    system = assemble(dens.phi, dens.grid, EigenParams())
    assert system.stiffness.shape[0] == dens.stats["nodes_in_omega"]
    eig = compute_eigen(dens, EigenParams(k=6))
    assert abs(eig.eigenvalues[0]) < 1e-8 * eig.eigenvalues[1]
    # modes 1–3 are three independent functions (the l = 1 group of a connected shell)
    v = eig.point_values[:, 1:4]
    assert np.linalg.matrix_rank(v, tol=1e-6 * np.abs(v).max()) == 3


@pytest.mark.parametrize("measure", ["phi", "log"])
def test_mass_of_one_is_the_weighted_volume_of_a_ball(measure):
    # one Gaussian φ = exp(−b(|x|² − r²)): Ω is the ball of radius r, ‖∇ log φ‖ = 2b|x| and
    # ‖∇φ‖ = 2b|x| φ; the basis sums to one on Ω, so 1ᵀC1 = ∫_Ω weight dx, known in closed form
    # ('log': 2πb r⁴) or by 1-D quadrature ('phi')
    from scipy.integrate import quad as integrate

    from volseg.grid import Grid

    b, r, h = 1.55, 1.0, 0.1
    n = 41
    origin = -h * (n - 1) / 2
    grid = Grid((origin,) * 3, h, (n, n, n))
    x = origin + h * np.arange(n)
    d2 = x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2
    phi = np.exp(-b * (d2 - r * r))
    system = assemble(phi, grid, EigenParams(level_measure=measure))
    one = np.ones(system.mass.shape[0])
    if measure == "log":
        expected = 2 * np.pi * b * r**4
    else:
        expected = integrate(lambda s: 2 * b * s * np.exp(b * (r * r - s * s)) * 4 * np.pi * s * s, 0, r)[0]
    assert one @ (system.mass @ one) == pytest.approx(expected, rel=0.01)
    other = "phi" if measure == "log" else "log"
    assert EigenParams(level_measure=other).effective_level_measure == other


def test_a_cloud_of_two_parts_has_two_zero_modes_and_passes_the_residual_check():
    # two spheres far apart: Ω has two parts, so λ0 = λ1 = 0 (a constant on each part).  The
    # residual ‖Mf − λCf‖ / (‖Mf‖ + ‖λCf‖) is 0/0 for such pairs and failed the job; the
    # backward error scaled by ‖M‖ and ‖C‖ is round-off
    s = shapes.fibonacci_sphere(1500)
    pts = np.concatenate([s, s * 0.8 + [6.0, 0.0, 0.0]])
    dens = compute_density(pts)
    eig = compute_eigen(dens, EigenParams(k=6))
    v = eig.eigenvalues
    assert abs(v[0]) < 1e-8 * v[2] and abs(v[1]) < 1e-8 * v[2]
    assert eig.stats["max_residual"] < 1e-8
    # each zero mode is constant on each part: the two modes span the parts' indicators
    first = np.arange(len(pts)) < len(s)
    z = eig.point_values[:, :2]
    ind = np.column_stack([first, ~first]).astype(float)
    coef, *_ = np.linalg.lstsq(ind, z, rcond=None)
    assert np.abs(ind @ coef - z).max() < 1e-6 * np.abs(z).max()


def test_the_eigen_stage_is_bitwise_repeatable():
    """Same Ω, same eigenpairs to the last bit (MKL's reproducible mode, a fixed ARPACK start).

    Without them PARDISO's multi-threaded solves and ARPACK's own start vector made every run
    differ at 1e-13 on this 17k-unknown problem, which moved segmentations between runs.
    """
    pytest.importorskip("pypardiso")
    dens = compute_density(shapes.balls_in_a_row(n=6000, count=3, seed=1))
    params = EigenParams(k=10, solver="arpack-pardiso")
    first, second = compute_eigen(dens, params), compute_eigen(dens, params)
    assert first.stats["unknowns"] > 15000  # large enough for MKL to use its threads
    assert np.array_equal(first.eigenvalues, second.eigenvalues)
    assert np.array_equal(first.node_values, second.node_values)


def _three_pieces():
    """Three spheres far apart, of 1200, 800 and 500 points (radii 1, 0.8, 0.6): masses differ."""
    return [shapes.fibonacci_sphere(1200), shapes.fibonacci_sphere(800, 0.8, (6.0, 0.0, 0.0)),
            shapes.fibonacci_sphere(500, 0.6, (0.0, 6.0, 0.0))]


def _assert_pieces_basis(values, sizes):
    """Mode 0 constant; mode 1 constant on the largest piece and one other constant on the rest;
    mode 2 zero on the largest piece — the basis of canonical_null_space, up to round-off."""
    piece = np.repeat(np.arange(len(sizes)), sizes)
    scale = np.abs(values[:, :3]).max()
    assert np.ptp(values[:, 0]) < 1e-8 * scale
    for j, constant_on in ((1, [[0], [1, 2]]), (2, [[0], [1], [2]])):
        for group in constant_on:
            assert np.ptp(values[np.isin(piece, group), j]) < 1e-6 * scale
    assert np.abs(values[piece == 0, 2]).max() < 1e-6 * scale
    assert values[piece == 0, 1][0] > 0 and values[piece == 1, 2][0] > 0


def test_the_zero_modes_of_a_cloud_in_pieces_are_the_pieces_indicators_largest_first():
    # a c-fold zero eigenvalue: the solver returns any rotation of the pieces' constants, and
    # which one turned on round-off (a PSB bearing's segmentation moved between two runs);
    # canonical_null_space fixes the basis
    parts = _three_pieces()
    dens = compute_density(np.concatenate(parts))
    eig = compute_eigen(dens, EigenParams(k=6))
    _assert_pieces_basis(eig.point_values, [len(p) for p in parts])
    assert np.all(eig.eigenvalues[:3] == 0.0) and eig.eigenvalues[3] > 0
    assert eig.stats["canonical_zero_modes"] == 3
    assert eig.stats["max_residual"] < 1e-8


def test_the_surface_zero_modes_do_not_depend_on_the_order_of_the_points():
    pytest.importorskip("robust_laplacian")
    from volseg.surface import surface_eigenpairs, surface_laplacian

    parts = _three_pieces()
    pts = np.concatenate(parts)
    perm = np.random.default_rng(3).permutation(len(pts))
    vals, vecs = surface_eigenpairs(*surface_laplacian(pts), k=6)
    pvals, pvecs = surface_eigenpairs(*surface_laplacian(pts[perm]), k=6)
    back = np.empty_like(pvecs)
    back[perm] = pvecs
    assert np.all(vals[:3] == 0.0) and np.all(pvals[:3] == 0.0)
    _assert_pieces_basis(vecs, [len(p) for p in parts])
    assert np.abs(back[:, :3] - vecs[:, :3]).max() < 1e-8 * np.abs(vecs[:, :3]).max()


def test_canonical_null_space_undoes_any_rotation_of_the_kernel_and_keeps_a_kernel_it_cannot_explain():
    from volseg.eigen import canonical_null_space

    # three path graphs of 5, 3 and 4 nodes: a 3-fold zero eigenvalue; unit mass
    blocks = []
    for n in (5, 3, 4):
        adj = sp.diags([np.ones(n - 1), np.ones(n - 1)], [-1, 1])
        blocks.append(sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj)
    stiffness, mass = sp.block_diag(blocks).tocsr(), sp.identity(12, format="csr")
    vals, vecs = scipy.linalg.eigh(stiffness.toarray())
    vals[:3] = [1e-15, -2e-16, 3e-16]
    results = []
    for seed in (0, 1):  # two different orthonormal bases of the kernel
        rot = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))[0]
        rotated = vecs.copy()
        rotated[:, :3] = vecs[:, :3] @ rot
        results.append(canonical_null_space(stiffness, mass, vals, rotated))
    (v0, f0, z0), (v1, f1, z1) = results
    assert z0 == z1 == 3 and np.all(v0[:3] == 0.0) and np.array_equal(v0[3:], vals[3:])
    assert np.allclose(f0, f1, atol=1e-12)
    assert np.allclose(f0[:, :3].T @ f0[:, :3], np.eye(3), atol=1e-12)  # still orthonormal
    assert np.allclose(f0[:, 0], 1 / np.sqrt(12))
    assert np.ptp(f0[5:, 1]) < 1e-12 and f0[0, 1] > 0  # the largest piece (5 nodes) against the rest
    assert np.abs(f0[:5, 2]).max() < 1e-12 and np.ptp(f0[8:, 2]) < 1e-12 and f0[8, 2] > 0  # then the 4-node piece
    # a connected matrix with a 2-fold kernel that is not made of pieces' constants: left alone
    q = np.linalg.qr(np.random.default_rng(2).standard_normal((6, 2)))[0]
    dense = sp.csr_matrix(np.eye(6) - q @ q.T)
    dvals, dvecs = np.linalg.eigh(dense.toarray())
    same_vals, same_vecs, z = canonical_null_space(dense, sp.identity(6, format="csr"), dvals, dvecs)
    assert z == 0 and np.array_equal(same_vecs, dvecs)
