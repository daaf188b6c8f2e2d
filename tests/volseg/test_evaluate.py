"""Issue 5: any number of regions, automatic K and modes, coherent parts, the surface baseline and the
Princeton-benchmark harness (``volseg evaluate``).

The synthetic tests use ``volseg.shapes.balls_in_a_row``: K balls on a line joined by thin bars, whose
ground truth is the ball of each point.  The benchmark tests run a few small PSB models end to end and
skip when ``../shared/data/psb`` is absent.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from volseg import shapes
from volseg.errors import VolsegError
from volseg.params import EigenParams, GridParams, SegmentationParams, Spec
from volseg.pipeline import compute_density, compute_eigen, compute_segmentation
from volseg.segment import coherent_parts, knn_graph, segment_eigenfunctions_many

from volseg_test_shared_data import shared_path


#: A grid a little coarser than the default: the tests stay fast, the balls stay resolved.
GRID = GridParams(spacing_factor=1.1)


def by_ball_accuracy(labels: np.ndarray, truth: np.ndarray) -> float:
    """Share of points whose label's majority ball is their ball, with distinct labels for distinct balls.

    Every label is matched to the ball most of its points lie on; two labels matched to the same ball
    count only once (the larger), so a K-region result must split the balls one to one to score 1.
    """
    labels = np.asarray(labels)
    best: dict[int, int] = {}
    for lab in np.unique(labels):
        counts = np.bincount(truth[labels == lab], minlength=int(truth.max()) + 1)
        ball = int(np.argmax(counts))
        best[ball] = max(best.get(ball, 0), int(counts[ball]))
    return sum(best.values()) / labels.size


@pytest.fixture(scope="module")
def chains():
    """Density and eigen stage of chains of 3, 4 and 5 balls (computed once for the module)."""
    out = {}
    for count in (3, 4, 5):
        pts = shapes.balls_in_a_row(n=900 * count, count=count, seed=count)
        dens = compute_density(pts, grid=GRID)
        out[count] = (pts, dens, compute_eigen(dens, EigenParams(k=10)))
    return out


# --------------------------------------------------------------------------- parameters


def test_regions_and_modes_validate_and_serialise():
    for regions in (2, 3, 7, 64, "auto"):
        spec = Spec.model_validate({"segmentation": {"regions": regions}})
        again = Spec.model_validate_json(spec.model_dump_json())
        assert again == spec and again.segmentation.regions == regions
    assert SegmentationParams().modes == "auto" and SegmentationParams(modes=None).modes == "auto"
    assert SegmentationParams(regions=2).effective_modes == [1]
    assert SegmentationParams(regions=4).effective_modes == [1, 2]
    assert SegmentationParams(regions=5).effective_modes is None  # depends on the eigen stage
    for bad in (1, 0, 65, "three", True, 2.5):
        with pytest.raises(ValueError) as info:
            SegmentationParams(regions=bad)
        assert info.value.errors()[0]["loc"] == ("regions",)
    with pytest.raises(ValueError):
        SegmentationParams(regions=3, weights=[1, 1, 1])  # weights are for Algorithms 1 and 2
    with pytest.raises(ValueError):
        Spec.model_validate({"eigen": {"k": 4}, "segmentation": {"modes": [5]}})
    assert Spec.model_validate({"eigen": {"k": 4}, "segmentation": {"regions": 9}}).segmentation.regions == 9


# --------------------------------------------------------------------------- any K, auto K


@pytest.mark.parametrize("count", [3, 4, 5])
def test_any_k_gives_k_regions_one_per_ball(chains, count):
    pts, dens, eig = chains[count]
    res = compute_segmentation(dens, eig, SegmentationParams(regions=count, algorithm="recursive"))
    truth = shapes.ball_of(pts, count)
    assert len(res.regions) == count and np.unique(res.labels).size == count
    assert res.stop_reason == "regions" and res.stats["algorithm"] == "recursive"
    assert by_ball_accuracy(res.labels, truth) >= 0.9
    assert res.stats["parts"] == count  # every region one coherent part


def test_paper_algorithms_stay_for_two_and_four(chains):
    pts, dens, eig = chains[4]
    two, four = segment_eigenfunctions_many(dens, eig, SegmentationParams(), [2, 4])
    assert two.stats["algorithm"] == "paper" and two.modes == [1] and len(two.regions) == 2
    assert four.stats["algorithm"] == "paper" and four.modes == [1, 2] and len(four.regions) == 4
    assert by_ball_accuracy(four.labels, shapes.ball_of(pts, 4)) >= 0.9


def test_auto_k_finds_the_balls_on_the_eigenfunctions_alone(chains):
    for count in (3, 4, 5):
        pts, dens, eig = chains[count]
        res = compute_segmentation(dens, eig, SegmentationParams(regions="auto", thickness_weight=0))
        assert res.stop_reason == "auto" and not res.stats["thickness"]["enabled"]
        assert len(res.regions) == count, (count, res.stats["split_gains"])
        assert by_ball_accuracy(res.labels, shapes.ball_of(pts, count)) >= 0.9


@pytest.mark.parametrize("measure, weight, smoothing, diameter", [
    # the median over Ω is a ball's: the filled ball's diameter, 2 plus the shell's thickness
    ("local", 3.0, 20, (2.0, 2.8)),
    # 2 cos(0.5) ≈ 1.76 less a part of the shell's thickness
    ("shape-diameter", 2.0, 10, (1.4, 1.9)),
])
def test_auto_k_with_the_thickness_finds_the_balls_and_the_bars(chains, measure, weight, smoothing, diameter):
    """Balls of radius 1 joined by bars of radius 0.25: the thickness makes every bar a part of its own."""
    params = SegmentationParams(regions="auto", thickness_measure=measure, thickness_weight=weight,
                                thickness_smoothing=smoothing)
    for count in (3, 4, 5):
        pts, dens, eig = chains[count]
        res = compute_segmentation(dens, eig, params)
        th = res.stats["thickness"]
        assert th["applied"] and th["measure"] == measure
        assert th["weight"] == weight and th["smoothing"] == smoothing
        assert diameter[0] < th["median_diameter"] < diameter[1]
        assert len(res.regions) == 2 * count - 1, (count, [r["points"] for r in res.regions])
        radial = np.hypot(pts[:, 1], pts[:, 2])
        on_bar = [np.mean(radial[res.labels == r["label"]] < 0.4) for r in res.regions]
        bars = [r for r, share in zip(res.regions, on_bar) if share > 0.9]
        assert len(bars) == count - 1 and all(r["points"] > 0 for r in bars)
        balls = np.isin(res.labels, [r["label"] for r in res.regions if r not in bars])
        truth = shapes.ball_of(pts, count)
        assert by_ball_accuracy(res.labels[balls], truth[balls]) >= 0.95


def test_many_shares_one_hierarchy_and_matches_single_runs(chains):
    pts, dens, eig = chains[5]
    params = SegmentationParams(algorithm="recursive")
    many = segment_eigenfunctions_many(dens, eig, params, [3, 5, "auto"])
    for regions, res in zip([3, 5, "auto"], many):
        single = compute_segmentation(dens, eig, params.model_copy(update={"regions": regions}))
        assert np.array_equal(single.labels, res.labels)
    assert [len(r.regions) for r in many[:2]] == [3, 5]


def test_the_pruned_search_for_the_best_split_is_the_exhaustive_one_with_fewer_solves(chains, monkeypatch):
    # a split never gains more than its region's data term, so regions whose term is below the best
    # gain found need no solve; the hierarchy, the automatic K and the deep partition of the
    # sub-parts (here at most 24 regions) must be exactly those of the exhaustive search
    from volseg.segment.hierarchy import _RecursiveSplitter

    _, dens, eig = chains[5]
    params = SegmentationParams(algorithm="recursive", sub_part_max_regions=24)
    requests = [2, 7, 12, "auto"]
    pruned = segment_eigenfunctions_many(dens, eig, params, requests)
    monkeypatch.setattr(_RecursiveSplitter, "prune", False)
    exhaustive = segment_eigenfunctions_many(dens, eig, params, requests)
    for a, b in zip(pruned, exhaustive):
        assert np.array_equal(a.labels, b.labels) and np.array_equal(a.node_labels, b.node_labels)
        assert a.stats["split_gains"] == b.stats["split_gains"]
    assert pruned[-1].stats["sub_parts"]["deep_regions"] == exhaustive[-1].stats["sub_parts"]["deep_regions"]
    assert pruned[-1].stats["split_solves"] < 0.8 * exhaustive[-1].stats["split_solves"]


# --------------------------------------------------------------------------- coherent parts


def _two_halves_with_islands(seed=0):
    rng = np.random.default_rng(seed)
    pts = shapes.sphere(3000, seed=seed)
    truth = (pts[:, 0] > 0).astype(np.int64)
    labels = truth.copy()
    # stray single points and one island of ~15 points on the wrong side
    stray = rng.choice(np.flatnonzero(pts[:, 0] < -0.3), 12, replace=False)  # away from the cut
    labels[stray] = 1
    centre = pts[np.flatnonzero(truth == 1)[0]]
    island = np.argsort(np.linalg.norm(pts - centre, axis=1))[:15]
    labels[island] = 2
    return pts, truth, labels, stray, island


def test_cleanup_merges_islands_into_their_surroundings():
    pts, truth, labels, stray, island = _two_halves_with_islands()
    graph = knn_graph(pts, 8)
    cleaned, info = coherent_parts(labels, graph, min_points=30)
    assert np.array_equal(cleaned, truth)
    assert info["pieces"] == 2 and info["merged_points"] == len(stray) + len(island)
    assert info["merged_pieces"] >= len(stray) // 2  # neighbouring strays may form one piece
    # nothing to do: unchanged
    again, info2 = coherent_parts(cleaned, graph, min_points=30)
    assert np.array_equal(again, cleaned) and info2["merged_points"] == 0


def test_cleanup_of_islands_keeps_a_small_region_that_is_one_piece():
    """islands_only: the strays go, a small label that is one piece (the 15-point island) stays."""
    pts, truth, labels, stray, island = _two_halves_with_islands()
    graph = knn_graph(pts, 8)
    cleaned, info = coherent_parts(labels, graph, min_points=30, islands_only=True)
    expected = truth.copy()
    expected[island] = 2
    assert np.array_equal(cleaned, expected)
    assert info["pieces"] == 3 and info["merged_points"] == len(stray)
    everything, _ = coherent_parts(labels, graph, min_points=30)  # the default merges it too
    assert np.array_equal(everything, truth)


def test_cleanup_keeps_a_separate_piece_of_the_cloud():
    pts, truth, labels, _, _ = _two_halves_with_islands(1)
    far = shapes.sphere(20, seed=3) * 0.05 + np.array([5.0, 0.0, 0.0])  # a small, separate cluster
    pts2 = np.vstack([pts, far])
    labels2 = np.concatenate([truth, np.full(20, 7)])
    cleaned, info = coherent_parts(labels2, knn_graph(pts2, 8), min_points=30)
    assert np.array_equal(cleaned, labels2) and info["pieces"] == 3


def test_cleanup_is_reported_and_can_be_switched_off(chains):
    pts, dens, eig = chains[3]
    on = compute_segmentation(dens, eig, SegmentationParams(regions=3))
    cl = on.stats["cleanup"]
    assert cl["enabled"] and cl["min_points"] == int(np.ceil(0.01 * len(pts))) and cl["knn"] == 8
    assert on.stats["parts"] == sum(r["parts"] for r in on.regions) == 3
    off = compute_segmentation(dens, eig, SegmentationParams(regions=3, cleanup=False))
    assert not off.stats["cleanup"]["enabled"] and off.stats["cleanup"]["merged_points"] == 0
    assert off.stats["parts"] >= on.stats["parts"]


# --------------------------------------------------------------------------- surface baseline


def test_surface_method_eigenpairs_and_segmentation():
    pts = shapes.balls_in_a_row(n=2700, count=3, seed=3)
    dens = compute_density(pts, grid=GRID)
    eig = compute_eigen(dens, EigenParams(k=8, method="surface"))
    assert eig.stats["method"] == "surface"
    vals = eig.eigenvalues
    assert np.all(np.diff(vals) >= 0) and abs(vals[0]) < 1e-6 * vals[1]
    assert eig.point_values.shape == (len(pts), 8) and eig.node_values.shape == (eig.omega_index.size, 8)
    assert np.all(np.isnan(eig.tangential_fraction))
    # the constant mode is constant; mode 1 separates the two end balls
    assert np.ptp(eig.point_values[:, 0]) < 1e-6 * np.abs(eig.point_values[:, 0]).max()
    truth = shapes.ball_of(pts, 3)
    f1 = eig.point_values[:, 1]
    assert np.sign(np.median(f1[truth == 0])) == -np.sign(np.median(f1[truth == 2]))
    res = compute_segmentation(dens, eig, SegmentationParams(regions=3))
    assert len(res.regions) == 3 and by_ball_accuracy(res.labels, truth) >= 0.9


def test_surface_method_on_fewer_points_than_its_neighbours_is_a_clear_error():
    """robust_laplacian's 'k+1 is greater than number of points' used to reach the user as a traceback
    (an internal error in a job); it is now the input's error, naming both numbers."""
    from volseg.errors import DegenerateInput

    rng = np.random.default_rng(4)
    pts = rng.standard_normal((40, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    dens = compute_density(pts)
    with pytest.raises(DegenerateInput, match="take 60 neighbours of every point, but the cloud has only 40") as info:
        compute_eigen(dens, EigenParams(k=4, method="surface", surface_neighbors=60))
    assert info.value.to_dict()["code"] == "degenerate_input"
    eig = compute_eigen(dens, EigenParams(k=4, method="surface", surface_neighbors=20))  # below 40: solved
    assert abs(eig.eigenvalues[0]) < 1e-6 * eig.eigenvalues[1] and np.all(np.diff(eig.eigenvalues) >= 0)


# --------------------------------------------------------------------------- benchmark harness


def test_noise_is_deterministic_and_scaled():
    from volseg.evaluate import noisy_points

    pts = shapes.balls_in_a_row(n=2000, count=2)
    diag = np.linalg.norm(np.ptp(pts, axis=0))
    a, b = noisy_points(pts, 0.01, seed=4), noisy_points(pts, 0.01, seed=4)
    assert np.array_equal(a, b) and not np.array_equal(a, noisy_points(pts, 0.01, seed=5))
    assert abs(np.std(a - pts) / diag - 0.01) < 0.001
    assert noisy_points(pts, 0.0) is not None and np.array_equal(noisy_points(pts, 0.0), pts)


def test_rotation_is_a_seeded_rigid_turn_about_the_centroid():
    from scipy.spatial.distance import pdist

    from volseg.evaluate import rotated_points

    pts = shapes.balls_in_a_row(n=600, count=3)
    a, b = rotated_points(pts, 7), rotated_points(pts, 7)
    assert np.array_equal(a, b) and not np.allclose(a, rotated_points(pts, 8))
    assert np.array_equal(rotated_points(pts, None), pts)
    # rigid: every distance and the centroid kept, and the map a proper rotation (no mirror), not the identity
    assert np.allclose(pdist(a), pdist(pts)) and np.allclose(a.mean(axis=0), pts.mean(axis=0))
    centred = pts - pts.mean(axis=0)
    turn, *_ = np.linalg.lstsq(centred, a - a.mean(axis=0), rcond=None)
    assert np.allclose(turn.T @ turn, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(turn), 1.0)
    assert np.degrees(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1, 1))) > 1.0


