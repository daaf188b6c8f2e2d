"""The command line end to end: `volseg eigen` and `volseg segment` on the repo's sample."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import plyfile

from volseg.io import read_cloud

from volseg_test_shared_data import shared_path


REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "samples" / "dumbbell.ply"


def _volseg(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "volseg.cli", *args], capture_output=True, text=True, timeout=600)


def test_eigen_then_segment_reusing_it(tmp_path):
    out = tmp_path / "eig"
    r = _volseg("eigen", str(SAMPLE), "-o", str(out), "--k", "6")
    assert r.returncode == 0, r.stderr
    assert "nodes in Ω" in r.stdout and "eigensolve" in r.stdout  # the one-line summary
    doc = json.loads((out / "eigenvalues.json").read_text())
    vals = np.array(doc["eigenvalues"])
    assert len(vals) == 6 and np.all(np.diff(vals) >= 0) and abs(vals[0]) < 1e-8 * vals[1]
    assert set(doc["grid"]) == {"shape", "spacing", "origin"} and doc["nodes_in_omega"] == doc["unknowns"]
    pv = np.load(out / "point_values.npy")
    n = read_cloud(SAMPLE).points.shape[0]
    assert pv.shape == (n, 6)
    vol = np.load(out / "volumes.npy")
    assert vol.shape == (6, *doc["grid"]["shape"])
    assert np.count_nonzero(np.isfinite(vol[1])) == doc["nodes_in_omega"]

    ply = tmp_path / "seg.ply"
    labels = tmp_path / "labels.csv"
    r = _volseg("segment", str(SAMPLE), "-o", str(ply), "--labels", str(labels), "--eigen-dir", str(out))
    assert r.returncode == 0, r.stderr
    assert "2 regions" in r.stdout and "(reused)" in r.stdout
    v = plyfile.PlyData.read(str(ply))["vertex"].data
    pts = read_cloud(SAMPLE).points
    np.testing.assert_allclose(np.c_[v["x"], v["y"], v["z"]], pts)
    side = (pts[:, 0] > 0).astype(int)
    agree = np.mean(v["label"] == side)
    assert max(agree, 1 - agree) > 0.95
    rows = labels.read_text().splitlines()
    assert rows[0] == "index,label" and len(rows) == n + 1
    assert [int(x.split(",")[1]) for x in rows[1:]] == list(v["label"])

    # a K the sample cannot hold with regions of at least 300 points: the summary says how many and why
    many = tmp_path / "many.ply"
    r = _volseg("segment", str(SAMPLE), "-o", str(many), "--eigen-dir", str(out), "--regions", "40",
                "--min-region-points", "300")
    assert r.returncode == 0, r.stderr
    found = np.unique(plyfile.PlyData.read(str(many))["vertex"].data["label"])
    assert 2 <= found.size < 40 and f"{found.size} regions" in r.stdout, r.stdout
    assert (f"{found.size} of the 40 regions asked for: no region could be split further into parts of at "
            "least 300 points") in r.stdout, r.stdout


def test_bad_input_exits_2_with_a_message(tmp_path):
    bad = tmp_path / "bad.xyz"
    bad.write_text("1 2 3\n4 5 nan\n" + "0 0 0\n" * 20)
    r = _volseg("segment", str(bad), "-o", str(tmp_path / "x.ply"))
    assert r.returncode == 2
    assert "error" in r.stderr.lower() and ("nan" in r.stderr.lower() or "finite" in r.stderr.lower())
    for modes in ("a", "1,x"):  # int('a') used to end in a traceback
        r = _volseg("segment", str(SAMPLE), "-o", str(tmp_path / "x.ply"), "--modes", modes)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert f"argument --modes: expected 'auto' or comma-separated mode numbers, got '{modes}'" in r.stderr


def test_outputs_that_cannot_be_written_and_a_wrong_eigen_dir_exit_2_at_once(tmp_path):
    """Each used to end in a traceback, the output paths only after the stages had run: now a folder in
    the way or an --eigen-dir that is no `volseg eigen` output is a one-line error before any stage,
    and missing folders of the outputs are made."""
    in_the_way = tmp_path / "afile"
    in_the_way.write_text("not a folder")
    for args in (("segment", str(SAMPLE), "-o", str(in_the_way / "o.ply")),
                 ("segment", str(SAMPLE), "-o", str(tmp_path / "o.ply"), "--labels", str(in_the_way / "l.npy")),
                 ("eigen", str(SAMPLE), "-o", str(in_the_way / "eig"))):
        r = _volseg(*args)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert f"{in_the_way} is a file, not a folder" in r.stderr
        assert "nodes in Ω" not in r.stdout and not (tmp_path / "o.ply").exists()
    for labels in ("labels.txt", "labels"):  # the suffix picks the format; these got NPY bytes silently
        r = _volseg("segment", str(SAMPLE), "-o", str(tmp_path / "o.ply"), "--labels", str(tmp_path / labels))
        assert r.returncode == 2 and "the suffix picks the format, one of .npy, .json or .csv" in r.stderr, r.stderr
        assert not (tmp_path / labels).exists() and not (tmp_path / "o.ply").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    cut_short = tmp_path / "cut_short" / "state" / "density"
    cut_short.mkdir(parents=True)
    (cut_short / "meta.json").write_text('{"b": 1.0, "grid"')
    for eigen_dir in (empty, tmp_path / "cut_short", tmp_path / "missing"):
        r = _volseg("segment", str(SAMPLE), "-o", str(tmp_path / "o.ply"), "--eigen-dir", str(eigen_dir))
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert "no readable density result" in r.stderr and "volseg eigen -o DIR" in r.stderr
    out, labels = tmp_path / "new" / "deeper" / "seg.ply", tmp_path / "new" / "labels.csv"
    r = _volseg("segment", str(SAMPLE), "-o", str(out), "--labels", str(labels), "--regions", "2")
    assert r.returncode == 0, r.stderr
    n = read_cloud(SAMPLE).points.shape[0]
    assert plyfile.PlyData.read(str(out))["vertex"].count == n and len(labels.read_text().splitlines()) == n + 1


def test_help_lists_every_option_with_default():
    r = _volseg("segment", "--help")
    assert r.returncode == 0
    for opt in ("--regions", "--modes", "--mu", "--k", "--operator", "--normal-weight", "--resolution", "--solver"):
        assert opt in r.stdout
    assert "default" in r.stdout


def test_segment_says_when_an_open_shell_is_taken_as_filled(tmp_path):
    """A noisy hemisphere (noise of one point spacing) encloses nothing and its points scatter: the summary
    line says the open shell was taken as filled and gives the scatter, which is volseg.radii's on the same
    points; with --open-shell skip it says why there is no thickness channel."""
    from volseg import shapes
    from volseg.radii import surface_scatter

    sphere = shapes.sphere(2500, seed=3)
    hemisphere = sphere[sphere[:, 2] > 0.1]
    noisy = hemisphere + np.random.default_rng(5).normal(0.0, np.sqrt(4 * np.pi / 2500), hemisphere.shape)
    cloud = tmp_path / "noisy_hemisphere.xyz"
    np.savetxt(cloud, noisy, fmt="%.9f")
    points = read_cloud(cloud).points
    expected = f"the open shell taken as filled: scatter {surface_scatter(points):.2f})"
    r = _volseg("segment", str(cloud), "-o", str(tmp_path / "auto.ply"), "--regions", "auto", "--k", "8")
    assert r.returncode == 0, r.stderr
    assert "+ thickness (local" in r.stdout and expected in r.stdout, r.stdout
    labels = plyfile.PlyData.read(str(tmp_path / "auto.ply"))["vertex"]["label"]
    assert len(labels) == len(points) and np.unique(labels).size > 1
    r = _volseg("segment", str(cloud), "-o", str(tmp_path / "skip.ply"), "--regions", "auto", "--k", "8",
                "--open-shell", "skip")
    assert r.returncode == 0, r.stderr
    assert "(no thickness: the shell encloses nothing (open_shell = 'skip'))" in r.stdout, r.stdout


def test_segment_merges_a_region_of_one_point_on_the_bunny_and_says_so(tmp_path):
    """The Stanford bunny at its second resolution (``../shared/data``): the automatic partition had a
    region of 1 point (and 15 points the smallest other); now every label of the PLY that plyfile reads
    back holds at least 8 points, the summary line says one region was merged, and with
    ``--min-region-points 0`` the 1-point region is back; ``--regions 64`` gives 64 such labels.  (All with
    ``--no-seal-leaks``, the shell as it was: sealed, the bunny's partition has no such region.)"""
    bunny = shared_path("models", "bunny_stanford", "bun_zipper_res2.ply")
    out = tmp_path / "bunny.ply"
    eig = tmp_path / "eig"
    r = _volseg("segment", str(bunny), "-o", str(out), "--regions", "auto", "--eigen-out", str(eig),
                "--no-seal-leaks")
    assert r.returncode == 0, r.stderr
    assert "1 region of fewer than 8 points merged into its neighbour" in r.stdout, r.stdout
    labels = np.asarray(plyfile.PlyData.read(str(out))["vertex"]["label"])
    counts = np.bincount(labels)
    assert labels.size == read_cloud(bunny).points.shape[0] and counts.min() >= 8
    assert f"{counts.size} regions (" in r.stdout
    kept = tmp_path / "kept.ply"
    r = _volseg("segment", str(bunny), "-o", str(kept), "--regions", "auto", "--min-region-points", "0",
                "--eigen-dir", str(eig), "--no-seal-leaks")
    assert r.returncode == 0, r.stderr
    assert "merged into" not in r.stdout, r.stdout
    old = np.bincount(np.asarray(plyfile.PlyData.read(str(kept))["vertex"]["label"]))
    assert old.size == counts.size + 1 and old.min() == 1
    # the largest K: the deeper partition gives 54 regions, the hierarchy's 64 hold 8 of fewer than
    # 8 points, which are merged and split back — 64 labels in the PLY, none of fewer than 8 points
    most = tmp_path / "most.ply"
    r = _volseg("segment", str(bunny), "-o", str(most), "--regions", "64", "--eigen-dir", str(eig), "--no-seal-leaks")
    assert r.returncode == 0, r.stderr
    assert "8 regions split back to reach K" in r.stdout, r.stdout
    many = np.bincount(np.asarray(plyfile.PlyData.read(str(most))["vertex"]["label"]))
    assert many.size == 64 and many.min() >= 8


def _pieces_per_label(points: np.ndarray, labels: np.ndarray, k: int = 8) -> np.ndarray:
    """Connected pieces of every label on the points' k-nearest-neighbour graph (scipy, independently
    of volseg's own graph): edges from each point to its k nearest others, kept where both ends agree."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    _, near = cKDTree(points).query(points, k=k + 1)
    rows, cols = np.repeat(np.arange(len(points)), k), near[:, 1:].ravel()
    same = labels[rows] == labels[cols]
    graph = coo_matrix((np.ones(same.sum()), (rows[same], cols[same])), shape=(len(points),) * 2)
    _, piece = connected_components(graph, directed=False)
    first = np.zeros(piece.max() + 1, dtype=np.int64)
    first[piece] = labels
    return np.bincount(first, minlength=labels.max() + 1)


def _segment_bunny(tmp_path: Path, *options: str) -> tuple[subprocess.CompletedProcess, np.ndarray, np.ndarray]:
    """``volseg segment`` of the bunny ``bun_zipper_res2`` with ``options``: the finished process and the
    labelled PLY's points and labels, read back with plyfile."""
    bunny = shared_path("models", "bunny_stanford", "bun_zipper_res2.ply")
    out = tmp_path / "bunny-labelled.ply"
    r = _volseg("segment", str(bunny), "-o", str(out), *options)
    assert r.returncode == 0, r.stderr
    vertex = plyfile.PlyData.read(str(out))["vertex"]
    points = np.column_stack([vertex["x"], vertex["y"], vertex["z"]]).astype(np.float64)
    return r, points, np.asarray(vertex["label"]).astype(np.int64)


def test_regions_split_back_to_a_given_k_are_each_one_coherent_part(tmp_path):
    """The bunny with ``--regions 16 --min-region-points 400``: the merge of the small regions leaves 6,
    and the regions split back to reach K used to cut a region across its middle and leave the rest of it
    in pieces on both sides (13 regions in 28 parts, pieces of 1 to 268 grid nodes).  Now what a cut cuts
    off goes with the new region and the clean-up runs once more after the split back: every label of
    the PLY is one connected piece of the points' graph and keeps at least 400 points."""
    r, points, labels = _segment_bunny(tmp_path, "--regions", "16", "--min-region-points", "400")
    counts = np.bincount(labels)
    assert 10 <= counts.size <= 16 and counts.min() >= 400, counts
    assert _pieces_per_label(points, labels).tolist() == [1] * counts.size
    assert f"{counts.size} regions (" in r.stdout and f"in {counts.size} coherent parts" in r.stdout, r.stdout


def test_the_split_back_has_another_go_when_the_clean_up_takes_a_region_it_made(tmp_path):
    """The bunny with ``--regions 23 --min-region-points 100``: the split back reaches 23, but the
    clean-up after it leaves one new region below 100 points, and the merge of small regions takes it.
    That used to end there with 22 regions and the claim that no region could be split further — with
    a region of 689 points left whole.  Now the split back goes again (at most three rounds): 23
    regions, each one connected piece of at least 100 points, and no warning of a short K.  (With
    ``--no-seal-leaks``, the bunny's shell as it was, where the case arises.)"""
    r, points, labels = _segment_bunny(tmp_path, "--regions", "23", "--min-region-points", "100", "--no-seal-leaks")
    counts = np.bincount(labels)
    assert counts.size == 23 and counts.min() >= 100, counts
    assert _pieces_per_label(points, labels).tolist() == [1] * 23
    assert "regions asked for" not in r.stderr and "23 regions (" in r.stdout, (r.stdout, r.stderr)


def test_help_shows_each_default_once_and_never_none_or_false():
    """Every command's --help gives an option's default where it has one (the value the
    parameters' own defaults hold), never "(default: None)" for a default worked out at run time
    or "(default: False)" for a flag, and never twice for one option."""
    import re

    from volseg.params import DensityParams, EigenParams, SegmentationParams

    commands = ["eigen", "segment", "evaluate", "serve", "worker", "gc", "apikey"]
    for command in commands:
        out = _volseg(command, "--help")
        assert out.returncode == 0, (command, out.stderr)
        text = " ".join(out.stdout.split())  # argparse wraps lines; one line, one space
        assert "(default: None)" not in text and "(default: False)" not in text, command
        # an option's help runs from its name to the next option's name
        for chunk in re.split(r" (?=--?[a-z][\w-]* )", text):
            assert len(re.findall(r"\(default", chunk)) <= 1, (command, chunk)
    segment = " ".join(_volseg("segment", "--help").stdout.split())
    assert f"--knn KNN k of the knn radius estimate (default: {DensityParams().knn})" in segment
    assert f"(default: {EigenParams().tol:g})" in segment
    assert re.search(rf"--min-region-points MIN_REGION_POINTS .*?\(default: {SegmentationParams().min_region_points}\)",
                     segment)
    assert "--ascii ASCII PLY instead of binary little-endian --progress" in segment  # a flag: no default shown


def test_segment_adds_points_on_a_cad_meshs_faces_and_says_so(tmp_path):
    import trimesh

    tube = trimesh.creation.cylinder(radius=0.2, height=3.0, sections=32)  # two rims of 32 vertices
    stl = tmp_path / "tube.stl"
    tube.export(stl)
    out, plain = tmp_path / "tube.ply", tmp_path / "rims.ply"
    r = _volseg("segment", str(stl), "-o", str(out), "--regions", "2", "--k", "6",
                "--face-labels", str(tmp_path / "faces.csv"))
    assert r.returncode == 0, r.stderr
    v = plyfile.PlyData.read(str(out))["vertex"].data
    added = int(v["sampled"].sum())
    assert f"66 vertices + {added} points added on 128 faces where the vertices leave gaps" in r.stdout
    assert len(v) == 66 + added and np.all(v["sampled"][:66] == 0)
    # the tube split across its length: each half its own label, the rims on either side
    assert abs(np.mean(v["label"][v["z"] > 0.3] == v["label"][v["z"] > 0.3][0]) - 1) < 0.02
    assert v["label"][np.argmax(v["z"])] != v["label"][np.argmin(v["z"])]
    # the labelled mesh: the tube's 128 triangles, each with the label of (most of) its corners
    face = plyfile.PlyData.read(str(out))["face"].data
    corners = np.stack(face["vertex_indices"])
    np.testing.assert_array_equal(corners, read_cloud(stl).faces)
    rows = v["label"][corners]
    np.testing.assert_array_equal(face["label"], np.where(rows[:, 1] == rows[:, 2], rows[:, 1], rows[:, 0]))
    listed = (tmp_path / "faces.csv").read_text().splitlines()
    assert listed[0] == "index,label" and [int(row.split(",")[1]) for row in listed[1:]] == list(face["label"])
    # face labels of no faces: refused after reading, before any stage
    for source, mesh, why in ((stl, "vertices", "it was read with --mesh vertices"),
                              (SAMPLE, "auto", "it is a point cloud")):
        r = _volseg("segment", str(source), "-o", str(tmp_path / "no.ply"), "--mesh", mesh,
                    "--face-labels", str(tmp_path / "no.csv"))
        assert r.returncode == 2 and f"has no faces ({why})" in r.stderr, r.stderr
        assert r.stdout == "" and not (tmp_path / "no.ply").exists() and not (tmp_path / "no.csv").exists()
    r = _volseg("segment", str(stl), "-o", str(plain), "--regions", "2", "--k", "6", "--mesh", "vertices")
    assert r.returncode == 0, r.stderr
    rims = plyfile.PlyData.read(str(plain))
    assert "points added" not in r.stdout and len(rims["vertex"].data) == 66
    assert [e.name for e in rims.elements] == ["vertex"]


def test_an_eigensolve_that_would_not_fit_is_refused_before_it_starts(tmp_path):
    """An in-range spacing can ask for more memory than the machine has (--spacing-factor 0.11 on the
    sample: 3.9 M nodes in Ω, about 165 GB, once killed by the OOM killer at 22 GB): the command
    estimates the eigensolve from Ω's exact node count (volseg.costs, the service's model) and exits
    2 with one line saying so, before it allocates anything, writing nothing."""
    from volseg.costs import eigensolve_memory_mb
    from volseg.pipeline import compute_density
    from volseg.params import DensityParams, EigenParams, GridParams

    nodes = int((compute_density(read_cloud(str(SAMPLE)).points, DensityParams(), GridParams()).phi >= 1.0).sum())
    need = eigensolve_memory_mb(nodes, EigenParams().k)
    below, above = int(need) - 2, int(need) + 2
    out = tmp_path / "x.ply"
    for command in (("segment", str(SAMPLE), "-o", str(out)), ("eigen", str(SAMPLE), "-o", str(tmp_path / "eig"))):
        r = _volseg(*command, "--max-memory", str(below))
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert (f"the eigensolve of {nodes:,} grid nodes in Ω would need about {need:,.0f} MB, more than the "
                f"--max-memory of {below:,} MB") in r.stderr
        assert "--spacing-factor" in r.stderr
    assert not out.exists() and not any((tmp_path / "eig").glob("*.npy"))
    r = _volseg("segment", str(SAMPLE), "-o", str(out), "--max-memory", str(above), "--regions", "2")
    assert r.returncode == 0 and out.exists(), r.stderr


def test_invalid_parameters_are_one_line_naming_the_option(tmp_path):
    for command in ("segment", "eigen"):
        r = _volseg(command, str(SAMPLE), "-o", str(tmp_path / "x"), "--spacing-factor", "0.05", "--k", "1")
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.startswith(f"volseg {command}: error: invalid parameters: --")
        assert "--spacing-factor: Input should be greater than 0.1" in r.stderr and "pydantic.dev" not in r.stderr


def test_a_leaky_shell_is_sealed_and_a_thin_wall_reported(tmp_path):
    """The Stanford bunny's scan has holes in its base, so its shell encloses 6 grid nodes of 23,379 — but a
    ball of two grid spacings does not pass them, and what it leaves inside (more than Ω itself: the
    body) is the solid; the summary says so, with the job's figures.  PSB Table 156's thin top and legs
    are filled by the shell, which encloses a few pockets and nothing a ball finds: the summary and the
    log say so and name --thickness-weight 0.  The dumbbell's shell encloses its balls and says nothing."""
    from volseg.segment.stage import SMALL_ENCLOSURE

    bunny = shared_path("models", "bunny_stanford", "bun_zipper_res2.ply")
    r = _volseg("segment", str(bunny), "-o", str(tmp_path / "b.ply"), "--regions", "auto")
    assert r.returncode == 0, r.stderr
    found = re.search(r"Ω's shell leaks: a ball of (\d+) grid spacings does not pass its holes and finds "
                      r"([0-9.]+) % of Ω inside", r.stdout)
    assert found and found.group(1) == "2" and float(found.group(2)) > 100, r.stdout
    assert "encloses only" not in r.stdout + r.stderr
    table = shared_path("psb", "off", "156.off")
    r = _volseg("segment", str(table), "-o", str(tmp_path / "t.ply"), "--regions", "auto", "--mesh", "vertices")
    assert r.returncode == 0, r.stderr
    found = re.search(r"Ω encloses only ([0-9.e-]+) % of itself: if most points are in one region, try "
                      r"--thickness-weight 0", r.stdout)
    assert found and 0 < float(found.group(1)) < 100 * SMALL_ENCLOSURE, r.stdout
    assert "Ω encloses only" in r.stderr and "thickness_weight 0" in r.stderr and "leaks: a ball" not in r.stdout
    r = _volseg("segment", str(SAMPLE), "-o", str(tmp_path / "d.ply"), "--regions", "auto")
    assert r.returncode == 0 and "encloses only" not in r.stdout + r.stderr and "leaks" not in r.stdout, r.stdout
