"""PSB metrics: hand-computed values on an octahedron and conformance with the benchmark's evaluator.

The conformance test replays every row of ``psb/reference_metrics/pairs_segEval.csv`` (the
benchmark's own ``segEval`` output on the 38 shared models: all ordered pairs of human
segmentations plus the trivial ``none`` / ``every`` segmentations against each human one)
and requires agreement to 1e-4 absolute on every metric.
"""

from __future__ import annotations

import csv
import itertools
import re
from collections import defaultdict
from functools import lru_cache

import numpy as np
import pytest

from volseg.errors import ParseError
from volseg.mesh import (
    TriMesh,
    face_adjacency,
    face_areas,
    normalize_labels,
    read_off_mesh,
    read_seg,
    split_into_connected_parts,
    vertex_labels_to_faces,
)
from volseg.metrics import (
    METRIC_NAMES,
    MeshMetricsContext,
    consistency_error,
    cut_discrepancy,
    evaluate_pair,
    hamming_distance,
    rand_index_error,
)

from volseg_test_shared_data import SHARED_DATA, shared_path


PAIRS_CSV = ("psb", "reference_metrics", "pairs_segEval.csv")
TOL = 1e-4

# ---------------------------------------------------------------------------------------
# tiny meshes
# vertices 0:+x 1:-x 2:+y 3:-y 4:+z 5:-z; face k is the octant (sx, sy, sz) of
# itertools.product((+1, -1), repeat=3): 0:+++ 1:++- 2:+-+ 3:+-- 4:-++ 5:-+- 6:--+ 7:---
OCTA_FACES = np.array(
    [
        [0 if sx > 0 else 1, 2 if sy > 0 else 3, 4 if sz > 0 else 5]
        for sx, sy, sz in itertools.product((1, -1), repeat=3)
    ]
)
Z_SPLIT = np.array([0, 1, 0, 1, 0, 1, 0, 1])  # top / bottom
X_SPLIT = np.array([0, 0, 0, 0, 1, 1, 1, 1])  # +x / -x
OCTANT0 = np.array([1, 0, 0, 0, 0, 0, 0, 0])  # face +++ alone


def octahedron(top: float = 1.0) -> TriMesh:
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, top], [0, 0, -1]], dtype=float)
    return TriMesh(v, OCTA_FACES)


# ---------------------------------------------------------------------------------------
# mesh.py


def test_octahedron_topology():
    m = octahedron()
    assert m.faces.dtype == np.int64 and m.vertices.dtype == np.float64
    np.testing.assert_allclose(face_areas(m), np.sqrt(3) / 2)
    pairs = face_adjacency(m)
    assert pairs.shape == (12, 2)
    assert np.all(pairs[:, 0] < pairs[:, 1])
    assert np.all(np.bincount(pairs.ravel(), minlength=8) == 3)
    # faces sharing an edge differ in exactly one octant sign
    octs = np.array(list(itertools.product((1, -1), repeat=3)))
    assert np.all((octs[pairs[:, 0]] != octs[pairs[:, 1]]).sum(axis=1) == 1)


def test_stretched_octahedron_areas():
    a = face_areas(octahedron(top=2.0))
    np.testing.assert_allclose(a[Z_SPLIT == 0], 1.5)  # |(2, 2, 1)| / 2
    np.testing.assert_allclose(a[Z_SPLIT == 1], np.sqrt(3) / 2)


def test_read_off_and_seg(tmp_path):
    off = tmp_path / "t.off"
    off.write_text("OFF\n# a comment\n4 2 5\n0 0 0\n1 0 0\n0 1 0\n1 1 0\n3 0 1 2\n3 1 3 2\n")
    m = read_off_mesh(off)
    assert m.vertices.shape == (4, 3) and m.faces.tolist() == [[0, 1, 2], [1, 3, 2]]
    seg = tmp_path / "t.seg"
    seg.write_text("3\n0\n")
    s = read_seg(seg)
    assert s.dtype == np.int64 and s.tolist() == [3, 0]
    quad = tmp_path / "q.off"
    quad.write_text("OFF\n4 1 4\n0 0 0\n1 0 0\n0 1 0\n1 1 0\n4 0 1 3 2\n")
    with pytest.raises(ParseError):
        read_off_mesh(quad)
    bad = tmp_path / "b.off"
    bad.write_text("PLY\n")
    with pytest.raises(ParseError):
        read_off_mesh(bad)