def test_benchmark_points_add_the_noise_then_turn_per_model():
    from volseg.evaluate import BenchmarkConfig, benchmark_points, load_models, noisy_points, rotated_points

    model = load_models(shared_path("psb"), ["52"])[0]
    plain = benchmark_points(model, BenchmarkConfig())
    assert np.array_equal(plain, model.mesh.vertices)
    noisy = benchmark_points(model, BenchmarkConfig(noise=0.01, seed=3))
    assert np.array_equal(noisy, noisy_points(model.mesh.vertices, 0.01, 3 + 52))
    turned = benchmark_points(model, BenchmarkConfig(noise=0.01, seed=3, rotation=5))
    assert np.allclose(turned, rotated_points(noisy, 5 + 52))
    assert BenchmarkConfig(rotation=5).to_dict()["rotation"] == 5 and BenchmarkConfig().to_dict()["rotation"] is None


def test_holes_take_the_points_near_their_centres_and_their_vertices_the_nearest_label():
    """--holes: the points within the radius (a fraction of the bounding-box diagonal) of any of the seeded
    centres are gone — checked against every pairwise distance — the same seed punches the same holes,
    and every vertex takes the label of the nearest point left (its own where it is kept)."""
    from scipy.spatial.distance import cdist

    from volseg.evaluate import BenchmarkConfig, benchmark_cloud, holed_points, load_models

    model = load_models(shared_path("psb"), ["52"])[0]
    vertices = model.mesh.vertices
    diag = np.linalg.norm(np.ptp(vertices, axis=0))
    kept = holed_points(vertices, 3, 0.05, seed=52)
    assert np.array_equal(kept, holed_points(vertices, 3, 0.05, seed=52))
    assert not np.array_equal(kept, holed_points(vertices, 3, 0.05, seed=53))
    assert np.array_equal(holed_points(vertices, 0, 0.05), np.arange(len(vertices)))
    rng = np.random.default_rng(52)  # the centres: three of the points, drawn with the seed
    centres = vertices[rng.choice(len(vertices), size=3, replace=False)]
    near = cdist(vertices, centres).min(axis=1) <= 0.05 * diag
    assert np.array_equal(np.flatnonzero(~near), kept) and 0 < near.sum() < len(vertices) // 2
    gone = np.flatnonzero(near)
    config = BenchmarkConfig(holes=3, hole_radius=0.05, seed=0)  # model 52: seed 0 + 52
    points, vertex_point, in_holes = benchmark_cloud(model, config)
    assert np.array_equal(points, vertices[kept]) and in_holes == gone.size
    assert np.array_equal(vertex_point[kept], np.arange(kept.size))
    assert np.array_equal(vertex_point[gone], cdist(vertices[gone], points).argmin(axis=1))
    assert config.to_dict()["holes"] == 3 and "holes" not in BenchmarkConfig().to_dict()
    for bad in ({"holes": -1}, {"hole_radius": 0.0}, {"hole_radius": float("nan")}):
        with pytest.raises(ValueError, match="holes must be >= 0"):
            BenchmarkConfig(**bad)


