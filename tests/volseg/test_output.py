"""Writing results (volseg.output): labelled PLY, label lists, NRRD and NPY volumes."""

from __future__ import annotations

import gzip
import io
import json

import nrrd
import numpy as np
import plyfile
import pytest

from volseg.errors import UnsupportedFormat
from volseg.io import read_cloud
from volseg.output import (
    LABEL_PALETTE,
    UNLABELLED_COLOUR,
    face_labels,
    label_colors,
    labelled_ply_bytes,
    labels_bytes,
    volume_nrrd_bytes,
    volume_npy_bytes,
    write_labelled_ply,
    write_labels,
    write_volume_npy,
    write_volume_nrrd,
)

RNG = np.random.default_rng(7)

# Okabe–Ito with grey for its black (the R Graphics Cookbook's colour-blind palette): black vanishes
# on the page's dark view
OKABE_ITO = np.array([
    [0xE6, 0x9F, 0x00], [0x56, 0xB4, 0xE9], [0x00, 0x9E, 0x73], [0xF0, 0xE4, 0x42],
    [0x00, 0x72, 0xB2], [0xD5, 0x5E, 0x00], [0xCC, 0x79, 0xA7], [0x99, 0x99, 0x99],
], dtype=np.uint8)


def _input_properties(n: int) -> np.ndarray:
    """What read_cloud gives for a scanner PLY: float32 xyz plus extras."""
    table = np.empty(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("confidence", "f4"),
                               ("intensity", "u1"), ("ring", "i2")])
    for name in ("x", "y", "z", "confidence"):
        table[name] = RNG.normal(size=n)
    table["intensity"] = RNG.integers(0, 256, n)
    table["ring"] = RNG.integers(-100, 100, n)
    return table


def _points_of(table: np.ndarray) -> np.ndarray:
    return np.stack([table[c] for c in "xyz"], axis=1).astype(np.float64)


def _read_vertex(data: bytes) -> np.ndarray:
    return plyfile.PlyData.read(io.BytesIO(data))["vertex"].data


# --------------------------------------------------------------------------- palette


def test_palette_is_okabe_ito_with_grey_then_tol_muted():
    assert LABEL_PALETTE.dtype == np.uint8 and LABEL_PALETTE.shape == (17, 3)
    np.testing.assert_array_equal(LABEL_PALETTE[:8], OKABE_ITO)
    np.testing.assert_array_equal(LABEL_PALETTE[8], [0xCC, 0x66, 0x77])  # Tol muted "rose"
    assert len({tuple(c) for c in LABEL_PALETTE}) == 17
    assert not LABEL_PALETTE.flags.writeable


def test_label_colors_cycle_and_grey_for_unlabelled():
    labels = np.array([0, 7, 16, 17, 35, -1])
    colours = label_colors(labels)
    assert colours.dtype == np.uint8 and colours.shape == (6, 3)
    np.testing.assert_array_equal(colours[:3], LABEL_PALETTE[[0, 7, 16]])
    np.testing.assert_array_equal(colours[3], LABEL_PALETTE[0])
    np.testing.assert_array_equal(colours[4], LABEL_PALETTE[1])
    np.testing.assert_array_equal(colours[5], UNLABELLED_COLOUR)
    with pytest.raises(ValueError, match="integers"):
        label_colors([0.5, 1.0])


# --------------------------------------------------------------------------- labelled PLY


@pytest.mark.parametrize("binary", [True, False])
def test_labelled_ply_keeps_every_property_and_adds_label_and_colours(binary):
    table = _input_properties(60)
    labels = RNG.integers(0, 20, 60)
    data = labelled_ply_bytes(_points_of(table), labels, table, binary=binary)

    assert (b"format binary_little_endian 1.0" if binary else b"format ascii 1.0") in data[:80]
    vertex = _read_vertex(data)
    assert vertex.dtype.names == (*table.dtype.names, "label", "red", "green", "blue")
    for name in table.dtype.names:
        assert vertex.dtype[name].newbyteorder("=") == table.dtype[name]
        np.testing.assert_array_equal(vertex[name], table[name])  # same order, same values
    assert vertex.dtype["label"] == np.dtype("<i4")
    np.testing.assert_array_equal(vertex["label"], labels)
    colours = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1)
    assert colours.dtype == np.uint8
    np.testing.assert_array_equal(colours, LABEL_PALETTE[labels % 17])