def test_read_psb_model_matches_manifest():
    m = read_off_mesh(shared_path("psb", "off", "125.off"))
    assert (m.n_vertices, m.n_faces) == (1343, 2682)
    s = read_seg(shared_path("psb", "seg", "125", "125_0.seg"))
    assert s.shape == (2682,) and s.max() + 1 == 5


def test_normalize_labels():
    lab, k = normalize_labels([7, 3, 3, 10, 7])
    assert k == 3 and lab.tolist() == [1, 0, 0, 2, 1]
    lab, k = normalize_labels([0, 2, 2, 5])
    assert k == 3 and lab.tolist() == [0, 1, 1, 2]
    lab, k = normalize_labels([-4, 1])
    assert k == 2 and lab.tolist() == [0, 1]


def test_split_into_connected_parts():
    m = octahedron()
    # quadrants (+x,+y) and (-x,-y) share label 0 but no edge; same for label 5
    labels = np.array([0, 0, 5, 5, 5, 5, 0, 0])
    assert split_into_connected_parts(m, labels).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    # numbering follows the first face of each part
    assert split_into_connected_parts(m, labels[::-1].copy()).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    # connected labels are kept (renumbered by first face)
    assert split_into_connected_parts(m, 9 - Z_SPLIT * 9).tolist() == [0, 1, 0, 1, 0, 1, 0, 1]
    assert split_into_connected_parts(m, np.zeros(8, int)).tolist() == [0] * 8
    # two separate triangles with one label -> two parts
    two = TriMesh(np.vstack([np.eye(3), np.eye(3) + 5]), [[0, 1, 2], [3, 4, 5]])
    assert split_into_connected_parts(two, [4, 4]).tolist() == [0, 1]


def test_split_keeps_psb_human_segmentation():
    m = read_off_mesh(shared_path("psb", "off", "125.off"))
    s = read_seg(shared_path("psb", "seg", "125", "125_3.seg"))
    out = split_into_connected_parts(m, s)
    assert out.max() + 1 == s.max() + 1
    # same partition (one connected part per human label)
    pairs = np.unique(np.stack([s, out], axis=1), axis=0)
    assert len(pairs) == s.max() + 1


def test_vertex_labels_to_faces():
    m = octahedron()
    vl = np.array([7, 8, 7, 9, 8, 9])  # +x -x +y -y +z -z
    # majority of the 3 corners; all different -> label of the face's first corner
    assert vertex_labels_to_faces(m, vl).tolist() == [7, 7, 7, 9, 8, 8, 8, 9]
    assert vertex_labels_to_faces(m, np.full(6, 2)).tolist() == [2] * 8


# ---------------------------------------------------------------------------------------
# metrics: hand-computed values


def test_cut_discrepancy_regular_octahedron():
    ctx = MeshMetricsContext(octahedron())
    assert ctx.mean_radius == pytest.approx(1 / np.sqrt(3))
    assert ctx.prepare(Z_SPLIT).cut_vertices.tolist() == [0, 1, 2, 3]
    assert ctx.prepare(X_SPLIT).cut_vertices.tolist() == [2, 3, 4, 5]
    # C1 = {±x, ±y}, C2 = {±y, ±z}: ±y at 0, the others one edge (√2) away; 8 cut vertices
    expected = 4 * np.sqrt(2) / (8 / np.sqrt(3))
    assert expected == pytest.approx(np.sqrt(6) / 2)
    assert cut_discrepancy(ctx, Z_SPLIT, X_SPLIT) == pytest.approx(expected)
    assert cut_discrepancy(ctx, Z_SPLIT, Z_SPLIT) == 0.0
    assert cut_discrepancy(ctx, np.zeros(8, int), X_SPLIT) is None
    assert cut_discrepancy(ctx, X_SPLIT, np.zeros(8, int)) is None