def test_a_sphere_with_a_hole_is_measured_as_the_ball_it_bounds():
    """A unit sphere's points with the cap z > 0.9 taken (an opening of radius 0.44, six grid spacings):
    its shell leaks, a ball of a few spacings does not pass the hole, and the local thickness is the
    ball's, 2R = 2 (to the measure's level factor), as on the closed sphere — not the shell's few
    spacings an open shell gets."""
    sphere = shapes.sphere(2500, seed=3)
    dens = compute_density(sphere[sphere[:, 2] < 0.9])
    stats = compute_segmentation(dens, compute_eigen(dens, EigenParams(k=8)), SegmentationParams(regions="auto")).stats
    th = stats["thickness"]
    assert th["applied"] and th["enclosed"] is True and th["sealed_radius"] in (4, 6, 8)
    assert th["enclosed_fraction"] > 0.5 and 1.7 < th["median_diameter"] < 2.2


def test_negative_seeds_are_refused_before_any_model_runs(tmp_path, capsys):
    from volseg.cli import main
    from volseg.evaluate import BenchmarkConfig

    for bad in ({"rotation": -1}, {"seed": -3}):
        with pytest.raises(ValueError, match="must be >= 0"):
            BenchmarkConfig(**bad)
    assert BenchmarkConfig(seed=0, rotation=0).rotation == 0
    psb = tmp_path / "psb"
    psb.mkdir()
    (psb / "models.csv").write_text("model_id,category\n")
    for flag in (["--rotate", "-1"], ["--seed", "-3"]):
        assert main(["evaluate", "--psb", str(psb), *flag]) == 2
        assert "must be >= 0" in capsys.readouterr().err


def test_bad_noise_unknown_models_and_no_jobs_are_refused_before_any_model_runs(tmp_path, capsys):
    """A negative noise used to score the clean points silently, a NaN to fail every model one by one,
    an unknown model id to end in a traceback, --jobs 0 to be taken and an output path with a file in the
    way to fail after the whole run: each is now a one-line error
    (exit status 2), checked before a model is read — this PSB folder has a models.csv and no meshes."""
    from volseg.cli import main
    from volseg.evaluate import BenchmarkConfig, run_benchmark

    for bad in (-0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="noise must be a finite fraction"):
            BenchmarkConfig(noise=bad)
    assert BenchmarkConfig(noise=0.0).noise == 0.0
    psb = tmp_path / "psb"
    psb.mkdir()
    (psb / "models.csv").write_text("model_id,category\n52,Glasses\n")
    for noise in ("-1", "nan"):
        assert main(["evaluate", "--psb", str(psb), "--noise", noise]) == 2
        assert "noise must be a finite fraction" in capsys.readouterr().err
    with pytest.raises(VolsegError, match="models not in .*: 99999, 7") as info:
        run_benchmark(psb, BenchmarkConfig(), ids=["52", "99999", "7"])
    assert info.value.code == "unknown_model"
    assert main(["evaluate", "--psb", str(psb), "--models", "52,99999", "--jobs", "2"]) == 2
    err = capsys.readouterr().err
    assert "volseg evaluate: error: models not in" in err and "99999" in err and "Traceback" not in err
    in_the_way = tmp_path / "afile"
    in_the_way.write_text("")
    for output in (["-o", str(in_the_way / "r.json")], ["--pictures", str(in_the_way / "png")]):
        assert main(["evaluate", "--psb", str(psb), "--models", "52", *output]) == 2
        assert f"{in_the_way} is a file, not a folder" in capsys.readouterr().err
    # the pictures' models are drawn after the run: an unknown one is refused before it
    assert main(["evaluate", "--psb", str(psb), "--models", "52", "--pictures", str(tmp_path / "png"),
                 "--picture-models", "52,424242"]) == 2
    assert "models not in" in (err := capsys.readouterr().err) and "424242" in err and "Traceback" not in err
    for jobs in ("0", "-3", "two"):
        with pytest.raises(SystemExit) as exit_info:
            main(["evaluate", "--psb", str(psb), "--jobs", jobs])
        assert exit_info.value.code == 2
        assert "--jobs" in capsys.readouterr().err


def _human_reference(model_id: str) -> dict:
    path = shared_path("psb", "reference_metrics", "summary_by_model.csv")
    with open(path, newline="") as fh:
        return {r["kind"]: r for r in csv.DictReader(fh) if r["model_id"] == model_id}


def test_label_transfer_reproduces_a_human_segmentation():
    """Vertex labels taken from a human segmentation, carried back to faces, score almost 0 against it."""
    from volseg.evaluate import face_segmentation, load_models, score_segmentation
    from volseg.metrics import MeshMetricsContext

    model = load_models(shared_path("psb"), ["52"])[0]
    mesh, human = model.mesh, model.human[0]
    # each vertex takes the label most of its faces carry
    votes = np.zeros((mesh.n_vertices, int(human.max()) + 1))
    np.add.at(votes, (mesh.faces.ravel(), np.repeat(human, 3)), 1.0)
    faces = face_segmentation(mesh, votes.argmax(axis=1))
    (row,) = score_segmentation(MeshMetricsContext(mesh), faces, [human])
    assert row["RI_error"] < 0.02 and row["HD"] < 0.02 and row["CD"] < 0.05


@pytest.fixture(scope="module")
def glasses_and_hand(tmp_path_factory):
    from volseg.evaluate import BenchmarkConfig, run_benchmark

    psb = shared_path("psb")
    cache = tmp_path_factory.mktemp("cache")
    result = run_benchmark(psb, BenchmarkConfig(), ids=["52", "200"], cache_dir=cache)
    return psb, cache, result


def test_benchmark_models_end_to_end(glasses_and_hand):
    psb, cache, result = glasses_and_hand
    assert [m["model_id"] for m in result["models"]] == ["52", "200"]
    for rec in result["models"]:
        assert "error" not in rec, rec
        ref = _human_reference(rec["model_id"])
        none, every = ref["none"], ref["every"]
        auto = rec["auto"]
        # K chosen by the method: between 2 and max_regions, and the scores far better than the trivial ones
        assert 2 <= auto["regions"] <= 12 and auto["segments"] >= auto["parts"] >= 2
        m = auto["metrics"]
        assert m["RI_error"] < 0.3 and m["RI_error"] < float(none["RI_error"]) and m["RI_error"] < float(every["RI_error"])
        assert m["HD"] < 0.3 and m["HD"] < float(none["HD"]) and m["HD"] < float(every["HD"])
        assert m["CD"] is not None and 0 < m["CD"] < float(every["CD"])
        # by segmentation: one request per distinct human K, scored once per human segmentation
        by = rec["by-segmentation"]
        assert sorted({r["K"] for r in by["requests"]}) == sorted(set(rec["human"]))
        assert [p["K"] for p in by["per_segmentation"]] == rec["human"]
        assert all(r["regions"] == r["K"] for r in by["requests"] if r["K"] <= 12)
        assert by["metrics"]["RI_error"] < 0.3 and by["metrics"]["HD"] < 0.3
    summary = result["summary"]["auto"]["all"]
    means = np.mean([r["auto"]["metrics"]["RI_error"] for r in result["models"]])
    assert summary["models"] == 2 and abs(summary["RI_error"] - means) < 1e-12
    assert set(result["summary"]["auto"]["by_category"]) == {"Glasses", "Hand"}
    assert result["human"]["models"] == 2


def test_benchmark_rerun_uses_the_cache(glasses_and_hand):
    from volseg.evaluate import BenchmarkConfig, run_benchmark

    psb, cache, first = glasses_and_hand
    again = run_benchmark(psb, BenchmarkConfig(protocols=("auto",)), ids=["52"], cache_dir=cache)
    rec = again["models"][0]
    assert rec["eigen"]["cached"] and rec["eigen"]["key"] == first["models"][0]["eigen"]["key"]
    # a model named twice is scored once, so it does not weigh twice in the averages
    twice = run_benchmark(psb, BenchmarkConfig(protocols=("auto",)), ids=["52", "52"], cache_dir=cache)
    assert [m["model_id"] for m in twice["models"]] == ["52"] and twice["summary"]["auto"]["all"]["models"] == 1
    assert rec["auto"]["metrics"] == first["models"][0]["auto"]["metrics"]
    assert rec["seconds"]["stages"] < 5