def test_labelled_ply_keeps_the_inputs_label_and_colours_under_other_names(tmp_path):
    """A coloured scan (or one labelled before) keeps its colours and labels as ``input_red`` … and
    ``input_label``; ``red green blue`` and ``label`` are the segmentation's, for viewers."""
    table = np.empty(10, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1"), ("green", "u1"),
                                ("blue", "u1"), ("alpha", "u1"), ("label", "u2"), ("input_label", "f4")])
    for name in "xyz":
        table[name] = RNG.normal(size=10)
    colours = RNG.integers(0, 256, (10, 3))
    table["red"], table["green"], table["blue"] = colours.T
    table["alpha"] = 200
    table["label"] = 999
    table["input_label"] = 0.5  # taken: the input's label becomes input_input_label
    labels = np.arange(10)
    path = tmp_path / "relabelled.ply"
    write_labelled_ply(path, _points_of(table), labels, table)

    vertex = plyfile.PlyData.read(str(path))["vertex"].data
    assert vertex.dtype.names == ("x", "y", "z", "input_red", "input_green", "input_blue", "alpha",
                                  "input_input_label", "input_label", "label", "red", "green", "blue")
    np.testing.assert_array_equal(vertex["label"], labels)
    np.testing.assert_array_equal(np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1), LABEL_PALETTE[labels])
    np.testing.assert_array_equal(np.stack([vertex["input_red"], vertex["input_green"], vertex["input_blue"]], 1),
                                  colours)
    assert vertex.dtype["input_red"] == np.dtype("u1") and vertex.dtype["input_input_label"] == np.dtype("<u2")
    np.testing.assert_array_equal(vertex["input_input_label"], 999)
    np.testing.assert_array_equal(vertex["input_label"], np.float32(0.5))
    np.testing.assert_array_equal(vertex["alpha"], 200)


def test_labelled_ply_without_properties_writes_exact_doubles():
    points = RNG.normal(size=(25, 3))  # not float32-representable
    vertex = _read_vertex(labelled_ply_bytes(points, np.zeros(25, dtype=int), binary=False))
    assert vertex.dtype.names == ("x", "y", "z", "label", "red", "green", "blue")
    assert vertex.dtype["x"] == np.dtype("f8")
    np.testing.assert_array_equal(_points_of(vertex), points)


def test_labelled_ply_converts_types_ply_lacks():
    table = np.empty(5, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("gps_time", "i8"), ("flag", "?")])
    for name in "xyz":
        table[name] = RNG.normal(size=5)
    table["gps_time"] = 2**40 + np.arange(5)
    table["flag"] = [True, False, True, True, False]
    vertex = _read_vertex(labelled_ply_bytes(_points_of(table), np.arange(5), table))
    np.testing.assert_array_equal(vertex["gps_time"], table["gps_time"])  # exact in a double
    np.testing.assert_array_equal(vertex["flag"], [1, 0, 1, 1, 0])


def test_labelled_ply_to_an_open_file_and_argument_checks():
    points = RNG.normal(size=(4, 3))
    buffer = io.BytesIO()
    write_labelled_ply(buffer, points, [0, 1, 2, 3])
    assert buffer.getvalue() == labelled_ply_bytes(points, [0, 1, 2, 3])
    with pytest.raises(ValueError, match="3 labels for 4 points"):
        labelled_ply_bytes(points, [0, 1, 2])
    with pytest.raises(ValueError, match="rows for 4 points"):
        labelled_ply_bytes(points, [0, 1, 2, 3], _input_properties(5))


def test_labelled_ply_reads_back_with_read_cloud():
    table = _input_properties(30)
    labels = RNG.integers(0, 5, 30)
    cloud = read_cloud(labelled_ply_bytes(_points_of(table), labels, table))
    np.testing.assert_array_equal(cloud.points, _points_of(table))
    np.testing.assert_array_equal(cloud.properties["label"], labels)
    np.testing.assert_array_equal(cloud.properties["ring"], table["ring"])