def test_cut_discrepancy_stretched_octahedron():
    m = octahedron(top=2.0)
    # r̄ by hand: top centroids (±1, ±1, 2)/3 with area 3/2, bottom (±1, ±1, -1)/3 with area √3/2
    at, ab = 1.5, np.sqrt(3) / 2
    area = 4 * at + 4 * ab
    cz = (4 * at * 2 / 3 + 4 * ab * (-1 / 3)) / area
    rt = np.sqrt(2 / 9 + (2 / 3 - cz) ** 2)
    rb = np.sqrt(2 / 9 + (-1 / 3 - cz) ** 2)
    rbar = (4 * at * rt + 4 * ab * rb) / area
    ctx = MeshMetricsContext(m)
    assert ctx.mean_radius == pytest.approx(rbar)
    # x-split cuts {±y, ±z}, z-split cuts {±x, ±y}: +z is √5 from the equator, -z √2, ±x √2 from ±y
    expected = (np.sqrt(5) + 3 * np.sqrt(2)) / (8 * rbar)
    assert cut_discrepancy(m, X_SPLIT, Z_SPLIT) == pytest.approx(expected)
    assert cut_discrepancy(m, Z_SPLIT, X_SPLIT) == pytest.approx(expected)


def test_hamming_regular_octahedron():
    m = octahedron()
    hd, rm, rf = hamming_distance(m, Z_SPLIT, OCTANT0)
    # overlaps (faces): top∩rest 3, top∩octant 1, bottom∩rest 4
    assert (rm, rf, hd) == pytest.approx((3 / 8, 1 / 8, 1 / 4))
    assert hamming_distance(m, OCTANT0, Z_SPLIT) == pytest.approx((1 / 4, 1 / 8, 3 / 8))
    assert hamming_distance(m, np.zeros(8, int), Z_SPLIT) == pytest.approx((0.25, 0.0, 0.5))
    assert hamming_distance(m, np.arange(8), Z_SPLIT) == pytest.approx((0.375, 0.75, 0.0))


def test_hamming_is_area_weighted():
    m = octahedron(top=2.0)
    # x-halves have area 3 + √3, split by z into 3 (top) and √3 (bottom)
    hd, rm, rf = hamming_distance(m, X_SPLIT, Z_SPLIT)
    r = np.sqrt(3) / (3 + np.sqrt(3))
    assert (rm, rf, hd) == pytest.approx((0.5, r, (0.5 + r) / 2))


def test_rand_index_error_integer_division_quirk():
    # Σ C(n_i,2) = 12, Σ C(m_j,2) = 21, Σ C(n_ij,2) = 3 + 6 -> 15 disagreeing pairs of 28;
    # the evaluator divides by N·⌊(N-1)/2⌋ = 24 for N = 8
    assert rand_index_error(Z_SPLIT, OCTANT0) == pytest.approx(15 / 24)
    assert rand_index_error(X_SPLIT, Z_SPLIT) == pytest.approx(16 / 24)
    assert rand_index_error(Z_SPLIT, Z_SPLIT + 4) == 0.0
    # odd N: exact C(N,2)
    assert rand_index_error([0, 0, 1], [0, 1, 1]) == pytest.approx(2 / 3)
    assert rand_index_error([0, 0, 0, 1, 1], [0, 0, 0, 0, 0]) == pytest.approx(6 / 10)


def test_consistency_error_hand_values():
    m = octahedron()
    ce = consistency_error(m, Z_SPLIT, OCTANT0)
    # E12 per face: 1/4 (3 top faces in "rest"), 3/4 (octant face), 0 (bottom); Σ = 1.5
    # E21: 4/7, 0, 3/7, Σ = 24/7; LCE = (3·1/4) / 8
    assert ce["GCE_facecount"] == pytest.approx(1.5 / 8)
    assert ce["LCE_facecount"] == pytest.approx(0.75 / 8)
    assert ce["GCE_areaset"] == pytest.approx(1.5 / 8)  # equal areas: same as face counts
    assert ce["LCE_areaset"] == pytest.approx(0.75 / 8)

    ce = consistency_error(octahedron(top=2.0), X_SPLIT, Z_SPLIT)
    # an x-half (area 3 + √3) loses its bottom quarter (√3) for a top face: E12 = r; bottom: 1 - r
    r = np.sqrt(3) / (3 + np.sqrt(3))
    assert ce["GCE_facecount"] == pytest.approx(0.5)
    assert ce["LCE_facecount"] == pytest.approx(0.5)
    assert ce["GCE_areaset"] == pytest.approx(0.5)  # Σ E12 = 4·r + 4·(1-r) = 4, Σ E21 = 8·1/2
    # top faces: min(r, 1/2) = r, bottom faces: min(1-r, 1/2) = 1/2
    assert ce["LCE_areaset"] == pytest.approx((4 * r + 4 * 0.5) / 8)
    assert ce["LCE_areaset"] < ce["LCE_facecount"]