def test_parallel_models_run_in_fresh_processes_and_score_as_in_one(glasses_and_hand, monkeypatch):
    """--jobs > 1 spawns its processes rather than forking them: a fork copies the parent as it is (its
    threads' locks held, as in the CI run of 2026-12-24 that hung in the 38-model figure check under a
    pytest-xdist worker), a spawned process imports volseg afresh. Seen here: a parent whose
    ``evaluate_model`` is broken still gets the real scores back from its two processes."""
    import volseg.evaluate as ev

    psb, cache, first = glasses_and_hand

    def broken(*args, **kwargs):
        raise RuntimeError("the parent's state reached a child")

    monkeypatch.setattr(ev, "evaluate_model", broken)
    assert "error" in ev.run_benchmark(psb, ev.BenchmarkConfig(), ids=["52"], cache_dir=cache)["models"][0]
    both = ev.run_benchmark(psb, ev.BenchmarkConfig(), ids=["52", "200"], cache_dir=cache, jobs=2)
    assert [m["model_id"] for m in both["models"]] == ["52", "200"]
    for rec, alone in zip(both["models"], first["models"]):
        assert "error" not in rec, rec
        for key in ("metrics", "regions", "parts", "segments", "region_points"):
            assert rec["auto"][key] == alone["auto"][key], key
        assert rec["by-segmentation"]["metrics"] == alone["by-segmentation"]["metrics"]


def test_a_stage_cached_by_another_revision_of_its_numerics_is_computed_again(glasses_and_hand, monkeypatch):
    """The eigen key hashes STAGE_REVISIONS['eigen'], so a cache (or a service's store) filled by a version
    whose eigen stage gave other results is not read as this one's."""
    import volseg.params as params
    from volseg.evaluate import BenchmarkConfig, run_benchmark

    psb, cache, first = glasses_and_hand
    monkeypatch.setitem(params.STAGE_REVISIONS, "eigen", params.STAGE_REVISIONS["eigen"] + "-next")
    rec = run_benchmark(psb, BenchmarkConfig(protocols=("auto",)), ids=["52"], cache_dir=cache)["models"][0]
    assert not rec["eigen"]["cached"] and rec["eigen"]["key"] != first["models"][0]["eigen"]["key"]
    assert rec["auto"]["metrics"] == first["models"][0]["auto"]["metrics"]  # the same numerics, computed again