def test_labelled_ply_reads_in_trimesh(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    table = _input_properties(40)
    labels = RNG.integers(0, 20, 40)
    path = tmp_path / "labelled.ply"
    write_labelled_ply(path, _points_of(table), labels, table)

    loaded = trimesh.load(path, process=False)
    np.testing.assert_array_equal(np.asarray(loaded.vertices), _points_of(table))
    np.testing.assert_array_equal(np.asarray(loaded.colors)[:, :3], LABEL_PALETTE[labels % 17])
    raw = loaded.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_array_equal(raw["label"], labels)
    np.testing.assert_array_equal(raw["confidence"], table["confidence"])


def test_labelled_ply_reads_in_open3d(tmp_path):
    try:
        import open3d as o3d
    except ImportError as exc:  # e.g. libusb missing on a minimal machine
        pytest.skip(f"open3d not importable: {exc}")
    table = _input_properties(40)
    labels = RNG.integers(0, 20, 40)
    path = tmp_path / "labelled.ply"
    write_labelled_ply(path, _points_of(table), labels, table)

    legacy = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(np.asarray(legacy.points), _points_of(table))
    np.testing.assert_array_equal(np.round(np.asarray(legacy.colors) * 255).astype(np.uint8),
                                  LABEL_PALETTE[labels % 17])
    tensor = o3d.t.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(tensor.point["label"].numpy().ravel(), labels)
    np.testing.assert_array_equal(tensor.point["intensity"].numpy().ravel(), table["intensity"])


# --------------------------------------------------------------------------- labelled mesh

# six points, the last one added on the faces (no face uses it); each face's label by hand
MESH_POINTS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1], [0.2, 0.2, 0]], dtype=np.float64)
MESH_LABELS = np.array([0, 0, 1, 1, 2, 0])
MESH_FACES = np.array([[0, 1, 2],   # 0 0 1: two corners share 0
                       [2, 3, 0],   # 1 1 0: 1
                       [0, 2, 4],   # 0 1 2: all differ, the first corner's 0
                       [4, 2, 3],   # 2 1 1: the last two share 1
                       [1, 4, 0]])  # 0 2 0: the first and the last share 0
MESH_FACE_LABELS = np.array([0, 1, 0, 1, 0])


def _random_mesh(n_points: int, n_faces: int):
    points = RNG.normal(size=(n_points, 3))
    return points, RNG.integers(0, 9, n_points), RNG.integers(0, n_points, (n_faces, 3))


@pytest.mark.parametrize("binary", [True, False])
def test_labelled_mesh_ply_has_its_faces_with_the_corners_majority_label(binary):
    ply = plyfile.PlyData.read(io.BytesIO(labelled_ply_bytes(MESH_POINTS, MESH_LABELS, binary=binary,
                                                             faces=MESH_FACES)))
    assert [e.name for e in ply.elements] == ["vertex", "face"] and ply.text == (not binary)
    assert ply.comments == ["volseg labelled mesh"]
    np.testing.assert_array_equal(ply["vertex"].data["label"], MESH_LABELS)
    face = ply["face"].data
    np.testing.assert_array_equal(np.stack(face["vertex_indices"]), MESH_FACES)
    np.testing.assert_array_equal(face["label"], MESH_FACE_LABELS)
    np.testing.assert_array_equal(np.stack([face["red"], face["green"], face["blue"]], axis=1),
                                  OKABE_ITO[MESH_FACE_LABELS])
    np.testing.assert_array_equal(face_labels(MESH_FACES, MESH_LABELS), MESH_FACE_LABELS)


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("with_faces", [True, False])
def test_labelled_ply_is_written_as_plyfile_writes_it(binary, with_faces):
    """Each element is written in one array operation; plyfile, reading the file back and writing
    it row by row itself, gives the same bytes (floats, small and unsigned integers, negative labels)."""
    points, labels, faces = _random_mesh(300, 2000)
    labels[::7] = -1
    table = _input_properties(300)
    extra = np.empty(300, dtype=table.dtype.descr + [("count", "<u4"), ("weight", "<f8")])
    for name in table.dtype.names:
        extra[name] = table[name]
    extra["count"], extra["weight"] = RNG.integers(0, 2**32, 300), RNG.normal(size=300) * 1e7
    data = labelled_ply_bytes(points, labels, extra, binary=binary, faces=faces if with_faces else None)
    buffer = io.BytesIO()
    plyfile.PlyData.read(io.BytesIO(data)).write(buffer)
    assert buffer.getvalue() == data
    ply = plyfile.PlyData.read(io.BytesIO(data))
    assert ply.text == (not binary) and ("face" in ply) == with_faces
    np.testing.assert_array_equal(ply["vertex"].data["count"], extra["count"])