def test_consistency_error_trivial_cases():
    m = octahedron()
    zero = dict.fromkeys(["GCE_facecount", "LCE_facecount", "GCE_areaset", "LCE_areaset"], 0.0)
    assert consistency_error(m, np.zeros(8, int), Z_SPLIT) == zero
    assert consistency_error(m, Z_SPLIT, np.arange(8)) == zero
    assert consistency_error(m, Z_SPLIT, X_SPLIT)["GCE_facecount"] > 0


def test_evaluate_pair_keys_and_label_gaps():
    m = octahedron(top=2.0)
    res = evaluate_pair(m, X_SPLIT, Z_SPLIT)
    assert tuple(res) == METRIC_NAMES
    assert all(isinstance(v, float) for v in res.values())
    # gaps, offsets and permutations of labels change nothing
    res2 = evaluate_pair(MeshMetricsContext(m), 100 - 7 * X_SPLIT, 3 + 40 * Z_SPLIT)
    assert res2 == pytest.approx(res)
    none = evaluate_pair(m, np.zeros(8, int), Z_SPLIT)
    assert none["CD"] is None and none["HD_Rm"] == 0.0


def _brute_force(mesh, s1, s2):
    """Per-face literal definitions (O(N²)), for cross-checking on small meshes."""
    a = face_areas(mesh)
    n = len(s1)
    e12f, e21f, e12a, e21a = [], [], [], []
    for f in range(n):
        r1, r2 = s1 == s1[f], s2 == s2[f]
        e12f.append((r1 & ~r2).sum() / r1.sum())
        e21f.append((r2 & ~r1).sum() / r2.sum())
        e12a.append(a[r1 & ~r2].sum() / a[r1].sum())
        e21a.append(a[r2 & ~r1].sum() / a[r2].sum())
    e12f, e21f, e12a, e21a = map(np.array, (e12f, e21f, e12a, e21a))
    dis = sum((s1[f] == s1[g]) != (s2[f] == s2[g]) for f in range(n) for g in range(f + 1, n))
    return {
        "GCE_facecount": min(e12f.sum(), e21f.sum()) / n,
        "LCE_facecount": np.minimum(e12f, e21f).sum() / n,
        "GCE_areaset": min(e12a.sum(), e21a.sum()) / n,
        "LCE_areaset": np.minimum(e12a, e21a).sum() / n,
        "RI_error": dis / (n * ((n - 1) // 2)),
    }


def _sphere_mesh(n_lat=7, n_lon=9):
    """A closed UV sphere with irregular face areas (no external dependency)."""
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    ring = np.stack(np.meshgrid(th, ph, indexing="ij"), axis=-1).reshape(-1, 2)
    st, sp_, ct = np.sin(ring[:, 0]), np.sin(ring[:, 1]), np.cos(ring[:, 0])
    body = np.c_[st * np.cos(ring[:, 1]), 0.7 * st * sp_, 1.3 * ct]
    v = np.vstack([[0, 0, 1.3], body, [0, 0, -1.3]])
    idx = lambda r, c: 1 + r * n_lon + (c % n_lon)  # noqa: E731
    faces = [[0, idx(0, c), idx(0, c + 1)] for c in range(n_lon)]
    for r in range(n_lat - 2):
        for c in range(n_lon):
            faces += [[idx(r, c), idx(r + 1, c), idx(r + 1, c + 1)], [idx(r, c), idx(r + 1, c + 1), idx(r, c + 1)]]
    last = len(v) - 1
    faces += [[last, idx(n_lat - 2, c + 1), idx(n_lat - 2, c)] for c in range(n_lon)]
    return TriMesh(v, np.array(faces))


def test_vectorised_metrics_match_brute_force():
    m = _sphere_mesh()
    rng = np.random.default_rng(0)
    c = m.vertices[m.faces].mean(axis=1)
    for trial in range(6):
        s1 = (c[:, 2] > rng.uniform(-1, 1)).astype(int) + 2 * (c[:, 0] > rng.uniform(-0.5, 0.5))
        s2 = rng.integers(0, 3 + trial, size=m.n_faces)
        ref = _brute_force(m, normalize_labels(s1)[0], normalize_labels(s2)[0])
        got = evaluate_pair(m, s1, s2)
        for k, v in ref.items():
            assert got[k] == pytest.approx(v, abs=1e-12), k


def test_symmetries_on_psb_model():
    mesh = read_off_mesh(shared_path("psb", "off", "125.off"))
    ctx = MeshMetricsContext(mesh)
    segs = [ctx.prepare(read_seg(shared_path("psb", "seg", "125", f"125_{k}.seg"))) for k in (0, 7, 11)]
    rng = np.random.default_rng(1)
    segs.append(ctx.prepare(rng.integers(0, 6, size=mesh.n_faces)))
    for a, b in itertools.permutations(segs, 2):
        ab, ba = evaluate_pair(ctx, a, b), evaluate_pair(ctx, b, a)
        for k in ("CD", "HD", "RI_error", "GCE_facecount", "LCE_facecount", "GCE_areaset", "LCE_areaset"):
            assert ab[k] == pytest.approx(ba[k], abs=1e-12), k
        assert ab["HD_Rm"] == pytest.approx(ba["HD_Rf"], abs=1e-12)
        assert ab["HD_Rf"] == pytest.approx(ba["HD_Rm"], abs=1e-12)
        assert ab["HD"] == pytest.approx((ab["HD_Rm"] + ab["HD_Rf"]) / 2)
    for s in segs:
        same = evaluate_pair(ctx, s, s)
        assert all(v == pytest.approx(0.0, abs=1e-12) for v in same.values())


# ---------------------------------------------------------------------------------------
# conformance with the benchmark's evaluator


@lru_cache(maxsize=1)
def _reference_rows() -> dict[str, list[dict]]:
    by_model: dict[str, list[dict]] = defaultdict(list)
    with open(shared_path(*PAIRS_CSV), newline="") as fh:
        for row in csv.DictReader(fh):
            by_model[row["model_id"]].append(row)
    return dict(by_model)


def _model_ids() -> list[str]:
    p = SHARED_DATA.joinpath(*PAIRS_CSV)
    if not p.exists():
        return ["<shared data missing>"]
    with open(p, newline="") as fh:
        return sorted({row["model_id"] for row in csv.DictReader(fh)}, key=int)


_DEVIATION: dict[str, float] = defaultdict(float)


@pytest.mark.shared_data
@pytest.mark.parametrize("model_id", _model_ids())
def test_conformance_with_segEval(model_id):
    rows = _reference_rows().get(model_id)
    assert rows, f"no reference rows for model {model_id}"
    ctx = MeshMetricsContext(read_off_mesh(shared_path("psb", "off", f"{model_id}.off")))
    seg_dir = shared_path("psb", "seg", model_id)
    n_human = len([p for p in seg_dir.iterdir() if re.fullmatch(rf"{model_id}_\d+\.seg", p.name)])
    # every ordered human pair plus none/every against each human segmentation
    assert len(rows) == n_human * (n_human - 1) + 2 * n_human

    prepared = {}

    def seg(name: str):
        if name not in prepared:
            if name == "none":
                lab = np.zeros(ctx.n_faces, dtype=np.int64)
            elif name == "every":
                lab = np.arange(ctx.n_faces, dtype=np.int64)
            else:
                lab = read_seg(seg_dir / f"{model_id}_{name}.seg")
            prepared[name] = ctx.prepare(lab)
        return prepared[name]

    failures = []
    for row in rows:
        got = evaluate_pair(ctx, seg(row["evaluated_seg"]), seg(row["reference_seg"]))
        for k in METRIC_NAMES:
            want = row[k]
            if k == "CD" and (want == "" or got[k] is None):
                if (want == "") != (got[k] is None):
                    failures.append((row["evaluated_seg"], row["reference_seg"], k, want, got[k]))
                continue
            dev = abs(got[k] - float(want))
            _DEVIATION[k] = max(_DEVIATION[k], dev)
            if not dev <= TOL:
                failures.append((row["evaluated_seg"], row["reference_seg"], k, want, got[k]))
    assert not failures, f"model {model_id}: {len(failures)} mismatches, first: {failures[:5]}"


def test_conformance_report(request):
    """Log the largest deviation seen per metric (runs after the conformance tests)."""
    if not _DEVIATION:
        pytest.skip("conformance tests did not run in this session")
    report = ", ".join(f"{k}={_DEVIATION[k]:.2g}" for k in METRIC_NAMES)
    request.node.user_properties.append(("max_abs_deviation", dict(_DEVIATION)))
    print(f"\nmax abs deviation vs segEval: {report}")
    assert max(_DEVIATION.values()) <= TOL