def test_evaluate_command_line(glasses_and_hand, tmp_path, capsys):
    from volseg.cli import main

    psb, cache, first = glasses_and_hand
    out = tmp_path / "result.json"
    code = main(["evaluate", "--psb", str(psb), "--models", "52", "--protocol", "auto",
                 "--cache-dir", str(cache), "-o", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "Rand Index" in printed and "Hamming" in printed and "paper, Table 3" in printed
    doc = json.loads(out.read_text())
    assert doc["summary"]["auto"]["all"]["RI_error"] == pytest.approx(first["models"][0]["auto"]["metrics"]["RI_error"])
    assert doc["config"]["method"] == "volumetric" and doc["models"][0]["eigen"]["cached"]


def test_evaluate_rotate_turns_the_models_and_scores_the_same_vertices(glasses_and_hand, tmp_path, capsys):
    """--rotate: other points for the stages (another cache key), the labels still on the mesh's own vertices
    (a rotated Glasses 52 scores like the upright one, far better than the trivial segmentations)."""
    from volseg.cli import main

    psb, cache, first = glasses_and_hand
    out = tmp_path / "rotated.json"
    code = main(["evaluate", "--psb", str(psb), "--models", "52", "--protocol", "auto", "--rotate", "3",
                 "--cache-dir", str(cache), "-o", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "| volseg volumetric, auto, rotated (seed 3)" in printed
    result = json.loads(out.read_text())
    assert result["config"]["rotation"] == 3
    rec, upright = result["models"][0], first["models"][0]
    assert rec["eigen"]["key"] != upright["eigen"]["key"]
    ref = _human_reference("52")
    m = rec["auto"]["metrics"]
    assert m["RI_error"] < 0.3 and m["RI_error"] < float(ref["none"]["RI_error"]) and m["RI_error"] < float(ref["every"]["RI_error"])
    assert abs(m["RI_error"] - upright["auto"]["metrics"]["RI_error"]) < 0.15


def test_evaluate_takes_the_segment_commands_options(glasses_and_hand, tmp_path):
    """`volseg evaluate` and `volseg segment` share their segmentation options: the run records what was asked."""
    import argparse

    from volseg import cli_core
    from volseg.cli import main

    psb, cache, _ = glasses_and_hand
    options = ["--modes", "1,2,3", "--mode-weighting", "none", "--split-threshold", "0.2", "--mu", "5",
               "--max-iter", "40", "--cleanup-fraction", "0.02", "--init", "kmeans", "--thickness-weight", "0.5",
               "--thickness-smoothing", "3", "--cleanup-scope", "all"]
    out = tmp_path / "result.json"
    assert main(["evaluate", "--psb", str(psb), "--models", "52", "--protocol", "auto", "--cache-dir", str(cache),
                 "-o", str(out), *options]) == 0
    recorded = SegmentationParams(**json.loads(out.read_text())["config"]["segmentation"])
    parser = argparse.ArgumentParser()
    cli_core.add_segment_options(parser)
    # the one default that differs: the benchmark runs recursive splits for every K (BENCHMARK_SEGMENTATION)
    expected = cli_core.segment_params(parser.parse_args(["--regions", "auto", "--algorithm", "recursive", *options]))
    assert recorded == expected and recorded.algorithm == "recursive"
    assert recorded.modes == [1, 2, 3] and recorded.mode_weighting == "none" and recorded.mu == 5.0
    assert recorded.thickness_weight == 0.5 and recorded.thickness_smoothing == 3 and recorded.cleanup_scope == "all"
    assert recorded != SegmentationParams(regions="auto")
    doc = json.loads(out.read_text())
    assert doc["models"][0]["auto"]["modes"] == [1, 2, 3]


def test_by_segmentation_gets_every_human_k_from_the_hierarchy(tmp_path, capsys):
    """The benchmark's K = 4 comes from the recursive hierarchy: on Bearing 353 (13 human segmentations, all
    of 4 segments) the paper's Algorithm 2 leaves a phase empty and returns 3 regions."""
    from volseg.evaluate import BENCHMARK_SEGMENTATION, BenchmarkConfig, StageCache, evaluate_model, load_models
    from volseg.cli import main

    psb = shared_path("psb")
    model = load_models(psb, ["353"])[0]
    assert set(model.human_segment_counts) == {4}
    cache = StageCache(tmp_path / "cache")
    default = evaluate_model(model, BenchmarkConfig(protocols=("by-segmentation",)), cache)
    assert [(r["K"], r["regions"]) for r in default["by-segmentation"]["requests"]] == [(4, 4)]
    paper = BenchmarkConfig(protocols=("by-segmentation",),
                            segmentation=BENCHMARK_SEGMENTATION.model_copy(update={"algorithm": "paper"}))
    literal = evaluate_model(model, paper, cache)
    assert [(r["K"], r["regions"]) for r in literal["by-segmentation"]["requests"]] == [(4, 3)]
    # the command line's default is the benchmark's, and --algorithm paper selects Algorithms 1 and 2
    for extra, algorithm in (([], "recursive"), (["--algorithm", "paper"], "paper")):
        out = tmp_path / f"{algorithm}.json"
        assert main(["evaluate", "--psb", str(psb), "--models", "353", "--protocol", "by-segmentation",
                     "--cache-dir", str(tmp_path / "cache"), "-o", str(out), *extra]) == 0
        doc = json.loads(out.read_text())
        assert doc["config"]["segmentation"]["algorithm"] == algorithm
        regions = doc["models"][0]["by-segmentation"]["requests"][0]["regions"]
        assert regions == (4 if algorithm == "recursive" else 3)
        # the printed table says when K = 2 and 4 were not the hierarchy's
        assert ("Algorithms 1/2 for K = 2, 4" in capsys.readouterr().out) == (algorithm == "paper")


def test_surface_method_on_a_benchmark_model(glasses_and_hand):
    from volseg.evaluate import BenchmarkConfig, evaluate_model, load_models

    psb, cache, _ = glasses_and_hand
    model = load_models(psb, ["52"])[0]
    config = BenchmarkConfig(eigen=BenchmarkConfig().eigen.model_copy(update={"method": "surface"}))
    rec = evaluate_model(model, config)
    ref = _human_reference("52")
    assert rec["auto"]["metrics"]["RI_error"] < float(ref["none"]["RI_error"])
    assert rec["by-segmentation"]["metrics"]["HD"] < float(ref["none"]["HD"])


def test_segment_command_any_k_and_auto_report_coherent_parts(tmp_path):
    import subprocess
    import sys

    import plyfile

    sample = Path(__file__).resolve().parents[2] / "samples" / "dumbbell.ply"
    common = ["--spacing-factor", "1.5", "--k", "6"]
    out = tmp_path / "three.ply"
    r = subprocess.run([sys.executable, "-m", "volseg.cli", "segment", str(sample), "-o", str(out), "--regions", "3",
                        *common], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("3 regions") and "3 coherent parts" in r.stdout and "clean-up merged" in r.stdout
    labels = plyfile.PlyData.read(str(out))["vertex"]["label"]
    assert np.unique(labels).size == 3
    r = subprocess.run([sys.executable, "-m", "volseg.cli", "segment", str(sample), "-o", str(out), "--regions", "1",
                        *common], capture_output=True, text=True, timeout=600)
    assert r.returncode == 2 and "regions must be an integer from 2 to 64 or 'auto'" in r.stderr


@pytest.mark.parametrize("measure,open_shell", [("local", "as-filled"), ("local", "skip"),
                                                ("shape-diameter", "as-filled")])
def test_open_shell_thickness_and_refinement(measure, open_shell):
    """A hemisphere's shell encloses nothing.  With open_shell 'as-filled' Ω itself is the filled shape: the
    local thickness is the shell's (a few spacings, against the closed sphere's 2R = 2) and the refinement
    runs on Ω's normals; with 'skip' both are left out with a reason; the shape diameter needs an
    enclosed solid for its rays either way.  The closed sphere encloses one and gets both."""
    sphere = shapes.sphere(2500, seed=3)
    params = SegmentationParams(regions="auto", thickness_measure=measure, open_shell=open_shell)
    for points, closed in ((sphere[sphere[:, 2] > 0.1], False), (sphere, True)):
        dens = compute_density(points)
        eig = compute_eigen(dens, EigenParams(k=8))
        stats = compute_segmentation(dens, eig, params).stats
        th, rf = stats["thickness"], stats["refine"]
        assert th["enabled"] and th["measure"] == measure and th["open_shell"] == open_shell
        assert th["enclosed"] is closed
        uses_omega = measure == "local" and open_shell == "as-filled"
        assert th["applied"] is (closed or uses_omega)
        if closed and measure == "local":
            assert 1.8 < th["median_diameter"] < 2.2
        elif uses_omega:
            spacing = float(eig.grid.spacing)
            assert th["median_diameter"] < 8 * spacing < 0.7  # the shell's thickness, not the shape's
        elif not closed:
            assert "encloses nothing" in th["reason"]
        if stats["regions_found"] > 1:
            assert rf["applied"] is (closed or open_shell == "as-filled")
            if not rf["applied"]:
                assert "encloses nothing" in rf["reason"]


def test_open_shell_auto_tells_a_clean_open_surface_from_scattered_points():
    """open_shell 'auto' (the default) decides by the points' surface scatter where Ω encloses nothing.  The
    clean hemisphere is an open surface (scatter ≪ 0.5): 'skip', the same labels as asking for it.  With
    Gaussian noise of one point spacing the points scatter off their surface (> 0.5), as in a noisy thin
    wall the shell fills: 'as-filled', the thickness channel and the refinement applied, the same labels as
    asking for 'as-filled'.  On the closed sphere nothing is decided and nothing is reported."""
    sphere = shapes.sphere(2500, seed=3)
    spacing = float(np.sqrt(4 * np.pi / 2500))
    hemisphere = sphere[sphere[:, 2] > 0.1]
    noisy = hemisphere + np.random.default_rng(5).normal(0.0, spacing, hemisphere.shape)
    for points, chosen in ((hemisphere, "skip"), (noisy, "as-filled")):
        dens = compute_density(points)
        eig = compute_eigen(dens, EigenParams(k=8))
        auto = compute_segmentation(dens, eig, SegmentationParams(regions="auto"))
        th = auto.stats["thickness"]
        assert th["open_shell"] == "auto" and th["enclosed"] is False and th["open_shell_used"] == chosen
        assert (th["scatter"] > 0.5) is (chosen == "as-filled")
        assert th["applied"] is (chosen == "as-filled")
        if chosen == "skip":
            assert th["scatter"] < 0.25 and "the points lie on a surface" in th["reason"]
        explicit = compute_segmentation(dens, eig, SegmentationParams(regions="auto", open_shell=chosen))
        np.testing.assert_array_equal(auto.labels, explicit.labels)
        assert explicit.stats["thickness"]["open_shell_used"] == chosen and "scatter" not in explicit.stats["thickness"]
    dens = compute_density(sphere)
    closed = compute_segmentation(dens, compute_eigen(dens, EigenParams(k=8)), SegmentationParams(regions="auto"))
    assert closed.stats["thickness"]["enclosed"] is True and "open_shell_used" not in closed.stats["thickness"]


def test_auto_k_merges_a_cup_cut_across_its_body(tmp_path):
    """Cup 34: the splits cut the cup's wall across (no crease there, one thickness on both sides), which
    no person does; the part merge joins the two and the scores against the 13 human segmentations
    improve by far.  ``--no-part-merge`` gives the splits' four regions back."""
    from volseg.cli import main
    from volseg.evaluate import BenchmarkConfig, StageCache, evaluate_model, load_models

    psb = shared_path("psb")
    model = load_models(psb, ["34"])[0]
    cache = StageCache(tmp_path / "cache")
    # the sub-parts step (which adds one small part here) off in both runs: this is the part merge's test
    from volseg.evaluate import BENCHMARK_SEGMENTATION

    config = BenchmarkConfig(protocols=("auto",),
                             segmentation=BENCHMARK_SEGMENTATION.model_copy(update={"sub_parts": False}))
    merged = evaluate_model(model, config, cache)["auto"]
    assert merged["part_merge"]["applied"] and merged["part_merge"]["merged"] == 1, merged["part_merge"]
    (pair,) = merged["part_merge"]["pairs"]
    assert pair["capacity"] > 0.6 and pair["thickness_ratio"] < 1.5 and pair["width"] >= 0.5
    assert merged["regions"] == 3
    assert merged["metrics"]["RI_error"] < 0.40 and merged["metrics"]["HD"] < 0.25, merged["metrics"]
    out = tmp_path / "split.json"
    assert main(["evaluate", "--psb", str(psb), "--models", "34", "--protocol", "auto", "--no-part-merge",
                 "--no-sub-parts", "--cache-dir", str(tmp_path / "cache"), "-o", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["config"]["segmentation"]["part_merge"] is False
    split = doc["models"][0]["auto"]
    assert split["regions"] == 4 and not split["part_merge"]["enabled"]
    assert split["metrics"]["RI_error"] > merged["metrics"]["RI_error"] + 0.15
    assert split["metrics"]["HD"] > merged["metrics"]["HD"] + 0.1


def test_noisy_thin_walls_keep_the_thickness_channel(tmp_path):
    """Glasses 52 with Gaussian noise of 1 % of its diagonal (about one point spacing): the noisy shell fills
    the thin frame and encloses nothing, but the points scatter off their surface (scatter > 0.5), so
    open_shell 'auto' takes the shell as the filled shape and keeps the thickness channel, the refinement
    and the part merge; against the 9 human segmentations Rand Index error, Hamming distance and the
    consistency errors are well below those of 'skip', which does without them."""
    from volseg.evaluate import BENCHMARK_SEGMENTATION, BenchmarkConfig, StageCache, evaluate_model, load_models

    model = load_models(shared_path("psb"), ["52"])[0]
    cache = StageCache(tmp_path / "cache")
    runs = {}
    for mode in ("auto", "skip"):
        config = BenchmarkConfig(protocols=("auto",), noise=0.01,
                                 segmentation=BENCHMARK_SEGMENTATION.model_copy(update={"open_shell": mode}))
        runs[mode] = evaluate_model(model, config, cache)["auto"]
    th = runs["auto"]["thickness"]
    assert th["enclosed"] is False and th["scatter"] > 0.5 and th["open_shell_used"] == "as-filled"
    assert th["applied"] and runs["auto"]["refine"]["applied"] and runs["auto"]["part_merge"]["applied"]
    assert not runs["skip"]["thickness"]["applied"] and runs["skip"]["thickness"]["open_shell_used"] == "skip"
    auto, skip = runs["auto"]["metrics"], runs["skip"]["metrics"]
    assert auto["RI_error"] < skip["RI_error"] - 0.02 and auto["HD"] < skip["HD"] - 0.02, (auto, skip)
    assert auto["GCE_facecount"] < skip["GCE_facecount"] - 0.05, (auto, skip)
    assert auto["LCE_facecount"] < skip["LCE_facecount"] - 0.05, (auto, skip)


def test_auto_k_adds_the_legs_of_a_table(tmp_path):
    """Table 142: the automatic K stops at three regions; the table's eight legs, bounded by concave
    creases where they meet the top, come later in the hierarchy.  The sub-parts step adds some of them
    and the scores against the human segmentations improve; ``--no-sub-parts`` gives the three back."""
    from volseg.cli import main
    from volseg.evaluate import BenchmarkConfig, StageCache, evaluate_model, load_models

    psb = shared_path("psb")
    model = load_models(psb, ["142"])[0]
    cache = StageCache(tmp_path / "cache")
    added = evaluate_model(model, BenchmarkConfig(protocols=("auto",)), cache)["auto"]
    sub = added["sub_parts"]
    assert sub["applied"] and sub["added"] >= 4, sub
    assert all(p["capacity"] < 0.3 and p["width"] < 2.0 for p in sub["parts"])
    assert added["regions"] >= 7
    out = tmp_path / "without.json"
    assert main(["evaluate", "--psb", str(psb), "--models", "142", "--protocol", "auto", "--no-sub-parts",
                 "--cache-dir", str(tmp_path / "cache"), "-o", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["config"]["segmentation"]["sub_parts"] is False
    without = doc["models"][0]["auto"]
    assert without["regions"] == added["regions"] - sub["added"] and not without["sub_parts"]["enabled"]
    assert without["metrics"]["RI_error"] > added["metrics"]["RI_error"] + 0.05
    assert without["metrics"]["HD"] > added["metrics"]["HD"] + 0.02


# ----------------------------------------------------------------------------- comparing two results


def _result(scores: dict[str, dict[str, float | None]], method: str = "volumetric", noise: float = 0.0) -> dict:
    """A run_benchmark-shaped result: model id → metric → value, the same for both protocols."""
    from volseg.evaluate import COMPARE_METRICS

    models = []
    for mid, metrics in scores.items():
        full = {m: metrics.get(m, 0.1) for m in COMPARE_METRICS}
        models.append({"model_id": mid, "category": "X", "auto": {"metrics": full},
                       "by-segmentation": {"metrics": dict(full)}})
    return {"config": {"method": method, "noise": noise}, "models": models}


def test_a_comparison_pairs_the_models_by_id():
    """b is a's scores plus 0.01 on every model, listed in another order, one model more and one less:
    paired by id the difference is −0.01 on every draw of the models (an interval of zero width); paired
    by position, or drawn separately for a and b, the scores' own spread (0.1 … 0.5) would widen it."""
    from volseg.evaluate import compare_results

    rng = np.random.default_rng(3)
    a_scores = {str(i): {"CD": float(v), "HD": float(v) / 2} for i, v in enumerate(rng.uniform(0.1, 0.5, 20))}
    b_scores = {mid: {"CD": s["CD"] + 0.01, "HD": s["HD"] + 0.01} for mid, s in reversed(list(a_scores.items()))}
    del b_scores["7"]
    b_scores["99"] = {"CD": 0.9, "HD": 0.9}
    cmp = compare_results(_result(a_scores), _result(b_scores))
    for proto in ("auto", "by-segmentation"):
        for metric in ("CD", "HD"):
            c = cmp[proto][metric]
            assert c["models"] == 19
            assert c["difference"] == pytest.approx(-0.01, abs=1e-12)
            assert c["low"] == pytest.approx(-0.01, abs=1e-12) and c["high"] == pytest.approx(-0.01, abs=1e-12)
            assert (c["a_better"], c["b_better"]) == (19, 0)
            assert c["a"] == pytest.approx(np.mean([s[metric] for mid, s in a_scores.items() if mid != "7"]))
        assert cmp[proto]["RI_error"]["difference"] == 0.0 and cmp[proto]["RI_error"]["a_better"] == 0


def test_a_comparisons_interval_is_the_bootstrap_of_the_mean_difference():
    """38 models with differences of mean 0.02 and spread 0.05: the 95 % interval is about the normal
    theory's mean ± 1.96 s/√n; an undefined CD leaves that model out of the CD row only; ``ids`` keeps
    only the models named; the same seed gives the same interval."""
    from volseg.evaluate import compare_results

    rng = np.random.default_rng(11)
    base = rng.uniform(0.1, 0.5, 38)
    diff = rng.normal(0.02, 0.05, 38)
    a = {str(i): {"HD": float(x + d), "CD": None if i < 2 else float(x + d)} for i, (x, d) in enumerate(zip(base, diff))}
    b = {str(i): {"HD": float(x), "CD": float(x)} for i, x in enumerate(base)}
    cmp = compare_results(_result(a), _result(b), resamples=20000)["auto"]
    half = 1.96 * diff.std() / np.sqrt(diff.size)
    hd = cmp["HD"]
    assert hd["models"] == 38 and hd["difference"] == pytest.approx(diff.mean(), abs=1e-12)
    assert hd["low"] == pytest.approx(diff.mean() - half, abs=0.1 * half)
    assert hd["high"] == pytest.approx(diff.mean() + half, abs=0.1 * half)
    assert cmp["CD"]["models"] == 36 and cmp["CD"]["difference"] == pytest.approx(diff[2:].mean(), abs=1e-12)
    assert hd["a_better"] == int(np.count_nonzero(diff < 0)) and hd["b_better"] == int(np.count_nonzero(diff > 0))
    few = compare_results(_result(a), _result(b), ids=["3", "4", "5"])["auto"]["HD"]
    assert few["models"] == 3 and few["difference"] == pytest.approx(diff[3:6].mean(), abs=1e-12)
    assert compare_results(_result(a), _result(b), seed=5) == compare_results(_result(a), _result(b), seed=5)


def test_evaluate_compare_prints_the_paired_table(tmp_path, capsys):
    """``volseg evaluate --compare A.json B.json`` reads two -o files and prints one row per protocol and
    metric, named after the methods; two results with no model in common, or a file that is no result,
    are an error (exit 2)."""
    from volseg.cli import main

    a = tmp_path / "a.json"
    b = tmp_path / "b.json"
    a.write_text(json.dumps(_result({"1": {"CD": 0.30}, "2": {"CD": 0.20}})))
    b.write_text(json.dumps(_result({"2": {"CD": 0.25}, "1": {"CD": 0.40}}, method="surface")))
    assert main(["evaluate", "--compare", str(a), str(b)]) == 0
    printed = capsys.readouterr().out
    assert "| volumetric | surface | volumetric − surface |" in printed
    assert "| auto | CD | 0.2500 | 0.3250 | -0.0750 | [-0.1000, -0.0500] | 2 / 0 | 2 |" in printed
    assert printed.count("| by-segmentation |") == 7
    # the columns of a noisy, turned run read like the rows of its table
    noisy = _result({"1": {"CD": 0.35}, "2": {"CD": 0.30}}, noise=0.01)
    noisy["config"]["rotation"] = 2
    b.write_text(json.dumps(noisy))
    assert main(["evaluate", "--compare", str(a), str(b)]) == 0
    assert "| volumetric | volumetric noise 1 % rotated (seed 2) | volumetric − volumetric noise 1 % rotated (seed 2) |" \
        in capsys.readouterr().out
    c = tmp_path / "c.json"
    c.write_text(json.dumps(_result({"3": {"CD": 0.1}})))
    assert main(["evaluate", "--compare", str(a), str(c)]) == 2
    assert "no model and protocol in common" in capsys.readouterr().err
    broken = tmp_path / "broken.json"
    broken.write_text('{"models": [{"model_id": "1"')  # a run cut short
    assert main(["evaluate", "--compare", str(a), str(broken)]) == 2
    assert "cannot compare" in capsys.readouterr().err
    # JSON that is no result (a list; a dict without the table's parts) used to end in a traceback
    listed, bare = tmp_path / "list.json", tmp_path / "bare.json"
    listed.write_text("[1, 2]")
    bare.write_text('{"models": []}')
    assert main(["evaluate", "--compare", str(a), str(listed)]) == 2
    assert f"{listed} is not a `volseg evaluate -o` result (no models)" in capsys.readouterr().err
    for other, missing in ((listed, "models, config, summary"), (bare, "config, summary")):
        assert main(["evaluate", "--table", str(other)]) == 2
        assert f"{other} is not a `volseg evaluate -o` result (no {missing})" in capsys.readouterr().err


# ----------------------------------------------------------------------------- a given K from the automatic partition


def test_a_given_k_comes_from_the_automatic_partition(tmp_path):
    """PSB Bird 257 (humans draw 5, 6 and 8 segments; the automatic K is 6): K = 6 is the automatic
    result itself, K = 5 a coarsening of it (one merge), K = 8 a refinement (two deeper regions
    added); the hierarchy's own partition at 6 is another one.  Against the hierarchy's partitions
    the by-segmentation 1−RI and HD of the model fall by more than 0.05 (measured 0.153 and 0.102)."""
    from volseg.evaluate import (BENCHMARK_SEGMENTATION, BenchmarkConfig, StageCache, _stages, load_models,
                                 score_point_labels)
    from volseg.metrics import MeshMetricsContext

    model = load_models(shared_path("psb"), ["257"])[0]
    config = BenchmarkConfig()
    dens, eig, _ = _stages(model.mesh.vertices, config, StageCache(tmp_path / "cache"))
    auto, five, six, eight = segment_eigenfunctions_many(dens, eig, BENCHMARK_SEGMENTATION, ["auto", 5, 6, 8])
    k_auto = int(np.unique(auto.node_labels).size)
    assert k_auto == 6
    a = np.asarray(auto.node_labels)

    def regions_of(coarse, fine):  # how many regions of `coarse` each region of `fine` meets
        return [np.unique(coarse[fine == r]).size for r in np.unique(fine)]

    assert np.array_equal(six.node_labels, auto.node_labels) and np.array_equal(six.labels, auto.labels)
    assert np.unique(five.node_labels).size == 5 and set(regions_of(np.asarray(five.node_labels), a)) == {1}
    assert np.unique(eight.node_labels).size == 8 and set(regions_of(a, np.asarray(eight.node_labels))) == {1}
    assert five.stats["fixed_k"] == {"mode": "from-auto", "auto_regions": 6, "merged": 1, "added": 0, "fallback": None,
                                   "final_splits": 0}
    assert eight.stats["fixed_k"]["added"] == 2 and eight.stop_reason == "regions"
    old = BENCHMARK_SEGMENTATION.model_copy(update={"fixed_k": "hierarchy"})
    hierarchy = dict(zip((5, 6, 8), segment_eigenfunctions_many(dens, eig, old, [5, 6, 8])))
    assert not np.array_equal(hierarchy[6].node_labels, auto.node_labels)
    # the hierarchy's 6 regions hold one of fewer than 8 points, merged away and split back
    assert hierarchy[6].stats["fixed_k"] == {"mode": "hierarchy", "final_splits": 1}
    assert hierarchy[6].stats["small_regions"]["merged"] == 1 and np.unique(hierarchy[6].labels).size == 6
    context = MeshMetricsContext(model.mesh)
    scores = {"from-auto": [], "hierarchy": []}
    ours = {5: five, 6: six, 8: eight}
    for human in model.human:
        k = int(np.unique(human).size)
        ref = [context.prepare(human)]
        scores["from-auto"].append(score_point_labels(context, model.mesh, ours[k].labels, ref))
        scores["hierarchy"].append(score_point_labels(context, model.mesh, hierarchy[k].labels, ref))
    mean = {name: {m: np.mean([s[m] for s in rows]) for m in ("RI_error", "HD")} for name, rows in scores.items()}
    assert mean["from-auto"]["RI_error"] < mean["hierarchy"]["RI_error"] - 0.05
    assert mean["from-auto"]["HD"] < mean["hierarchy"]["HD"] - 0.05


def test_a_given_k_above_the_automatic_count_without_creases_comes_from_the_hierarchy(tmp_path, capsys):
    """A hemisphere's shell encloses nothing (open_shell 'skip'): there are no creases to rank deeper
    regions by, so one region more than the automatic count is the hierarchy's partition at K (on the
    automatic modes), with the reason in stats.fixed_k and in the summary line of ``volseg segment``; one fewer is still the
    automatic partition merged."""
    from volseg.cli import main

    sphere = shapes.sphere(2500, seed=3)
    points = sphere[sphere[:, 2] > 0.1]
    dens = compute_density(points)
    eig = compute_eigen(dens, EigenParams(k=8))
    base = SegmentationParams(algorithm="recursive")
    auto = compute_segmentation(dens, eig, base.model_copy(update={"regions": "auto"}))
    k = auto.stats["regions_found"]
    assert k >= 3 and auto.stats["refine"]["applied"] is False
    more = compute_segmentation(dens, eig, base.model_copy(update={"regions": k + 1}))
    # the hierarchy's partition at K on the automatic modes, which every K of 'from-auto' uses
    old = compute_segmentation(dens, eig, base.model_copy(update={"regions": k + 1, "fixed_k": "hierarchy",
                                                                  "modes": list(auto.modes)}))
    assert more.stats["regions_found"] == k + 1 and "no creases" in more.stats["fixed_k"]["fallback"]
    assert np.array_equal(more.labels, old.labels)
    fewer = compute_segmentation(dens, eig, base.model_copy(update={"regions": k - 1}))
    assert fewer.stats["fixed_k"]["merged"] == 1 and fewer.stats["fixed_k"]["fallback"] is None
    a = np.asarray(auto.node_labels)
    assert all(np.unique(np.asarray(fewer.node_labels)[a == r]).size == 1 for r in range(k))
    cloud = tmp_path / "hemisphere.xyz"
    np.savetxt(cloud, points)
    assert main(["segment", str(cloud), "-o", str(tmp_path / "out.ply"), "--regions", str(k + 1),
                 "--algorithm", "recursive", "--k", "8"]) == 0
    assert "K from the hierarchy (no creases" in capsys.readouterr().out


def test_no_region_of_the_automatic_partition_is_left_with_fewer_points_than_a_neighbourhood(tmp_path):
    """PSB Fish 239: before min_region_points, its automatic partition listed seven regions, one that no
    point was nearest to and one of 2 points (measured with ``min_region_points=0``).  Now every region
    has at least 8 points, nodes and points carry the same regions, the merge is reported, a given K
    equal to the automatic count is still the automatic partition itself, and the K of each human
    segmentation is reached with regions that have points."""
    from volseg.evaluate import BENCHMARK_SEGMENTATION, BenchmarkConfig, StageCache, _stages, load_models

    model = load_models(shared_path("psb"), ["239"])[0]
    dens, eig, _ = _stages(model.mesh.vertices, BenchmarkConfig(), StageCache(tmp_path / "cache"))
    keep = BENCHMARK_SEGMENTATION.model_copy(update={"min_region_points": 0})
    (before,) = segment_eigenfunctions_many(dens, eig, keep, ["auto"])
    sizes = sorted(r["points"] for r in before.regions)
    assert sizes[0] == 0 and 0 < sizes[1] < 8, sizes  # what there was to mend
    assert before.stats["small_regions"]["merged"] == 0
    auto, same_k = segment_eigenfunctions_many(dens, eig, BENCHMARK_SEGMENTATION, ["auto", len(before.regions) - 2])
    k = len(auto.regions)
    assert k == len(before.regions) - 2 and min(r["points"] for r in auto.regions) >= 8
    assert auto.stats["regions_found"] == k and auto.stats["small_regions"]["merged"] == 2
    assert auto.stats["small_regions"]["merged_points"] == sizes[0] + sizes[1]
    counts = np.bincount(auto.labels, minlength=k)
    assert [r["points"] for r in auto.regions] == counts.tolist() and counts.min() >= 8
    assert set(np.unique(auto.node_labels)) == set(range(k))
    nodes = np.bincount(auto.node_labels, minlength=k)
    assert [r["nodes"] for r in auto.regions] == nodes.tolist() and np.all(np.diff(nodes) <= 0)
    # every other point keeps its region (up to the numbering): a merge, nothing else
    moved = np.isin(before.labels, [r["label"] for r in before.regions if r["points"] < 8])
    pairs = set(zip(before.labels[~moved].tolist(), auto.labels[~moved].tolist()))
    assert len(pairs) == k and len({a for a, _ in pairs}) == k
    assert np.array_equal(same_k.labels, auto.labels) and same_k.stats["fixed_k"]["auto_regions"] == k
    # the K of its human segmentations (7–10): K regions with points each, where the empty region was
    # one of the K before
    humans = [7, 8, 9, 10]
    old = segment_eigenfunctions_many(dens, eig, keep, humans)
    assert min(r["points"] for r in old[0].regions) == 0 and np.unique(old[0].labels).size == 6
    for want, res in zip(humans, segment_eigenfunctions_many(dens, eig, BENCHMARK_SEGMENTATION, humans)):
        assert np.unique(res.labels).size == want == res.stats["regions_found"], want
        assert min(r["points"] for r in res.regions) >= 8 and res.stats["small_regions"]["merged"] == 2


@pytest.mark.shared_data
def test_the_split_back_goes_again_when_the_merge_takes_a_region_it_made_and_says_why_it_stops(tmp_path):
    """PSB Bearing 353 (a CAD mesh of rings, Ω in 14 pieces), far beyond its people's K: the clean-up
    after the split back leaves a new region short of 8 points and the merge of small regions takes
    it.  The split back used to stop there, 32 regions for K = 35 and 36, with the claim that no
    region could be split further.  Now it goes again (at most three rounds): K = 35 is reached, each
    region of at least 8 points; K = 36 comes out 34, and the reason is the one that stopped it — in
    its last round no region could be split, not the merge.  (With its leaky shell as it was, not
    sealed, ``seal_leaks`` off: sealed, the partitions differ and the case does not arise.)"""
    from volseg.evaluate import BENCHMARK_SEGMENTATION, BenchmarkConfig, StageCache, _stages, load_models

    model = load_models(shared_path("psb"), ["353"])[0]
    dens, eig, _ = _stages(model.mesh.vertices, BenchmarkConfig(), StageCache(tmp_path / "cache"))
    params = BENCHMARK_SEGMENTATION.model_copy(update={"seal_leaks": False})
    reached, short = segment_eigenfunctions_many(dens, eig, params, [35, 36])
    counts = np.bincount(reached.labels)
    assert reached.stats["regions_found"] == 35 == counts.size and counts.min() >= 8, counts
    assert reached.stats["regions_short"] is None
    assert short.stats["regions_found"] == 34 == np.unique(short.labels).size
    assert short.stats["regions_short"]["reason"].startswith("no region could be split further into parts of at least 8")
    assert short.stats["small_regions"]["merged"] > 0  # the merge did take regions on the way


def test_every_k_of_the_human_segmentations_of_ant_83_is_reached_with_regions_of_points(tmp_path):
    """PSB Ant 83: four of its human segmentations' K (11, 17, 25, 48) came out one to fifteen regions
    short — the clean-up scattered a region and the merge of small regions took what was left, and at
    K = 48 the deeper partition and the hierarchy (which stopped where a split would raise the
    energy) ran out of splits.  Now the hierarchy splits on to a given K, and what the last two stages
    take is split back: exactly K regions, each of at least 8 points, the nodes carrying the same
    regions as the points."""
    from volseg.evaluate import BENCHMARK_SEGMENTATION, BenchmarkConfig, StageCache, _stages, load_models

    model = load_models(shared_path("psb"), ["83"])[0]
    dens, eig, _ = _stages(model.mesh.vertices, BenchmarkConfig(), StageCache(tmp_path / "cache"))
    wanted = [11, 17, 25, 48]
    results = segment_eigenfunctions_many(dens, eig, BENCHMARK_SEGMENTATION, wanted)
    # every distinct point's nearest node of Ω (the map from nodes to points), independently of the pipeline
    from scipy.spatial import cKDTree

    nearest = cKDTree(eig.grid.node_coordinates(eig.omega_index)).query(dens.points)[1]
    for k, res in zip(wanted, results):
        counts = np.bincount(res.labels, minlength=k)
        assert res.stats["regions_found"] == k == counts.size, (k, counts.size)
        assert counts.min() >= 8 and [r["points"] for r in res.regions] == counts.tolist()
        assert set(np.unique(res.node_labels)) == set(range(k))
        assert [r["nodes"] for r in res.regions] == np.bincount(res.node_labels, minlength=k).tolist()
        # the points split back went with their nodes: only the points the clean-up moved differ from theirs
        point_labels = np.empty(len(dens.points), dtype=np.int64)
        point_labels[dens.inverse] = res.labels
        off = np.count_nonzero(point_labels != res.node_labels[nearest])
        assert off <= res.stats["cleanup"]["merged_points"], (k, off, res.stats["cleanup"])
    # the splits reached K (at 48 too), so what is split back is what the merge of small regions took
    splits = {k: res.stats["fixed_k"]["final_splits"] for k, res in zip(wanted, results)}
    merged = {k: res.stats["small_regions"]["merged"] for k, res in zip(wanted, results)}
    assert splits == merged and splits[11] == 1 and splits[48] > 1, (splits, merged)


@pytest.mark.shared_data
def test_a_k_the_paper_algorithm_falls_short_of_says_so_and_why(tmp_path, caplog):
    """Bearing 353's Ω is 14 pieces of rings; Algorithm 2 (K = 4, the paper's) leaves one of its four
    phases empty there.  The result says so — ``stats.regions_short`` with the count and the reason,
    and a warning in the log — instead of quietly listing three regions; the same K by recursive
    splits reaches 4, and K's that are reached say nothing."""
    from volseg.evaluate import BENCHMARK_SEGMENTATION, BenchmarkConfig, StageCache, _stages, load_models

    model = load_models(shared_path("psb"), ["353"])[0]
    dens, eig, _ = _stages(model.mesh.vertices, BenchmarkConfig(), StageCache(tmp_path / "cache"))
    paper = BENCHMARK_SEGMENTATION.model_copy(update={"algorithm": "paper"})
    with caplog.at_level("WARNING", logger="volseg.segment"):
        two, four = segment_eigenfunctions_many(dens, eig, paper, [2, 4])
    assert two.stats["algorithm"] == four.stats["algorithm"] == "paper"
    assert two.stats["regions_found"] == 2 and two.stats["regions_short"] is None
    assert np.unique(four.labels).size == four.stats["regions_found"] == 3
    short = four.stats["regions_short"]
    assert short["requested"] == 4 and short["found"] == 3
    assert short["reason"].startswith("Algorithm 2 left 1 of its 4 phases empty")
    assert four.stats["small_regions"]["merged"] == 0  # the solve emptied it, not the clean-up
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("3 of the 4 regions asked for: Algorithm 2 left 1" in w for w in warnings), warnings
    (recursive,) = segment_eigenfunctions_many(dens, eig, BENCHMARK_SEGMENTATION, [4])
    assert recursive.stats["regions_found"] == 4 and recursive.stats["regions_short"] is None


def test_surface_samples_make_a_bearing_one_solid_and_score_its_vertices(tmp_path):
    """Bearing 353: CAD rings of vertices joined by long triangles, so Ω of the vertices falls into
    pieces and their labels into hundreds of segments.  With the points a mesh upload adds on the
    faces (``--surface-samples``) the shell encloses its solid (the vertices' own only once sealed) and the scores of the vertices' labels
    come near the human ones; the dense meshes are left as they are (Glasses 52: no sample)."""
    from volseg.cli import main
    from volseg.evaluate import BenchmarkConfig, StageCache, benchmark_points, evaluate_model, load_models

    psb = shared_path("psb")
    bearing, glasses = load_models(psb, ["353", "52"])
    cache = StageCache(tmp_path / "cache")
    sampled = evaluate_model(bearing, BenchmarkConfig(protocols=("auto",), surface_samples=True), cache)
    plain = evaluate_model(bearing, BenchmarkConfig(protocols=("auto",)), cache)
    assert sampled["surface_samples"] > 10 * bearing.mesh.n_vertices and plain["surface_samples"] == 0
    assert sampled["points"] == plain["points"] == bearing.mesh.n_vertices  # scored at the vertices
    # the vertices' shell leaks between the rings; a ball of two spacings seals it (docs/method.md §6), the
    # sampled faces' shell encloses its solid itself
    assert sampled["auto"]["thickness"]["enclosed"] and "sealed_radius" not in sampled["auto"]["thickness"]
    assert plain["auto"]["thickness"]["sealed_radius"] == 2
    assert plain["auto"]["segments"] > 300 and sampled["auto"]["segments"] < 100
    s, p = sampled["auto"]["metrics"], plain["auto"]["metrics"]
    assert s["RI_error"] < 0.15 < 0.35 < p["RI_error"] and s["HD"] < 0.2 < 0.3 < p["HD"], (s, p)
    points = benchmark_points(glasses, BenchmarkConfig(surface_samples=True))
    assert np.array_equal(points, glasses.mesh.vertices)
    out = tmp_path / "bearing.json"
    assert main(["evaluate", "--psb", str(psb), "--models", "353", "--protocol", "auto", "--surface-samples",
                 "--cache-dir", str(tmp_path / "cache"), "-o", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["config"]["surface_samples"] is True
    assert doc["models"][0]["auto"]["metrics"]["RI_error"] == pytest.approx(s["RI_error"])


def test_evaluate_finds_the_benchmark_where_volseg_shared_data_says(tmp_path):
    """VOLSEG_SHARED_DATA, the README's setting for the shared data, is where `volseg evaluate` looks
    too (it once looked only beside the repository)."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "VOLSEG_SHARED_DATA": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "volseg.cli", "evaluate"], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and f"no models.csv in {tmp_path / 'psb'} (give --psb)" in r.stderr, r.stderr
    psb = shared_path("psb")  # the real one, through the variable: one model runs
    env["VOLSEG_SHARED_DATA"] = str(psb.parent)
    r = subprocess.run([sys.executable, "-m", "volseg.cli", "evaluate", "--models", "156", "--no-cache",
                        "--protocol", "auto", "-o", str(tmp_path / "one.json")], env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "1 model, " in r.stdout and "1 models" not in r.stdout
    assert [m["model_id"] for m in json.load(open(tmp_path / "one.json"))["models"]] == ["156"]