@pytest.mark.parametrize("binary", [True, False])
def test_a_vertex_list_property_is_kept_beside_the_faces(binary):
    table = np.empty(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("neighbours", "O")])
    for k, axis in enumerate("xyz"):
        table[axis] = np.arange(3) + k
    table["neighbours"] = [np.array([1, 2], dtype="i4"), np.array([0], dtype="i4"), np.array([0, 1], dtype="i4")]
    data = labelled_ply_bytes(_points_of(table), [0, 1, 1], table, binary=binary, faces=[[0, 1, 2]])
    ply = plyfile.PlyData.read(io.BytesIO(data))
    assert [list(v) for v in ply["vertex"].data["neighbours"]] == [[1, 2], [0], [0, 1]]
    assert list(ply["face"].data["label"]) == [1] and list(ply["face"].data["vertex_indices"][0]) == [0, 1, 2]


def test_labelled_mesh_ply_faces_get_their_corners_majority_label():
    points, labels, faces = _random_mesh(300, 2000)
    face = plyfile.PlyData.read(io.BytesIO(labelled_ply_bytes(points, labels, faces=faces)))["face"].data
    np.testing.assert_array_equal(np.stack(face["vertex_indices"]), faces)
    corners = labels[faces]
    expected = [max(row, key=lambda v: (list(row).count(v), -list(row).index(v))) for row in corners]
    np.testing.assert_array_equal(face["label"], expected)  # counted corner by corner


def test_labelled_mesh_ply_reads_in_trimesh_as_a_mesh(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    path = tmp_path / "labelled.ply"
    write_labelled_ply(path, MESH_POINTS, MESH_LABELS, faces=MESH_FACES)
    mesh = trimesh.load(path, process=False)
    assert isinstance(mesh, trimesh.Trimesh)
    np.testing.assert_array_equal(mesh.faces, MESH_FACES)
    np.testing.assert_array_equal(np.asarray(mesh.vertices), MESH_POINTS)
    # trimesh shows the vertices' colours where a PLY has both; the faces' are in its raw table
    np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], OKABE_ITO[MESH_LABELS])
    raw = mesh.metadata["_ply_raw"]["face"]["data"]
    np.testing.assert_array_equal(raw["label"], MESH_FACE_LABELS)
    np.testing.assert_array_equal(np.stack([raw["red"], raw["green"], raw["blue"]], axis=1),
                                  OKABE_ITO[MESH_FACE_LABELS])


def test_labelled_mesh_ply_reads_in_open3d(tmp_path):
    try:
        import open3d as o3d
    except ImportError as exc:  # e.g. libusb missing on a minimal machine
        pytest.skip(f"open3d not importable: {exc}")
    points, labels, faces = _random_mesh(50, 80)
    path = tmp_path / "labelled.ply"
    write_labelled_ply(path, points, labels, faces=faces)
    mesh = o3d.io.read_triangle_mesh(str(path))
    np.testing.assert_array_equal(np.asarray(mesh.triangles), faces)
    np.testing.assert_array_equal(np.asarray(mesh.vertices), points)
    np.testing.assert_array_equal(np.round(np.asarray(mesh.vertex_colors) * 255).astype(np.uint8),
                                  label_colors(labels))


def test_labelled_mesh_ply_refuses_faces_that_do_not_fit():
    with pytest.raises(ValueError, match="outside 0 … 5"):
        labelled_ply_bytes(MESH_POINTS, MESH_LABELS, faces=[[0, 1, 6]])
    with pytest.raises(ValueError, match=r"\(F, 3\) integer array"):
        labelled_ply_bytes(MESH_POINTS, MESH_LABELS, faces=[[0, 1, 2, 3]])
    with pytest.raises(ValueError, match=r"\(F, 3\) integer array"):
        labelled_ply_bytes(MESH_POINTS, MESH_LABELS, faces=[[0.0, 1.0, 2.0]])
    empty = plyfile.PlyData.read(io.BytesIO(labelled_ply_bytes(MESH_POINTS, MESH_LABELS,
                                                               faces=np.empty((0, 3), dtype=int))))
    assert empty["face"].count == 0 and empty["vertex"].count == 6


# --------------------------------------------------------------------------- label lists


def test_labels_in_npy_json_csv(tmp_path):
    labels = np.array([3, 0, 0, 2, 1], dtype=np.int64)
    array = np.load(io.BytesIO(labels_bytes(labels, "npy")), allow_pickle=False)
    assert array.dtype == np.int32
    np.testing.assert_array_equal(array, labels)
    assert json.loads(labels_bytes(labels, "json")) == {"labels": [3, 0, 0, 2, 1]}
    assert labels_bytes(labels, "CSV").decode() == "index,label\n0,3\n1,0\n2,0\n3,2\n4,1\n"
    path = tmp_path / "labels.csv"
    write_labels(path, labels, "csv")
    assert path.read_bytes() == labels_bytes(labels, "csv")
    with pytest.raises(UnsupportedFormat, match="'xml'"):
        labels_bytes(labels, "xml")


# --------------------------------------------------------------------------- volumes


def _volume() -> np.ndarray:
    volume = np.arange(3 * 4 * 5, dtype=np.float64).reshape(3, 4, 5) / 7.0
    volume[0, 0, 0] = np.nan  # outside the shape
    volume[2, 3, 1] = np.nan
    return volume


def test_nrrd_round_trip_with_pynrrd(tmp_path):
    volume, origin, spacing = _volume(), (-1.5, 0.25, 10.0), 0.125
    path = tmp_path / "mode1.nrrd"
    write_volume_nrrd(path, volume, origin, spacing)

    data, header = nrrd.read(str(path))
    np.testing.assert_array_equal(data, volume)  # NaN positions compare equal too
    np.testing.assert_array_equal(header["space origin"], origin)
    np.testing.assert_array_equal(header["space directions"], np.diag([spacing] * 3))
    assert header["space"] == "left-posterior-superior"
    assert list(header["sizes"]) == [3, 4, 5]
    assert path.read_bytes() == volume_nrrd_bytes(volume, origin, spacing)


def test_nrrd_fastest_axis_is_x():
    """The file's first axis (fastest in memory) must be numpy axis 0, i.e. x."""
    volume = _volume()
    content = volume_nrrd_bytes(volume, (0, 0, 0), (1.0, 2.0, 3.0))
    head, _, payload = content.partition(b"\n\n")
    assert b"sizes: 3 4 5" in head
    assert b"space directions: (1,0,0) (0,2,0) (0,0,3)" in head
    samples = np.frombuffer(gzip.decompress(payload), dtype="<f8")
    np.testing.assert_array_equal(samples, volume.ravel(order="F"))
    assert samples[1] == volume[1, 0, 0]


def test_nrrd_rejects_bad_geometry():
    with pytest.raises(ValueError, match="spacing"):
        volume_nrrd_bytes(_volume(), (0, 0, 0), 0.0)
    with pytest.raises(ValueError, match="three-dimensional"):
        volume_nrrd_bytes(np.zeros((3, 3)), (0, 0, 0), 1.0)
    with pytest.raises(ValueError, match="origin"):
        volume_nrrd_bytes(_volume(), (0, 0), 1.0)


def test_volume_npy_round_trip(tmp_path):
    volume = _volume()
    path = tmp_path / "v.npy"
    write_volume_npy(path, volume)
    back = np.load(path, allow_pickle=False)
    assert back.shape == (3, 4, 5)
    np.testing.assert_array_equal(back, volume)
    assert path.read_bytes() == volume_npy_bytes(volume)
