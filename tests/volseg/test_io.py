"""Reading point clouds (volseg.io) and checking them (volseg.validate)."""

from __future__ import annotations

import functools
import hashlib
import io
import logging
import time
import tracemalloc
import warnings

import numpy as np
import plyfile
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from volseg.errors import DegenerateInput, InputError, LimitExceeded, ParseError, UnsupportedFormat, VolsegError
from volseg.io import PointCloud, cloud_id, read_cloud
from volseg.validate import distinct_points, validate_points

import volseg_test_live as live  # noqa: E402  (loaded by tests/conftest.py)
from volseg_test_shared_data import shared_path


RNG = np.random.default_rng(20190601)


# --------------------------------------------------------------------------- helpers


def _cloud(n: int = 40) -> np.ndarray:
    """A random 3-D cloud whose coordinates are exact float32 values."""
    return RNG.normal(size=(n, 3)).astype(np.float32).astype(np.float64)


def _vertex_table(points: np.ndarray) -> np.ndarray:
    """Vertices with extra properties of several PLY types."""
    n = points.shape[0]
    table = np.empty(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("confidence", "f8"),
                               ("intensity", "u1"), ("ring", "i2"), ("stamp", "u4")])
    table["x"], table["y"], table["z"] = points.T
    table["confidence"] = RNG.random(n)
    table["intensity"] = RNG.integers(0, 256, n)
    table["ring"] = RNG.integers(-300, 300, n)
    table["stamp"] = RNG.integers(0, 2**32 - 1, n)
    return table


def _ply_bytes(table: np.ndarray, *, text: bool, byte_order: str = "<", faces: np.ndarray | None = None) -> bytes:
    elements = [plyfile.PlyElement.describe(table, "vertex")]
    if faces is not None:
        face_table = np.empty(len(faces), dtype=[("vertex_indices", "O")])
        face_table["vertex_indices"] = list(faces)
        elements.append(plyfile.PlyElement.describe(face_table, "face", len_types={"vertex_indices": "u1"},
                                                    val_types={"vertex_indices": "i4"}))
    buffer = io.BytesIO()
    plyfile.PlyData(elements, text=text, byte_order=byte_order).write(buffer)
    return buffer.getvalue()


def _ascii_ply(n_announced: int, rows: list[str], properties: str = "property float x\nproperty float y\n"
               "property float z\n") -> bytes:
    header = f"ply\nformat ascii 1.0\nelement vertex {n_announced}\n{properties}end_header\n"
    return (header + "".join(r + "\n" for r in rows)).encode()


def _binary_header(n_announced: int, fmt: str = "binary_little_endian") -> bytes:
    return (f"ply\nformat {fmt} 1.0\nelement vertex {n_announced}\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n").encode()


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def _text_rows(points: np.ndarray, sep: str = " ") -> list[str]:
    return [sep.join(repr(float(v)) for v in row) for row in points]


# --------------------------------------------------------------------------- PLY round trips


@pytest.mark.parametrize("text,byte_order", [(True, "="), (False, "<"), (False, ">")],
                         ids=["ascii", "binary_le", "binary_be"])
def test_ply_round_trip_keeps_points_and_every_property(text, byte_order):
    points = _cloud(50)
    table = _vertex_table(points)
    data = _ply_bytes(table, text=text, byte_order=byte_order)
    expected_format = {"=": b"ascii", "<": b"binary_little_endian", ">": b"binary_big_endian"}[byte_order]
    assert expected_format in data[:60]

    cloud = read_cloud(data)

    assert cloud.format == "ply"
    assert cloud.points.dtype == np.float64 and cloud.points.flags.c_contiguous
    np.testing.assert_array_equal(cloud.points, points)
    assert cloud.properties.dtype.names == table.dtype.names
    for name in table.dtype.names:
        assert cloud.properties.dtype[name] == table.dtype[name].newbyteorder("=")
        assert cloud.properties.dtype[name].isnative
        np.testing.assert_array_equal(cloud.properties[name], table[name])


def test_ply_mesh_gives_its_vertices_first_and_only_them_with_mesh_vertices(tmp_path):
    points = _cloud(12)
    faces = RNG.integers(0, 12, size=(20, 3))
    path = tmp_path / "mesh.ply"
    path.write_bytes(_ply_bytes(_vertex_table(points), text=False, faces=faces))

    only = read_cloud(path, mesh="vertices")
    np.testing.assert_array_equal(only.points, points)
    assert only.source == str(path)
    assert "vertex_indices" not in only.properties.dtype.names
    assert only.triangles == 0 and only.surface_samples == 0

    # 12 random corners leave the 20 triangles between them unsampled: points are added after the vertices
    cloud = read_cloud(path)
    assert cloud.triangles == 20 and cloud.surface_samples > 0
    np.testing.assert_array_equal(cloud.points[:12], points)
    assert cloud.points.shape == (12 + cloud.surface_samples, 3)
    np.testing.assert_array_equal(cloud.properties["sampled"], np.repeat([0, 1], [12, cloud.surface_samples]))
    np.testing.assert_array_equal(cloud.properties["x"][12:], cloud.points[12:, 0].astype(np.float32))


def test_ply_with_list_element_before_vertex_is_read():
    """A rare layout: an element with list properties ahead of the vertices."""
    points = _cloud(15)
    info = np.empty(2, dtype=[("values", "O")])
    info["values"] = [np.array([1, 2, 3], dtype="i4"), np.array([7], dtype="i4")]
    for text in (False, True):
        buffer = io.BytesIO()
        plyfile.PlyData([plyfile.PlyElement.describe(info, "info"),
                         plyfile.PlyElement.describe(_vertex_table(points), "vertex")], text=text).write(buffer)
        cloud = read_cloud(buffer.getvalue(), "ply")
        np.testing.assert_array_equal(cloud.points, points)


def test_ply_with_crlf_line_ends_and_comments():
    rows = _text_rows(_cloud(5))
    data = ("ply\r\nformat ascii 1.0\r\ncomment made on windows\r\nelement vertex 5\r\nproperty float x\r\n"
            "property float y\r\nproperty float z\r\nend_header\r\n" + "\r\n".join(rows) + "\r\n").encode()
    cloud = read_cloud(data)
    assert cloud.points.shape == (5, 3)
    np.testing.assert_allclose(cloud.points, np.array([[float(v) for v in r.split()] for r in rows]), rtol=1e-7)


# --------------------------------------------------------------------------- text, OFF, NPY round trips


@pytest.mark.parametrize("sep,suffix", [(" ", "xyz"), ("\t", "txt"), (",", "csv"), (";", "csv"), ("  ", "xyz")])
def test_text_columns_round_trip(sep, suffix, tmp_path):
    points = RNG.normal(size=(30, 3))  # full float64: repr() round-trips exactly
    path = tmp_path / f"cloud.{suffix}"
    path.write_text("\n".join(_text_rows(points, sep)) + "\n")

    cloud = read_cloud(path)

    assert cloud.format == suffix
    np.testing.assert_array_equal(cloud.points, points)
    assert cloud.properties is None


def test_csv_header_and_extra_columns_become_named_properties():
    points = RNG.normal(size=(8, 3))
    extra = RNG.random((8, 2))
    lines = ["X,Y,Z,intensity,return number"]
    lines += [",".join(repr(float(v)) for v in row) for row in np.hstack([points, extra])]
    cloud = read_cloud("\n".join(lines).encode(), filename="scan.csv")

    np.testing.assert_array_equal(cloud.points, points)
    assert cloud.properties.dtype.names == ("x", "y", "z", "intensity", "return_number")
    np.testing.assert_array_equal(cloud.properties["intensity"], extra[:, 0])
    np.testing.assert_array_equal(cloud.properties["return_number"], extra[:, 1])
    assert cloud.source == "scan.csv"


def test_text_header_is_split_like_the_data():
    points = RNG.normal(size=(4, 3))
    cloud = read_cloud(("x y z\n" + "\n".join(_text_rows(points, ";"))).encode(), "txt")
    np.testing.assert_array_equal(cloud.points, points)


def test_text_extra_columns_without_header_are_numbered_and_comments_skipped():
    table = RNG.normal(size=(6, 5))
    text = "# exported by a scanner\n" + "\n".join(_text_rows(table)) + "\n\n"
    cloud = read_cloud(text.encode())  # sniffed as text columns
    assert cloud.format == "xyz"
    np.testing.assert_array_equal(cloud.points, table[:, :3])
    assert cloud.properties.dtype.names == ("x", "y", "z", "col3", "col4")
    np.testing.assert_array_equal(cloud.properties["col4"], table[:, 4])


def _off_text(points: np.ndarray, faces: np.ndarray, counts_line: str | None = None, keyword: str = "OFF",
              extra_columns: str = "") -> str:
    counts = counts_line or f"{len(points)} {len(faces)} {3 * len(faces) // 2}"
    rows = [" ".join(repr(float(v)) for v in p) + extra_columns for p in points]
    face_rows = [f"3 {a} {b} {c}" for a, b, c in faces]
    return "\n".join([keyword, counts, *rows, *face_rows]) + "\n"


def test_off_with_nonzero_edge_count_round_trips(tmp_path):
    points = RNG.normal(size=(10, 3))
    faces = RNG.integers(0, 10, size=(16, 3))
    path = tmp_path / "m.off"
    path.write_text(_off_text(points, faces))  # third count is 24, not 0

    cloud = read_cloud(path, mesh="vertices")  # (random triangles: 'auto' would add points on them)

    assert cloud.format == "off"
    np.testing.assert_array_equal(cloud.points, points)


def test_off_variants_coff_comments_and_counts_on_keyword_line():
    points = RNG.normal(size=(7, 3))
    faces = RNG.integers(0, 7, size=(4, 3))
    coff = _off_text(points, faces, keyword="# a comment line\nCOFF", extra_columns=" 255 0 0 255")
    np.testing.assert_array_equal(read_cloud(coff.encode(), mesh="vertices").points, points)
    lines = _off_text(points, faces).splitlines()
    one_line = "\n".join([f"OFF {lines[1]}", *lines[2:]])  # counts on the keyword line
    np.testing.assert_array_equal(read_cloud(one_line.encode(), "off", mesh="vertices").points, points)
    # the faces are read too, after the colour columns and on the one-line layout alike
    assert read_cloud(coff.encode()).triangles == read_cloud(one_line.encode(), "off").triangles == 4


@pytest.mark.parametrize("dtype", ["<f8", ">f4", "<i4"])
def test_npy_round_trip(dtype, tmp_path):
    array = (RNG.normal(size=(20, 3)) * 100).astype(dtype)
    path = tmp_path / "c.npy"
    path.write_bytes(_npy_bytes(array))
    cloud = read_cloud(path)
    assert cloud.format == "npy"
    np.testing.assert_array_equal(cloud.points, array.astype(np.float64))
    assert cloud.properties is None


def test_npy_extra_columns_and_structured_arrays():
    array = RNG.normal(size=(9, 4))
    cloud = read_cloud(_npy_bytes(array))
    np.testing.assert_array_equal(cloud.points, array[:, :3])
    np.testing.assert_array_equal(cloud.properties["col3"], array[:, 3])

    table = _vertex_table(_cloud(9))
    cloud = read_cloud(_npy_bytes(table))
    np.testing.assert_array_equal(cloud.properties["stamp"], table["stamp"])
    np.testing.assert_array_equal(cloud.points, np.stack([table[c] for c in "xyz"], axis=1))


def test_same_cloud_in_four_formats_has_one_id():
    points = _cloud(25)
    table = _vertex_table(points)
    sources = {
        "ply_le": (_ply_bytes(table, text=False), None),
        "ply_ascii": (_ply_bytes(table, text=True), None),
        "xyz": ("\n".join(_text_rows(points)).encode(), "xyz"),
        "npy": (_npy_bytes(points.astype(np.float32)), None),
    }
    ids = {name: cloud_id(read_cloud(data, fmt).points) for name, (data, fmt) in sources.items()}
    assert len(set(ids.values())) == 1
    assert ids["xyz"] == hashlib.sha256(points.astype("<f8").tobytes()).hexdigest()
    moved = points.copy()
    moved[3, 1] += 1e-12
    assert cloud_id(moved) != ids["xyz"]
    assert cloud_id(points.astype(">f8")) == ids["xyz"]  # byte order of the array does not matter


def test_negative_zero_is_the_same_coordinate_as_zero():
    """A text file's "-0.0" and a LAS file's scaled zero are one cloud (one id, one cache)."""
    points = _cloud(10)
    points[[1, 4], [0, 2]] = 0.0
    text = "\n".join(" ".join("-0.0" if v == 0 else repr(float(v)) for v in row) for row in points).encode()
    negative = read_cloud(text, "xyz").points
    assert np.signbit(negative[[1, 4], [0, 2]]).all()  # the file did hold negative zeros, read as such
    assert cloud_id(negative) == cloud_id(points)
    assert cloud_id(points) == hashlib.sha256(points.astype("<f8").tobytes()).hexdigest()  # ids kept


def test_explicit_format_overrides_suffix_and_sniffing(tmp_path):
    points = RNG.normal(size=(6, 3))
    path = tmp_path / "cloud.dat"  # unknown suffix: sniffed
    path.write_text("\n".join(_text_rows(points, ",")))
    assert read_cloud(path).format == "xyz"
    assert read_cloud(path, "csv").format == "csv"
    assert read_cloud(path.read_bytes(), filename="upload.txt").format == "txt"
    assert read_cloud(_ply_bytes(_vertex_table(_cloud(4)), text=True), filename="blob").format == "ply"
    assert isinstance(read_cloud(path), PointCloud)


# --------------------------------------------------------------------------- malformed PLY


def test_truncated_binary_ply_names_how_many_vertices_fit():
    data = _ply_bytes(_vertex_table(_cloud(40)), text=False)
    with pytest.raises(ParseError, match="truncated binary PLY.*40 vertices") as info:
        read_cloud(data[:-30])
    row_size = 4 * 3 + 8 + 1 + 2 + 4
    assert info.value.where == f"vertex {(40 * row_size - 30) // row_size}"


def test_ascii_ply_vertex_count_larger_than_data():
    rows = _text_rows(_cloud(5))
    with pytest.raises(ParseError, match="truncated PLY.*announces 8 vertices") as info:
        read_cloud(_ascii_ply(8, rows))
    assert info.value.where == "header"


def test_ascii_ply_vertex_count_smaller_than_data():
    rows = _text_rows(_cloud(5))
    with pytest.raises(ParseError, match="more data than its header announces"):
        read_cloud(_ascii_ply(3, rows))


def test_ascii_ply_count_mismatch_with_faces_is_caught():
    """A wrong vertex count would shift face lines into the vertex block: refuse it."""
    points = _cloud(6)
    data = _ply_bytes(_vertex_table(points), text=True, faces=np.array([[0, 1, 2], [3, 4, 5]]))
    bad = data.replace(b"element vertex 6", b"element vertex 7")
    with pytest.raises(ParseError, match="truncated PLY"):
        read_cloud(bad)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_header_only(fmt):
    header = _binary_header(8, fmt)
    with pytest.raises(ParseError, match="truncated"):
        read_cloud(header)


def test_ply_header_without_end_header():
    with pytest.raises(ParseError, match="end_header") as info:
        read_cloud(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n" + b"0 0 0\n" * 3)
    assert info.value.where == "header"


def test_ascii_ply_malformed_value_names_vertex_and_line():
    rows = _text_rows(_cloud(6))
    rows[4] = "0.5 abc 0.25"
    with pytest.raises(ParseError, match=r"vertex 4: cannot read 'abc'") as info:
        read_cloud(_ascii_ply(6, rows))
    assert info.value.where == "line 12"  # 7 header lines + row 4 (0-based)
    rows[4] = "0.5 0.25"
    with pytest.raises(ParseError, match="vertex 4: expected 3 values"):
        read_cloud(_ascii_ply(6, rows))


def test_unknown_ply_property_type():
    data = _ascii_ply(1, ["0 0 0"], properties="property float x\nproperty float128 y\nproperty float z\n")
    with pytest.raises(ParseError, match="unknown PLY property type 'float128'") as info:
        read_cloud(data)
    assert info.value.where == "header line 5"


def test_ply_without_vertex_coordinates():
    data = _ascii_ply(1, ["0 0"], properties="property float x\nproperty float y\n")
    with pytest.raises(ParseError, match="no z property"):
        read_cloud(data)
    no_vertex = b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
    with pytest.raises(ParseError, match="no 'vertex' element"):
        read_cloud(no_vertex)


@pytest.mark.parametrize("declared,actual", [("binary_big_endian", "<"), ("binary_little_endian", ">")])
def test_wrong_endianness_is_reported(declared, actual):
    data = _ply_bytes(_vertex_table(_cloud(200)), text=False, byte_order=actual)
    stated = b"binary_little_endian" if actual == "<" else b"binary_big_endian"
    wrong = data.replace(stated, declared.encode(), 1)
    with pytest.raises(ParseError, match="byte-swapped") as info:
        read_cloud(wrong)
    assert declared in info.value.message


def test_wrong_endianness_of_small_integer_floats():
    """Floats like 1.0, 2.0 turn into denormals when swapped, not into huge values."""
    grid = np.stack(np.meshgrid(*[np.arange(1.0, 5.0)] * 3), axis=-1).reshape(-1, 3)
    table = np.empty(len(grid), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    table["x"], table["y"], table["z"] = grid.T
    data = _ply_bytes(table, text=False).replace(b"binary_little_endian", b"binary_big_endian", 1)
    with pytest.raises(ParseError, match="byte-swapped"):
        read_cloud(data)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii"])
def test_absurd_vertex_count_is_refused_quickly_without_allocating(fmt):
    data = _binary_header(10**12, fmt) + b"\x00" * 1200
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(ParseError, match="1000000000000 vertices"):
            read_cloud(data)
        elapsed = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert elapsed < 1.0
    assert peak < 10 * 2**20
    with pytest.raises(LimitExceeded, match="limit of 1000"):
        read_cloud(data, max_points=1000)


def test_max_points_applies_to_every_format():
    points = _cloud(20)
    sources = [
        _ply_bytes(_vertex_table(points), text=False),
        "\n".join(_text_rows(points)).encode(),
        _off_text(points, np.zeros((0, 3), dtype=int)).encode(),
        _npy_bytes(points),
    ]
    for data in sources:
        with pytest.raises(LimitExceeded, match="20 points"):
            read_cloud(data, max_points=19)
        assert read_cloud(data, max_points=20).n_points == 20


def test_ply_with_no_vertices_is_degenerate():
    with pytest.raises(DegenerateInput, match="no points"):
        read_cloud(_ascii_ply(0, []))


def test_ply_declared_but_content_is_text_gets_a_hint():
    data = _ply_bytes(_vertex_table(_cloud(5)), text=True)
    with pytest.raises(ParseError, match="looks like PLY"):
        read_cloud(data, "xyz")


# --------------------------------------------------------------------------- other malformed input


def test_empty_input():
    with pytest.raises(ParseError, match="empty"):
        read_cloud(b"")
    with pytest.raises(ParseError, match="no data lines"):
        read_cloud(b"\n  \n# only a comment\n", "xyz")
    # an OFF of no vertices: the clear refusal, and no warning of numpy's on the way (filterwarnings)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(DegenerateInput, match="contains no points"):
            read_cloud(b"OFF\n0 0 0\n", filename="empty.off")


def test_random_bytes():
    blob = np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes()
    with pytest.raises(UnsupportedFormat, match="unrecognised content"):
        read_cloud(blob)
    with pytest.raises(ParseError, match="not a PLY file"):
        read_cloud(blob, filename="upload.ply")
    with pytest.raises(ParseError, match="binary content|not valid UTF-8"):
        read_cloud(blob, "xyz")
    with pytest.raises(ParseError, match="NPY"):
        read_cloud(blob, "npy")


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_non_finite_coordinates_name_the_first_bad_row(bad):
    points = _cloud(12)
    rows = _text_rows(points)
    rows[7] = f"1.0 {bad} 2.0"
    rows[9] = f"{bad} 1.0 2.0"
    with pytest.raises(InputError, match="point 7 has a non-finite coordinate") as info:
        read_cloud(("x y z\n" + "\n".join(rows)).encode(), "txt")
    assert info.value.where == "line 9"

    table = _vertex_table(points)
    table["y"][5] = float(bad)
    with pytest.raises(InputError, match="point 5") as info:
        read_cloud(_ply_bytes(table, text=False))
    assert info.value.where == "vertex 5"

    array = points.copy()
    array[3, 2] = float(bad)
    with pytest.raises(InputError) as info:
        read_cloud(_npy_bytes(array))
    assert info.value.where == "row 3"


def test_text_columns_errors_name_the_line():
    rows = _text_rows(RNG.normal(size=(6, 3)))
    rows[3] = "1.0 2.0 three"
    with pytest.raises(ParseError, match="cannot read 'three'") as info:
        read_cloud(("\n".join(rows)).encode(), "xyz")
    assert info.value.where == "line 4"
    rows[3] = "1.0 2.0 3.0 4.0"
    with pytest.raises(ParseError, match="expected 3 columns.*found 4") as info:
        read_cloud(("\n".join(rows)).encode(), "xyz")
    assert info.value.where == "line 4"
    with pytest.raises(ParseError, match="at least 3 numeric columns"):
        read_cloud(b"1 2\n3 4\n", "xyz")
    with pytest.raises(ParseError, match="only a header line"):
        read_cloud(b"x,y,z\n", "csv")
    with pytest.raises(ParseError, match="header line has 2 names"):
        read_cloud(b"x,y\n1,2,3\n", "csv")
    with pytest.raises(ParseError, match="header line has 1 name but"):
        read_cloud(b"x\n1 2 3\n", "xyz")
    # prose uploaded as a text (a README): said so, not "the header line has 1 names but ... 13 columns"
    prose = b"# volseg\n\n```bash\npython3 -m venv .venv && .venv/bin/pip install -q -e . && volseg serve\n```\n"
    with pytest.raises(ParseError, match="neither line 3 nor line 4 starts with three numbers: the text is no "
                                         "table of x y z columns") as info:
        read_cloud(prose, None, filename="README.txt")
    assert info.value.where == "line 4"


def test_off_errors():
    points = RNG.normal(size=(5, 3))
    faces = np.array([[0, 1, 2]])
    with pytest.raises(ParseError, match="announces 9 vertices") as info:
        read_cloud(_off_text(points, faces, counts_line="9 1 0").encode(), "off")
    assert info.value.where == "line 2"
    with pytest.raises(ParseError, match="expected the keyword OFF"):
        read_cloud(b"MESH\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", "off")
    with pytest.raises(ParseError, match="integer counts"):
        read_cloud(b"OFF\nthree 0 0\n", "off")
    with pytest.raises(UnsupportedFormat, match="4OFF"):
        read_cloud(b"4OFF\n1 0 0\n0 0 0 1\n")
    text = _off_text(points, faces).splitlines()
    text[4] = "0.5 oops 0.5"
    with pytest.raises(ParseError, match="vertex 2: cannot read 'oops'") as info:
        read_cloud("\n".join(text).encode(), "off")
    assert info.value.where == "line 5"


def test_npy_errors():
    with pytest.raises(ParseError, match=r"shape \(N, 3\)"):
        read_cloud(_npy_bytes(np.zeros((10, 2))))
    with pytest.raises(ParseError, match="floats or integers"):
        read_cloud(_npy_bytes(np.zeros((10, 3), dtype=complex)))
    buffer = io.BytesIO()
    np.save(buffer, np.array([[1, 2, 3]], dtype=object), allow_pickle=True)
    with pytest.raises(UnsupportedFormat, match="pickle"):
        read_cloud(buffer.getvalue())
    with pytest.raises(ParseError, match="truncated NPY"):
        read_cloud(_npy_bytes(np.zeros((100, 3)))[:-8])


def test_unsupported_formats_and_unreadable_paths(tmp_path):
    with pytest.raises(UnsupportedFormat, match="unsupported format 'vtk'; supported: .*las, laz, e57, pts, ptx"):
        read_cloud(b"v 0 0 0\n", "vtk")
    with pytest.raises(UnsupportedFormat, match=r"glTF \(\.glb\) is not supported"):
        read_cloud(b"glTF\x02\x00\x00\x00", filename="scan.glb")
    with pytest.raises(UnsupportedFormat, match="compressed"):
        read_cloud(tmp_path / "x.ply.gz")
    # a MEDIT volume mesh (libigl's octopus-low.mesh) used to fail as text columns: "found 2 (line 2)"
    medit = b"MeshVersionFormatted 1\nDimension 3\nVertices\n4\n0 0 0 0\n1 0 0 0\n0 1 0 0\n0 0 1 0\nEnd\n"
    with pytest.raises(UnsupportedFormat, match=r"MEDIT meshes \(\.mesh\) is not supported; supported: "):
        read_cloud(medit, filename="octopus-low.mesh")
    with pytest.raises(InputError, match="cannot read"):
        read_cloud(tmp_path / "missing.ply")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cut=st.integers(min_value=0, max_value=2000), flips=st.lists(st.tuples(st.integers(0, 2000),
                                                                              st.integers(0, 255)), max_size=4),
       fmt=st.sampled_from(["ply_le", "ply_ascii", "off", "xyz", "npy"]))
def test_damaged_files_raise_only_volseg_errors(cut, flips, fmt):
    """Truncated or corrupted files either read or fail with a VolsegError, never a raw one."""
    points = _cloud(30)
    originals = {
        "ply_le": _ply_bytes(_vertex_table(points), text=False, faces=np.array([[0, 1, 2]])),
        "ply_ascii": _ply_bytes(_vertex_table(points), text=True, faces=np.array([[0, 1, 2]])),
        "off": _off_text(points, np.array([[0, 1, 2]])).encode(),
        "xyz": "\n".join(_text_rows(points)).encode(),
        "npy": _npy_bytes(points),
    }
    _read_damaged(originals[fmt], cut, flips)


def _read_damaged(original: bytes, cut: int, flips: list[tuple[int, int]]) -> None:
    """Cut ``cut`` bytes off the end, set some bytes: it reads as points or fails with a VolsegError."""
    data = bytearray(original[: max(1, len(original) - cut)])
    for position, value in flips:
        data[position % len(data)] = value
    try:
        cloud = read_cloud(bytes(data))
    except VolsegError as exc:
        assert exc.message
    else:
        assert cloud.points.ndim == 2 and cloud.points.shape[1] == 3 and np.isfinite(cloud.points).all()


# --------------------------------------------------------------------------- validate


def test_validate_returns_float64_input_unchanged():
    points = RNG.normal(size=(30, 3)).astype(np.float32)
    out = validate_points(points)
    assert out.dtype == np.float64 and out.flags.c_contiguous and out.shape == (30, 3)
    np.testing.assert_array_equal(out, points)


def test_validate_rejects_wrong_shapes_and_non_numbers():
    with pytest.raises(InputError, match=r"shape \(N, 3\)"):
        validate_points(np.zeros((10, 2)))
    with pytest.raises(InputError, match=r"shape \(N, 3\)"):
        validate_points(np.zeros(30))
    with pytest.raises(InputError, match="numbers"):
        validate_points([["a", "b", "c"]] * 12)


def test_validate_names_first_non_finite_point():
    points = RNG.normal(size=(30, 3))
    points[11, 0] = np.nan
    points[20, 2] = np.inf
    with pytest.raises(InputError, match="point 11") as info:
        validate_points(points)
    assert info.value.where == "point 11"
    assert not isinstance(info.value, DegenerateInput)


def test_validate_counts_distinct_points_not_rows():
    distinct = RNG.normal(size=(9, 3))
    points = np.concatenate([distinct] * 6)
    with pytest.raises(DegenerateInput, match="only 9 distinct point.*54 given.*at least 10"):
        validate_points(points)
    assert validate_points(points, min_points=9).shape == (54, 3)


def test_validate_rejects_collinear_and_coplanar_clouds():
    t = RNG.normal(size=(50, 1))
    direction = np.array([[0.3, -1.2, 2.0]])
    with pytest.raises(DegenerateInput, match="collinear"):
        validate_points(np.array([5.0, 1.0, -2.0]) + t * direction)
    basis = np.linalg.qr(RNG.normal(size=(3, 3)))[0][:, :2]  # a tilted plane through an offset
    planar = RNG.normal(size=(50, 2)) @ basis.T + 1000.0
    with pytest.raises(DegenerateInput, match="coplanar"):
        validate_points(planar)
    thin = planar + 1e-4 * RNG.normal(size=(50, 1)) * np.cross(basis[:, 0], basis[:, 1])
    assert validate_points(thin).shape == (50, 3)  # thin but volumetric is fine


def test_validate_rejects_coordinates_that_overflow_when_squared():
    points = RNG.normal(size=(20, 3))
    points[4] *= 1e300
    with pytest.raises(InputError, match="point 4.*larger than 1e\\+150") as info:
        validate_points(points)
    assert info.value.where == "point 4"
    assert validate_points(RNG.normal(size=(20, 3)) * 1e149).shape == (20, 3)


def test_distinct_points_removes_duplicates_with_a_warning(caplog):
    base = RNG.normal(size=(15, 3))
    order = RNG.permutation(np.concatenate([np.arange(15), [2, 7, 7, 0]]))
    points = base[order]
    with caplog.at_level(logging.WARNING, logger="volseg.validate"):
        unique, inverse = distinct_points(points)
    assert unique.shape == (15, 3)
    assert inverse.dtype == np.int64 and inverse.shape == (19,)
    np.testing.assert_array_equal(unique[inverse], points)
    first_occurrence = sorted(np.unique(order, return_index=True)[1])
    np.testing.assert_array_equal(unique, points[first_occurrence])
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "removed 4 duplicate" in warnings[0].getMessage()


def test_distinct_points_without_duplicates_is_silent_identity(caplog):
    points = RNG.normal(size=(25, 3))
    with caplog.at_level(logging.WARNING, logger="volseg.validate"):
        unique, inverse = distinct_points(points)
    np.testing.assert_array_equal(unique, points)
    np.testing.assert_array_equal(inverse, np.arange(25))
    assert not caplog.records


def test_distinct_points_is_exact_not_approximate():
    points = RNG.normal(size=(12, 3))
    points = np.concatenate([points, points[:1] + np.array([[0.0, 0.0, np.spacing(points[0, 2])]])])
    unique, _ = distinct_points(points)
    assert unique.shape == (13, 3)


# --------------------------------------------------------------------------- shared data


def test_stanford_bunny_zipper_ascii_ply():
    path = shared_path("models", "bunny_stanford", "bun_zipper.ply")
    cloud = read_cloud(path)
    assert cloud.points.shape == (35947, 3)
    assert cloud.properties.dtype.names == ("x", "y", "z", "confidence", "intensity")
    lines = path.read_bytes().splitlines()
    first = lines.index(b"end_header") + 1
    expected = np.loadtxt(lines[first: first + 35947], dtype=np.float32)
    np.testing.assert_array_equal(cloud.points, expected[:, :3].astype(np.float64))
    np.testing.assert_array_equal(cloud.properties["confidence"], expected[:, 3])
    np.testing.assert_array_equal(cloud.properties["intensity"], expected[:, 4])


def test_horse_binary_ply_with_normals():
    o3d = _open3d()
    path = shared_path("models", "horse", "horse_cyberware.ply")
    cloud = read_cloud(path)
    assert cloud.points.shape == (48485, 3)
    assert cloud.properties.dtype.names == ("x", "y", "z", "nx", "ny", "nz")
    reference = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(cloud.points, np.asarray(reference.points))
    normals = np.stack([cloud.properties[c] for c in ("nx", "ny", "nz")], axis=1)
    np.testing.assert_allclose(normals, np.asarray(reference.normals), rtol=1e-6)


def test_range_scan_with_range_grid_element():
    o3d = _open3d()
    path = shared_path("scans", "bunny_range", "bun000.ply")
    t0 = time.perf_counter()
    cloud = read_cloud(path)
    assert time.perf_counter() - t0 < 3.0  # the 204,800-row range_grid is skipped, not parsed
    assert cloud.points.shape == (40256, 3)
    assert cloud.properties.dtype.names == ("x", "y", "z")
    # Open3D parses the ASCII numbers as doubles; the file declares float32.
    reference = np.asarray(o3d.io.read_point_cloud(str(path)).points).astype(np.float32)
    np.testing.assert_array_equal(cloud.points, reference.astype(np.float64))


def test_psb_off_mesh():
    trimesh = pytest.importorskip("trimesh")
    path = shared_path("psb", "off", "1.off")
    cloud = read_cloud(path)
    assert cloud.format == "off"
    assert cloud.points.shape == (4706, 3)
    reference = trimesh.load(path, process=False)
    np.testing.assert_array_equal(cloud.points, np.asarray(reference.vertices))
    validate_points(cloud.points)


def _open3d():
    try:
        import open3d
    except ImportError as exc:  # e.g. libusb missing on a minimal machine
        pytest.skip(f"open3d not importable: {exc}")
    return open3d


# --------------------------------------------------------------------------- OBJ, STL, PCD, LAS/LAZ
# Each format is written by a library that reads and writes it for a living (trimesh, Open3D,
# pypcd4, laspy), never by our own code, so a reader that misplaces a byte is caught.


def _mesh_of(points: np.ndarray):
    """A trimesh mesh on these vertices (each face a triangle of three consecutive points)."""
    import trimesh

    faces = np.array([[i, i + 1, i + 2] for i in range(0, points.shape[0] - 2, 3)])
    return trimesh.Trimesh(vertices=points, faces=faces, process=False)


def _export(mesh, file_type: str, **options) -> bytes:
    """trimesh's export as bytes (its text formats come back as str)."""
    exported = mesh.export(file_type=file_type, **options)
    return exported if isinstance(exported, bytes) else exported.encode()


def _pcd_bytes(points: np.ndarray, encoding: str, intensity: np.ndarray | None = None) -> bytes:
    import pypcd4

    columns = [points[:, 0], points[:, 1], points[:, 2]]
    fields, types = ["x", "y", "z"], [np.float32, np.float32, np.float32]
    if intensity is not None:
        columns.append(intensity)
        fields.append("intensity"), types.append(np.uint16)
    cloud = pypcd4.PointCloud.from_points(columns, tuple(fields), tuple(types))
    buffer = io.BytesIO()
    cloud.save(buffer, encoding=pypcd4.Encoding(encoding))
    # pypcd4 falls back to binary where LZF cannot shrink the data: give it compressible points
    assert f"DATA {encoding}\n".encode() in buffer.getvalue(), "pypcd4 did not write the encoding asked for"
    return buffer.getvalue()


def _grid_cloud(n: int) -> np.ndarray:
    """Points on a 1/16 grid: exact in float32, and LZF finds repeats in their bytes."""
    return np.round(RNG.normal(size=(n, 3)) * 16) / 16


def _las_bytes(points: np.ndarray, *, compressed: bool, count: int | None = None) -> tuple[bytes, "object"]:
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([1e-3, 1e-3, 1e-3])
    header.offsets = np.floor(points.min(axis=0))
    header.add_extra_dim(laspy.ExtraBytesParams(name="Return Gain", type=np.float32))
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.intensity = RNG.integers(0, 65535, points.shape[0])
    las.classification = RNG.integers(0, 19, points.shape[0])
    las["Return Gain"] = RNG.random(points.shape[0]).astype(np.float32)
    buffer = io.BytesIO()
    las.write(buffer, do_compress=compressed)
    data = buffer.getvalue()
    if count is not None:  # the legacy and the 1.4 count fields both say `count`
        data = data[:107] + int(count).to_bytes(4, "little") + data[111:]
    return data, las


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_from_pypcd4_keeps_points_and_fields(encoding):
    points = _grid_cloud(50).astype(np.float32)
    intensity = RNG.integers(0, 65535, 50).astype(np.uint16)
    data = _pcd_bytes(points, encoding, intensity)
    for cloud in (read_cloud(data, filename="scan.pcd"), read_cloud(data)):  # by suffix and by sniffing
        assert cloud.format == "pcd"
        np.testing.assert_array_equal(cloud.points, points.astype(np.float64))
        assert cloud.properties.dtype.names == ("x", "y", "z", "intensity")
        np.testing.assert_array_equal(cloud.properties["intensity"], intensity)
        assert cloud_id(cloud.points) == cloud_id(read_cloud(_npy_bytes(points)).points)


@pytest.mark.parametrize("compressed", [False, True])
def test_open3d_pcd_is_read(compressed, tmp_path):
    o3d = _open3d()
    points = _cloud(64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.colors = o3d.utility.Vector3dVector(RNG.random((64, 3)))
    path = tmp_path / "scan.pcd"
    assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=False, compressed=compressed)
    read = read_cloud(path)
    np.testing.assert_array_equal(read.points, points)  # Open3D writes x y z as float64 here
    assert "rgb" in read.properties.dtype.names


@pytest.mark.parametrize("compressed", [False, True])
def test_las_and_laz_from_laspy_keep_scaled_points_and_dimensions(compressed):
    points = np.round(RNG.uniform(-50, 50, size=(200, 3)), 3) + 1000.0
    data, las = _las_bytes(points, compressed=compressed)
    expected_format = "laz" if compressed else "las"
    for cloud in (read_cloud(data, filename=f"scan.{expected_format}"), read_cloud(data)):
        assert cloud.format == expected_format
        expected = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
        np.testing.assert_array_equal(cloud.points, expected)
        np.testing.assert_allclose(cloud.points, points, atol=5e-4)  # the file's 1 mm scale
        props = cloud.properties
        np.testing.assert_array_equal(props["intensity"], np.asarray(las.intensity))
        np.testing.assert_array_equal(props["classification"], np.asarray(las.classification))
        np.testing.assert_array_equal(props["Return_Gain"], np.asarray(las["Return Gain"]))
        assert props["synthetic"].dtype == np.uint8  # booleans become bytes PLY can hold


@pytest.mark.parametrize("kind", ["binary", "ascii"])
def test_stl_from_trimesh_gives_the_distinct_vertices_in_first_appearance_order(kind):
    points = _cloud(30).astype(np.float32).astype(np.float64)
    mesh = _mesh_of(points)
    # every vertex in two triangles, so each corner appears twice in the file
    mesh = type(mesh)(vertices=points, faces=np.r_[mesh.faces, mesh.faces[:, ::-1]], process=False)
    data = _export(mesh, "stl" if kind == "binary" else "stl_ascii")
    for cloud in (read_cloud(data, filename="part.stl", mesh="vertices"), read_cloud(data, mesh="vertices")):
        assert cloud.format == "stl"
        np.testing.assert_array_equal(cloud.points, points)
        assert cloud.properties is None
    # with 'auto' the same vertices come first, then the points on the (random, wide) triangles
    cloud = read_cloud(data)
    assert cloud.triangles == 20 and cloud.surface_samples > 0
    np.testing.assert_array_equal(cloud.points[:30], points)


def test_binary_stl_whose_header_says_solid_is_read_as_binary():
    points = _cloud(9)
    data = bytearray(_export(_mesh_of(points), "stl"))
    data[:80] = b"solid exported by a CAD package".ljust(80, b" ")
    cloud = read_cloud(bytes(data), mesh="vertices")
    assert cloud.format == "stl"
    np.testing.assert_array_equal(cloud.points, points.astype(np.float32))


def test_open3d_stl_and_obj_are_read(tmp_path):
    o3d = _open3d()
    points = _cloud(12)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(points),
                                     o3d.utility.Vector3iVector(np.arange(12).reshape(4, 3)))
    mesh.compute_vertex_normals()
    for suffix in ("stl", "obj"):
        path = tmp_path / f"part.{suffix}"
        assert o3d.io.write_triangle_mesh(str(path), mesh)
        expected = points.astype(np.float32) if suffix == "stl" else points
        # Open3D's OBJ has 6 decimals
        np.testing.assert_allclose(read_cloud(path, mesh="vertices").points, expected,
                                   atol=1e-5 if suffix == "obj" else 0)
        assert read_cloud(path).triangles == 4  # and Open3D's faces are read


def test_obj_from_trimesh_gives_v_lines_in_order_and_skips_the_rest():
    # trimesh writes a fixed 17 decimals, which round-trips a double only from magnitude ~0.1 up
    points = _cloud(15) + 10.0
    data = _export(_mesh_of(points), "obj", digits=17, include_normals=True)
    assert b"\nvn " in data and b"\nf " in data
    for cloud in (read_cloud(data, filename="part.obj", mesh="vertices"), read_cloud(data, mesh="vertices")):
        assert cloud.format == "obj"
        np.testing.assert_array_equal(cloud.points, points)
    # OBJ extras: a weight or colours after x y z, groups, materials, comments, CRLF
    text = ("# made by hand\r\nmtllib a.mtl\r\no thing\r\nv 1 2 3 1.0\r\nv 4 5 6 0.5 0.5 0.5\r\nvt 0 1\r\n"
            "v 7 8 9.5\r\nf 1 2 3\r\n")
    np.testing.assert_array_equal(read_cloud(text.encode(), mesh="vertices").points,
                                  [[1, 2, 3], [4, 5, 6], [7, 8, 9.5]])


def test_mesh_and_scanner_formats_give_the_same_cloud_id():
    # float32-exact (PCD) and away from 0 (trimesh's OBJ has a fixed 17 decimals)
    points = (_cloud(24) + 10.0).astype(np.float32).astype(np.float64)
    reference = cloud_id(read_cloud(_npy_bytes(points)).points)
    sources = {
        "obj": _export(_mesh_of(points), "obj", digits=17),
        "stl": _export(_mesh_of(points), "stl"),
        "pcd": _pcd_bytes(points.astype(np.float32), "binary"),
    }
    for fmt, data in sources.items():
        assert cloud_id(read_cloud(data, fmt, mesh="vertices").points) == reference, fmt


def test_new_formats_respect_max_points_from_their_headers():
    points = _cloud(30)
    sources = {
        "pcd": _pcd_bytes(points.astype(np.float32), "binary"),
        "las": _las_bytes(points * 10, compressed=False)[0],
        "laz": _las_bytes(points * 10, compressed=True)[0],
        "stl": _export(_mesh_of(points), "stl"),
        "obj": _export(_mesh_of(points), "obj"),
    }
    for fmt, data in sources.items():
        with pytest.raises(LimitExceeded, match="30 points"):
            read_cloud(data, fmt, max_points=29)
        assert read_cloud(data, fmt, max_points=30).n_points == 30


def test_absurd_pcd_and_las_counts_are_refused_from_the_header_without_allocating():
    points = _cloud(10)
    pcd = _pcd_bytes(points.astype(np.float32), "binary").replace(b"POINTS 10", b"POINTS 1000000000000")
    pcd = pcd.replace(b"WIDTH 10", b"WIDTH 1000000000000")
    las, _ = _las_bytes(points * 10, compressed=False, count=4_000_000_000)
    for data in (pcd, las):
        tracemalloc.start()
        started = time.perf_counter()
        with pytest.raises(LimitExceeded, match="points") as caught:
            read_cloud(data, max_points=5_000_000)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert caught.value.where == "header"
        assert time.perf_counter() - started < 5 and peak < 50e6


def test_pcd_errors_say_what_is_wrong_and_where():
    points = _grid_cloud(20).astype(np.float32)
    binary = _pcd_bytes(points, "binary")
    truncated = r"truncated binary PCD: .* 20 points \(240 bytes\) .*\(room for 16 points\)"
    with pytest.raises(ParseError, match=truncated) as e:
        read_cloud(binary[:-40])
    assert e.value.where == "point 16"
    compressed = _pcd_bytes(points, "binary_compressed")
    body = compressed.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    with pytest.raises(ParseError, match="truncated compressed PCD"):
        read_cloud(compressed[:-10])
    wrong_size = compressed[:body + 4] + (999).to_bytes(4, "little") + compressed[body + 8:]
    with pytest.raises(ParseError, match="unpacks to 999 bytes, but 20 points of its fields need 240"):
        read_cloud(wrong_size)
    no_z = ("VERSION .7\nFIELDS x y intensity\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1 2 3\n")
    with pytest.raises(ParseError, match="no z field") as e:
        read_cloud(no_z.encode())
    assert e.value.where == "header"
    ascii_pcd = _pcd_bytes(points, "ascii").decode()
    lines = ascii_pcd.splitlines()
    lines[14] = "0.5 zero 0.25"
    with pytest.raises(ParseError, match="cannot read 'zero' as a number") as e:
        read_cloud("\n".join(lines).encode())
    assert e.value.where == "line 15"
    with pytest.raises(ParseError, match="announces 20 points but the data hold 19"):
        read_cloud("\n".join(_pcd_bytes(points, "ascii").decode().splitlines()[:-1]).encode())
    with pytest.raises(ParseError, match="no DATA line"):
        read_cloud(b"VERSION .7\nFIELDS x y z\n")
    with pytest.raises(ParseError, match="invalid PCD header"):
        read_cloud(ascii_pcd.replace("SIZE 4 4 4", "SIZE 4 4").encode())


def test_las_errors_say_what_is_wrong():
    points = _cloud(40) * 10
    las, _ = _las_bytes(points, compressed=False)
    truncated = r"truncated LAS: the header announces 40 points .*\(room for 30 points\)"
    with pytest.raises(ParseError, match=truncated) as e:
        read_cloud(las[:-10 * 38 + 5])  # 38 bytes a point (format 3's 34 and 4 extra bytes)
    assert e.value.where == "point 30"
    laz, _ = _las_bytes(points, compressed=True)
    with pytest.raises(ParseError):
        read_cloud(laz[: len(laz) // 2])
    with pytest.raises(ParseError, match="LAS"):
        read_cloud(b"LASF" + bytes(50))
    # a damaged count of variable-length records had laspy loop 2**30 times (minutes, all the memory)
    damaged = las[:100] + (2**30).to_bytes(4, "little") + las[104:]
    with pytest.raises(ParseError, match="1073741824 variable-length records cannot fit"):
        read_cloud(damaged)


@pytest.mark.parametrize("chunk_size", [1, 3_103_834_960])
def test_damaged_laz_chunk_size_cannot_take_the_process_down(chunk_size):
    """lazrs aborts the process when a huge chunk allocation fails, and panics on chunk size 1.

    Both happened in this process before LAZ was decoded in a child; now the first reads (the
    child had the memory) or fails, and the second fails with the decoder's reason.
    """
    points = _cloud(30) * 10
    laz, las = _las_bytes(points, compressed=True)
    record = laz.index(b"laszip encoded") - 2 + 54  # the VLR's header is 54 bytes, user id at 2
    damaged = laz[:record + 12] + chunk_size.to_bytes(4, "little") + laz[record + 16:]
    try:
        cloud = read_cloud(damaged)
    except ParseError as exc:
        assert exc.message.startswith("could not decode the LAZ: ") and len(exc.message) > 32
    else:
        np.testing.assert_array_equal(cloud.points[:, 0], np.asarray(las.x))


def test_stl_errors_say_what_is_wrong_and_where():
    points = _cloud(9)
    binary = _export(_mesh_of(points), "stl")
    with pytest.raises(ParseError, match=r"announces 3 triangles \(234 bytes\) but the file has 224 bytes") as e:
        read_cloud(binary[:-10], "stl")
    assert e.value.where == "header"
    ascii_stl = _export(_mesh_of(points), "stl_ascii").decode().splitlines()
    vertex_lines = [k for k, line in enumerate(ascii_stl) if line.strip().startswith("vertex")]
    broken = list(ascii_stl)
    broken[vertex_lines[4]] = "      vertex 1.0 two 3.0"
    with pytest.raises(ParseError, match="expected 'vertex x y z'") as e:
        read_cloud("\n".join(broken).encode())
    assert e.value.where == f"line {vertex_lines[4] + 1}"
    dropped = [line for k, line in enumerate(ascii_stl) if k != vertex_lines[-1]]
    with pytest.raises(ParseError, match="8 vertex lines, not three per facet"):
        read_cloud("\n".join(dropped).encode())
    with pytest.raises(DegenerateInput, match="no points"):
        read_cloud(b"solid empty\nendsolid empty\n")


def test_obj_errors_name_the_line():
    with pytest.raises(ParseError, match="cannot read 'y' as a number") as e:
        read_cloud(b"# a cube\nv 0 0 0\nv 1 y 0\nf 1 2 1\n")
    assert e.value.where == "line 3"
    with pytest.raises(ParseError, match=r"expected 'v x y z', found 2 values") as e:
        read_cloud(b"v 0 0 0\nv 1 1\n", "obj")
    assert e.value.where == "line 2"
    with pytest.raises(DegenerateInput, match="OBJ input contains no points"):
        read_cloud(b"o empty\ng nothing\n")
    with pytest.raises(InputError, match="non-finite") as e:
        read_cloud(b"v 0 0 0\n# nothing\nv nan 0 0\nv 1 1 1\nv 0 1 0\n")
    assert e.value.where == "line 3"


def _e57_scan(n: int, *, invalid_every: int = 0, colours: bool = True) -> dict:
    x, y, z = _cloud(n).T  # exact in float32, as pye57 stores them
    scan = {"cartesianX": x, "cartesianY": y, "cartesianZ": z, "intensity": RNG.random(n).astype(np.float32)}
    if colours:
        for channel in ("colorRed", "colorGreen", "colorBlue"):
            scan[channel] = RNG.integers(0, 256, n).astype(np.uint8)
    if invalid_every:
        scan["cartesianInvalidState"] = (np.arange(n) % invalid_every == 0).astype(np.int8)
    return scan


def test_e57_scans_come_in_their_common_frame_without_invalid_points():
    from scipy.spatial.transform import Rotation

    first, second = _e57_scan(60, invalid_every=7), _e57_scan(40)
    angle = 0.7
    quaternion = np.array([np.cos(angle / 2), 0.3, 0.5, np.sin(angle / 2)])  # w, x, y, z as E57 stores it
    quaternion /= np.linalg.norm(quaternion)
    translation = np.array([100.0, -20.0, 3.5])
    data = live.e57_bytes([first, second], [(quaternion, translation), None])
    for cloud in (read_cloud(data, filename="site.e57"), read_cloud(data)):
        assert cloud.format == "e57"
        keep = first["cartesianInvalidState"] == 0
        local = np.stack([first["cartesianX"], first["cartesianY"], first["cartesianZ"]], axis=1)[keep]
        rotation = Rotation.from_quat(np.r_[quaternion[1:], quaternion[0]])  # scipy is scalar-last
        expected = np.r_[rotation.apply(local) + translation,
                         np.stack([second["cartesianX"], second["cartesianY"], second["cartesianZ"]], axis=1)]
        np.testing.assert_allclose(cloud.points, expected, rtol=0, atol=1e-12)
        props = cloud.properties
        assert props.dtype.names == ("x", "y", "z", "red", "green", "blue", "intensity", "scan")
        np.testing.assert_array_equal(props["intensity"], np.r_[first["intensity"][keep], second["intensity"]])
        np.testing.assert_array_equal(props["red"], np.r_[first["colorRed"][keep], second["colorRed"]])
        np.testing.assert_array_equal(props["scan"], np.r_[np.zeros(keep.sum()), np.ones(40)])


def test_e57_fields_not_in_every_scan_are_left_out_and_limits_hold():
    data = live.e57_bytes([_e57_scan(30), _e57_scan(30, colours=False)], [None, None])
    cloud = read_cloud(data)
    assert cloud.properties.dtype.names == ("x", "y", "z", "intensity", "scan")
    with pytest.raises(LimitExceeded, match="announces 60 points in 2 scans, more than the limit of 59") as e:
        read_cloud(data, max_points=59)
    assert e.value.where == "header"
    assert read_cloud(data, max_points=60).n_points == 60


def test_damaged_e57_files_fail_with_a_reason():
    data = live.e57_bytes([_e57_scan(200)], [None])
    with pytest.raises(ParseError, match="could not decode the E57: ") as e:
        read_cloud(data[: len(data) // 2])
    assert len(e.value.message) > len("could not decode the E57: ") + 10
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF  # the pages' CRC catches it
    with pytest.raises(ParseError, match="could not decode the E57"):
        read_cloud(bytes(flipped))
    with pytest.raises(ParseError, match="signature 'ASTM-E57'"):
        read_cloud(b"not an e57 file at all", "e57")


# rapidlasso's "sample.ptx" (https://rapidlasso.de/matrix-transformation-in-lastools/): a 3 × 3 scan,
# three cells missing, and the six points that LAStools and CloudCompare give for it (3 decimals)
RAPIDLASSO_PTX = b"""3
3
0.000000 0.000000 0.000000
1.000000 0.000000 0.000000
0.000000 1.000000 0.000000
0.000000 0.000000 1.000000
-0.955179 0.296021 -0.002106 0.000000
-0.296023 -0.955180 0.001152 0.000000
-0.001670 0.001724 0.999997 0.000000
3.847211 12.235314 -0.425777 1.000000
1.111111 2.111111 3.111 0.111
1.222222 2.222222 3.222 0.212
0 0 0 0
0 0 0 0
1.333333 2.333333 3.333 0.312
1.444444 2.444444 3.444 0.423
0 0 0 0
1.555555 2.555555 3.555 0.534
1.666666 2.666666 3.666 0.678
"""
RAPIDLASSO_TRANSFORMED = [[2.156, 10.553, 2.685], [2.017, 10.480, 2.796], [1.877, 10.407, 2.907],
                          [1.738, 10.334, 3.018], [1.599, 10.261, 3.129], [1.460, 10.188, 3.240]]


def test_ptx_sample_gives_the_points_lastools_and_cloudcompare_give():
    for cloud in (read_cloud(RAPIDLASSO_PTX, filename="sample.ptx"), read_cloud(RAPIDLASSO_PTX)):
        assert cloud.format == "ptx"
        np.testing.assert_allclose(cloud.points, RAPIDLASSO_TRANSFORMED, atol=5e-4)
        np.testing.assert_allclose(cloud.properties["intensity"], [0.111, 0.212, 0.312, 0.423, 0.534, 0.678],
                                   rtol=1e-6)
        assert cloud.properties.dtype.names == ("x", "y", "z", "intensity", "scan")


def _ptx_scan(points: np.ndarray, matrix: np.ndarray, columns: int, colours: np.ndarray) -> str:
    head = [str(columns), str(len(points) // columns), "0 0 0", "1 0 0", "0 1 0", "0 0 1"]
    head += [" ".join(repr(float(v)) for v in row) for row in matrix]
    rows = [" ".join([repr(float(v)) for v in p] + ["0.5"] + [str(int(c)) for c in rgb])
            for p, rgb in zip(points, colours)]
    return "\n".join(head + rows) + "\n"


def test_ptx_scans_are_taken_into_the_common_frame_and_missing_cells_dropped():
    from scipy.spatial.transform import Rotation

    first, second = _cloud(12), _cloud(8)
    first[[2, 7]] = 0.0  # cells the scanner did not see
    matrices = []
    for seed, translation in ((1, [10.0, -5.0, 2.0]), (2, [0.0, 0.0, 0.0])):
        matrix = np.eye(4)
        matrix[:3, :3] = Rotation.random(random_state=seed).as_matrix().T  # PTX: row vectors, p' = p R + t
        matrix[3, :3] = translation
        matrices.append(matrix)
    colours = RNG.integers(0, 256, (20, 3))
    text = _ptx_scan(first, matrices[0], 4, colours[:12]) + _ptx_scan(second, matrices[1], 2, colours[12:])
    cloud = read_cloud(text.encode())
    keep = np.ones(12, dtype=bool)
    keep[[2, 7]] = False
    expected = np.r_[(np.c_[first, np.ones(12)] @ matrices[0])[keep, :3],
                     (np.c_[second, np.ones(8)] @ matrices[1])[:, :3]]
    np.testing.assert_allclose(cloud.points, expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(cloud.properties["scan"], [0] * 10 + [1] * 8)
    np.testing.assert_array_equal(cloud.properties["red"], np.r_[colours[:12][keep, 0], colours[12:, 0]])
    assert cloud.properties["red"].dtype == np.uint8


def test_pts_blocks_with_intensity_and_colours_and_pts_without_a_count():
    points = _cloud(30)
    intensity = RNG.integers(-2048, 2048, 30)
    colours = RNG.integers(0, 256, (30, 3))
    rows = [" ".join([repr(float(v)) for v in p] + [str(i)] + [str(c) for c in rgb])
            for p, i, rgb in zip(points, intensity, colours)]
    text = "\n".join(["20", *rows[:20], "10", *rows[20:]]) + "\n"
    for cloud in (read_cloud(text.encode(), filename="scan.pts"), read_cloud(text.encode())):
        assert cloud.format == "pts"
        np.testing.assert_array_equal(cloud.points, points)
        assert cloud.properties.dtype.names == ("x", "y", "z", "intensity", "red", "green", "blue")
        np.testing.assert_array_equal(cloud.properties["intensity"], intensity)
        np.testing.assert_array_equal(cloud.properties["blue"], colours[:, 2])
    # ShapeNet's part-segmentation .pts files are rows alone
    bare = "\n".join(_text_rows(points)).encode()
    np.testing.assert_array_equal(read_cloud(bare, filename="part.pts").points, points)


def test_pts_and_ptx_errors_name_the_line():
    rows = "\n".join(_text_rows(_cloud(5)))
    with pytest.raises(ParseError, match="truncated PTS: the block at line 1 announces 6 points but 5 rows") as e:
        read_cloud(f"6\n{rows}\n".encode(), "pts")
    assert e.value.where == "line 1"
    with pytest.raises(LimitExceeded, match="announces 1000000000000 points") as e:
        read_cloud(f"1000000000000\n{rows}\n".encode(), "pts", max_points=1000)
    with pytest.raises(ParseError, match="a PTS block's point count") as e:
        read_cloud(f"5\n{rows}\n2.5\n0 0 0\n".encode(), "pts")
    assert e.value.where == "line 7"
    with pytest.raises(ParseError, match="cannot read 'x' as a number") as e:
        read_cloud(b"3\n0 0 0\n1 x 1\n0 1 0\n", "pts")
    assert e.value.where == "line 3"
    with pytest.raises(ParseError, match="3, 4, 6 or 7 values, found 5"):
        read_cloud(b"2\n0 0 0 1 2\n1 1 1 1 2\n", "pts")
    lines = RAPIDLASSO_PTX.decode().splitlines()
    with pytest.raises(ParseError, match=r"the scan at line 1 has 3 × 3 = 9 points but 8 rows follow"):
        read_cloud("\n".join(lines[:-1]).encode(), "ptx")
    with pytest.raises(ParseError, match="4×4 matrix") as e:
        read_cloud("\n".join(lines[:7] + ["-0.296023 -0.955180 0.001152"] + lines[8:]).encode(), "ptx")
    assert e.value.where == "line 8"
    with pytest.raises(ParseError, match="a scan header has 10 lines, 4 follow"):
        read_cloud("\n".join(lines[:4]).encode(), "ptx")
    with pytest.raises(LimitExceeded, match="announces 1000000000000 points"):
        read_cloud("\n".join(["1000000", "1000000"] + lines[2:]).encode(), "ptx", max_points=10**6)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cut=st.integers(min_value=0, max_value=4000), flips=st.lists(st.tuples(st.integers(0, 4000),
                                                                              st.integers(0, 255)), max_size=4),
       fmt=st.sampled_from(["pcd_ascii", "pcd_binary", "pcd_compressed", "las", "laz", "stl", "stl_ascii", "obj",
                            "e57", "pts", "ptx"]))
def test_damaged_mesh_and_scanner_files_raise_only_volseg_errors(cut, flips, fmt):
    _read_damaged(_damage_original(fmt, _cloud(30)), cut, flips)


@functools.lru_cache(maxsize=4)
def _damage_original_e57(n: int) -> bytes:
    """One E57 for the damage test: pye57 writes a fresh GUID and time into every file."""
    return live.e57_bytes([_e57_scan(n)])


def _damage_original(fmt: str, points: np.ndarray) -> bytes:
    if fmt.startswith("pcd_"):
        encoding = fmt[4:].replace("compressed", "binary_compressed")
        return _pcd_bytes(np.round(points * 16).astype(np.float32) / 16, encoding,
                          np.arange(points.shape[0], dtype=np.uint16))
    if fmt in ("las", "laz"):
        return _las_bytes(points * 10, compressed=fmt == "laz")[0]
    if fmt == "pts":
        return ("\n".join([str(points.shape[0]), *(f"{row} 7 1 2 3" for row in _text_rows(points))]) + "\n").encode()
    if fmt == "ptx":
        return _ptx_scan(points, np.eye(4), 5, np.zeros((points.shape[0], 3))).encode()
    if fmt == "e57":
        return _damage_original_e57(points.shape[0])
    return _export(_mesh_of(points), fmt)


# --------------------------------------------------------------------------- mesh faces: surface samples


def _cad_box():
    import trimesh

    return trimesh.creation.box(extents=(2.0, 1.0, 1.0))  # 8 vertices, 12 triangles, exact coordinates


@pytest.mark.parametrize("file_type", ["stl", "stl_ascii", "obj", "off", "ply", "ply_ascii"])
def test_every_mesh_format_adds_the_same_points_on_a_cad_box(file_type):
    """The box's 8 corners leave its faces unsampled; every format reads its faces, and the points
    added - which depend on the triangles' corners and their order only - are the same."""
    box = _cad_box()
    if file_type == "ply_ascii":
        data = _export(box, "ply", encoding="ascii")
    else:
        data = _export(box, file_type)
    cloud = read_cloud(data, "stl" if file_type.startswith("stl") else file_type.split("_")[0])
    assert cloud.triangles == 12 and cloud.faces_unread is None
    assert cloud.surface_samples > 1900 and cloud.n_points == 8 + cloud.surface_samples
    assert cloud.surface_gap_share > 0.95 and cloud.sample_spacing == pytest.approx(np.sqrt(10 / 2000))
    # the vertices first (STL in the order its corners first appear), then the points on the faces
    assert {tuple(p) for p in cloud.points[:8]} == {tuple(p) for p in box.vertices}
    np.testing.assert_array_equal(cloud.properties["sampled"], np.repeat([0, 1], [8, cloud.surface_samples]))
    reference = read_cloud(_export(box, "off"), "off").points[8:]
    np.testing.assert_array_equal(cloud.points[8:], reference)
    np.testing.assert_allclose(np.min(np.array([1.0, 0.5, 0.5]) - np.abs(reference), axis=1), 0.0, atol=1e-12)


@pytest.mark.parametrize("file_type", ["obj", "off", "ply", "ply_ascii"])
def test_a_mesh_keeps_its_triangles_and_they_enter_its_id(file_type):
    """The faces are the file's (the same in every format that keeps the vertex order), over the
    vertices, and make the mesh another cloud than its vertices; without faces the id is unchanged."""
    box = _cad_box()
    data = _export(box, "ply", encoding="ascii") if file_type == "ply_ascii" else _export(box, file_type)
    fmt = file_type.split("_")[0]
    cloud = read_cloud(data, fmt)
    assert cloud.faces.dtype == np.int32 and cloud.faces.flags.c_contiguous
    np.testing.assert_array_equal(cloud.faces, box.faces)
    np.testing.assert_array_equal(cloud.points[:8], box.vertices)
    vertices = read_cloud(data, fmt, mesh="vertices")
    assert vertices.faces is None and vertices.n_points == 8
    plain_id = hashlib.sha256(np.asarray(box.vertices, dtype="<f8").tobytes()).hexdigest()
    assert cloud_id(vertices.points) == cloud_id(vertices.points, None) == plain_id
    assert cloud_id(vertices.points, np.empty((0, 3), dtype=np.int32)) == plain_id
    mesh_id = cloud_id(cloud.points, cloud.faces)
    assert mesh_id != cloud_id(cloud.points) and mesh_id != plain_id
    assert mesh_id == cloud_id(cloud.points, cloud.faces.astype(np.int64))  # the index type does not matter
    assert mesh_id != cloud_id(cloud.points, cloud.faces[:, [1, 2, 0]])  # the triangles' corners do
    reference = read_cloud(_export(box, "off"), "off")
    assert mesh_id == cloud_id(reference.points, reference.faces)


def test_a_bare_obj_vertex_line_is_named_not_skipped():
    with pytest.raises(ParseError) as info:
        read_cloud(b"v 0 0 0\nv\nv 1 0 0\nv 0 1 0\n", "obj")
    assert info.value.where == "line 2" and "vertex 1: expected 'v x y z', found 0 values" in info.value.message
    with pytest.raises(InputError) as info:  # the line numbers of the rows after it stay right
        read_cloud(b"v 0 0 0\nv 1 0 0\nv nan 0 0\n", "obj")
    assert info.value.where == "line 3"


def test_a_library_message_carries_no_memory_address():
    """numpy's literal_eval error names an AST node with its address; the message leaves it out, so the
    same file gets the same message every time."""
    header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (3, 3), 'x': f(1)}"
    header += b" " * (63 - (10 + len(header)) % 64) + b"\n"
    data = b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + bytes(72)
    messages = set()
    for _ in range(2):
        with pytest.raises(ParseError) as info:
            read_cloud(data, "npy")
        messages.add(info.value.message)
    (message,) = messages
    assert message.startswith("invalid NPY header: ") and "<ast.Call object>" in message and " at 0x" not in message


def test_polygons_are_kept_as_their_fanned_triangles_and_damaged_faces_as_none():
    text = b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\nf 1 2 5\n"
    np.testing.assert_array_equal(read_cloud(text, "obj").faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4]])
    damaged = read_cloud(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "obj")
    assert damaged.faces is None and damaged.faces_unread


def test_obj_faces_with_texture_and_normal_indices_negative_indices_and_a_quad():
    text = ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\n"
            "f -4/1/1 -3/1/1 -2//1 -1\n").encode()  # one quad, counted back from the last vertex
    cloud = read_cloud(text, "obj")
    assert cloud.triangles == 2 and cloud.surface_samples > 0
    added = cloud.points[4:]
    assert np.all(added[:, 2] == 0) and np.all((added[:, :2] >= 0) & (added[:, :2] <= 1))
    assert read_cloud(text, "obj", mesh="vertices").n_points == 4


def test_obj_triangles_with_texture_and_normal_indices_give_the_plain_ones_points():
    vertices = "v 0 0 0\nv 2 0 0\nv 0 2 0\nv 0 0 2\nvt 0 0\nvn 0 0 1\n"
    plain = read_cloud((vertices + "f 1 2 3\nf 1 2 4\n").encode(), "obj")
    for faces in ("f 1/1/1 2/1/1 3/1/1\nf 1//1 2//1 4//1\n", "f 1/1 2/1 3/1\nf 1 2 4\n"):
        cloud = read_cloud((vertices + faces).encode(), "obj")
        assert cloud.triangles == 2 and cloud.surface_samples == plain.surface_samples > 0
        np.testing.assert_array_equal(cloud.points, plain.points)


@pytest.mark.parametrize("fmt, data, message, where", [
    ("off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 99\n", "face 0 refers to vertex 99", "line 6"),
    ("off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 one 2\n", "expected a face 'n i1 ... in'", "line 6"),
    ("obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n", "expected 'f v1 v2 v3 ...'", "line 4"),
    ("obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "start at 1", "line 4"),
    ("obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -7\n", "face 0 refers to vertex -7 of 3", "line 4"),
    ("obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "face 0 refers to vertex 4 of 3", "line 4"),
])
def test_damaged_faces_leave_the_cloud_its_vertices_and_say_where(fmt, data, message, where):
    cloud = read_cloud(data, fmt)
    assert cloud.n_points == 3 and cloud.surface_samples == 0 and cloud.triangles == 0
    assert message in cloud.faces_unread and where in cloud.faces_unread


def _quad_grid(n: int = 6):
    """An n × n grid of unit quads in the plane z = 0 (a CAD panel), the vertices row by row."""
    xs, ys = np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0))
    points = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    corner = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    quads = np.stack([corner, corner + 1, corner + n + 2, corner + n + 1], axis=1)
    return points, quads


def _quad_file(points: np.ndarray, quads: np.ndarray, fmt: str) -> bytes:
    if fmt in ("ply", "ply_ascii"):
        return _ply_bytes(_vertex_table(points), text=fmt == "ply_ascii", faces=quads)
    if fmt == "off":
        return ("OFF\n%d %d 0\n" % (len(points), len(quads)) + "".join("%g %g %g\n" % tuple(p) for p in points)
                + "".join("4 %d %d %d %d 255 0 0\n" % tuple(q) for q in quads)).encode()  # with a colour each
    return ("".join("v %g %g %g\n" % tuple(p) for p in points)
            + "".join("f %d/1 %d/1 %d/1 %d/1\n" % tuple(q + 1) for q in quads)).encode()


@pytest.mark.parametrize("fmt", ["ply", "ply_ascii", "off", "obj"])
def test_quads_are_read_at_once_and_fanned_from_their_first_corner(fmt):
    points, quads = _quad_grid()
    cloud = read_cloud(_quad_file(points, quads, fmt), fmt.split("_")[0])
    fanned = np.concatenate([[[a, b, c], [a, c, d]] for a, b, c, d in quads])
    np.testing.assert_array_equal(cloud.faces, fanned)
    assert cloud.triangles == 72 and cloud.faces_unread is None
    # a quad whose last corner is no vertex: named, and the cloud keeps its vertices
    damaged = quads.copy()
    damaged[5, 3] = len(points)
    cloud = read_cloud(_quad_file(points, damaged, fmt), fmt.split("_")[0])
    named = "face 5 refers to vertex 50 of 49" if fmt == "obj" else "face 5 refers to vertex 49"
    assert cloud.faces is None and cloud.n_points == 49 and named in cloud.faces_unread, cloud.faces_unread


@pytest.mark.parametrize("fmt", ["off", "obj"])
def test_a_triangle_among_quads_takes_the_general_path(fmt):
    points, quads = _quad_grid(2)
    text = _quad_file(points, quads, fmt).decode()
    if fmt == "off":
        text = text.replace("OFF\n9 4 0", "OFF\n9 5 0") + "3 0 1 4\n"
    else:
        text += "f 1 2 5\n"
    fanned = np.concatenate([[[a, b, c], [a, c, d]] for a, b, c, d in quads] + [[[0, 1, 4]]])
    np.testing.assert_array_equal(read_cloud(text.encode(), fmt).faces, fanned)


@pytest.mark.parametrize("text", [False, True])
def test_ply_polygons_of_several_sizes_are_fanned(text):
    """A quad and a triangle: not the one-array path of polygons of one size, the mixed sizes' one."""
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    data = _ply_bytes(_vertex_table(square), text=text, faces=[np.array([0, 1, 2, 3]), np.array([0, 1, 4])])
    cloud = read_cloud(data)
    assert cloud.triangles == 3 and cloud.surface_samples > 0 and cloud.faces_unread is None
    added = cloud.points[5:]
    assert np.all((added[:, 2] == 0) | (added[:, 1] == 0))  # on the square or on the triangle y = 0


def _mixed_polygons(n_vertices: int = 60, n_faces: int = 120, seed: int = 0) -> list[np.ndarray]:
    """Polygons of 3 to 7 distinct corners in random order (a mesh as Blender exports it)."""
    rng = np.random.default_rng(seed)
    return [rng.choice(n_vertices, size=k, replace=False) for k in rng.integers(3, 8, size=n_faces)]


def _hand_fan(polygons) -> np.ndarray:
    return np.array([[p[0], p[j], p[j + 1]] for p in polygons for j in range(1, len(p) - 1)])


@pytest.mark.parametrize("text", [False, True])
@pytest.mark.parametrize("byte_order", ["<", ">"])
@pytest.mark.parametrize("len_type, val_type", [("u1", "i4"), ("u1", "u4"), ("u2", "i2"), ("i4", "u2"), ("i1", "i4")])
def test_ply_faces_of_mixed_sizes_are_read_without_plyfile_and_fanned(text, byte_order, len_type, val_type,
                                                                     monkeypatch):
    points = _cloud(60)
    polygons = _mixed_polygons()
    face_table = np.empty(len(polygons), dtype=[("vertex_indices", "O")])
    face_table["vertex_indices"] = polygons
    buffer = io.BytesIO()
    plyfile.PlyData([plyfile.PlyElement.describe(_vertex_table(points), "vertex"),
                     plyfile.PlyElement.describe(face_table, "face", len_types={"vertex_indices": len_type},
                                                 val_types={"vertex_indices": val_type})],
                    text=text, byte_order=byte_order).write(buffer)
    monkeypatch.setattr(plyfile.PlyData, "read", lambda *a, **k: pytest.fail("plyfile read the faces"))
    cloud = read_cloud(buffer.getvalue(), "ply")
    np.testing.assert_array_equal(cloud.faces, _hand_fan(polygons))
    # a damaged table (cut short; a row's count one too many) goes to plyfile, which says where
    monkeypatch.undo()
    data = buffer.getvalue()
    cut = read_cloud(data[:-2] if not text else data.rsplit(b" ", 1)[0] + b"\n", "ply")
    assert cut.faces is None and "cannot read the PLY's faces" in cut.faces_unread, cut.faces_unread


@pytest.mark.parametrize("byte_order", ["<", ">"])
def test_ply_runs_of_one_polygon_size_among_others_are_read_whole(byte_order, monkeypatch):
    """Runs long enough to be checked at once (quads, then empty polygons, pentagons), cut by single
    triangles, the last run ending the table: every row where the file has it."""
    rng = np.random.default_rng(5)
    sizes = [4] * 50 + [3] + [4] * 300 + [0] * 20 + [3, 3] + [5] * 9 + [4] * 7 + [3] + [4] * 129
    polygons = [rng.choice(60, size=k, replace=False) for k in sizes]
    face_table = np.empty(len(polygons), dtype=[("vertex_indices", "O")])
    face_table["vertex_indices"] = polygons
    buffer = io.BytesIO()
    plyfile.PlyData([plyfile.PlyElement.describe(_vertex_table(_cloud(60)), "vertex"),
                     plyfile.PlyElement.describe(face_table, "face", len_types={"vertex_indices": "u2"},
                                                 val_types={"vertex_indices": "i4"})],
                    byte_order=byte_order).write(buffer)
    monkeypatch.setattr(plyfile.PlyData, "read", lambda *a, **k: pytest.fail("plyfile read the faces"))
    np.testing.assert_array_equal(read_cloud(buffer.getvalue()).faces, _hand_fan(polygons))


def test_binary_ply_rows_without_triangles_are_skipped_and_a_bad_face_is_named_by_its_row():
    points = _cloud(10)
    polygons = [np.array([0, 1, 2]), np.array([], dtype=int), np.array([3, 99]), np.array([4]),
                np.array([5, 6, 7, 8])] + [np.array([], dtype=int)] * 40 + [np.array([1, 2, 3])]
    np.testing.assert_array_equal(read_cloud(_ply_bytes(_vertex_table(points), text=False, faces=polygons)).faces,
                                  [[0, 1, 2], [5, 6, 7], [5, 7, 8], [1, 2, 3]])  # a 2-corner face is no triangle
    polygons[-1] = np.array([1, 2, 10])
    cloud = read_cloud(_ply_bytes(_vertex_table(points), text=False, faces=polygons))
    assert cloud.faces is None and cloud.faces_unread.startswith("face 45 refers to vertex 10;"), cloud.faces_unread


def test_a_binary_ply_of_millions_of_empty_polygons_keeps_nothing_for_them():
    """Rows of no corners, one byte each: walked in runs, and nothing kept for them (they were an
    array entry each, 16 bytes a byte of the file)."""
    import tracemalloc

    n = 4_000_000
    data = (_binary_ply_header(_BINARY_VERTEX + f"element face {n + 1}\nproperty list uchar int vertex_indices\n")
            + _BINARY_TETRA[:48] + bytes(n) + _BINARY_TETRA[48:])
    tracemalloc.start()
    try:
        cloud = read_cloud(data, mesh="auto")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    np.testing.assert_array_equal(cloud.faces, [[0, 1, 2]])
    assert peak < 3 * len(data), (peak, len(data))


@pytest.mark.parametrize("fmt", ["off", "obj"])
def test_off_and_obj_faces_of_mixed_sizes_are_the_fan_of_each_polygon(fmt):
    points = _cloud(60)
    polygons = _mixed_polygons(seed=1)
    if fmt == "off":
        text = ("OFF\n60 %d 0\n" % len(polygons) + "".join("%.17g %.17g %.17g\n" % tuple(p) for p in points)
                + "".join(f"{len(p)} " + " ".join(map(str, p)) + "\n" for p in polygons))
    else:  # one corner counted back from the last vertex, as OBJ may
        text = ("".join("v %.17g %.17g %.17g\n" % tuple(p) for p in points)
                + "".join("f " + " ".join(str(i + 1) for i in p) + "\n" for p in polygons[:-1])
                + "f " + " ".join(str(i + 1) for i in polygons[-1][:-1]) + f" {polygons[-1][-1] - 60}\n")
    cloud = read_cloud(text.encode(), fmt)
    np.testing.assert_array_equal(cloud.faces, _hand_fan(polygons))
    np.testing.assert_array_equal(cloud.points[:60], points)


_BINARY_TETRA = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype="<f4").tobytes()
                 + bytes([3]) + np.array([0, 1, 2], dtype="<i4").tobytes())
_BINARY_VERTEX = "element vertex 4\nproperty float x\nproperty float y\nproperty float z\n"


def _binary_ply_header(elements: str) -> bytes:
    return f"ply\nformat binary_little_endian 1.0\n{elements}end_header\n".encode()


@pytest.mark.parametrize("elements, faces_read", [
    (_BINARY_VERTEX + "element face 200000000\nproperty list uchar int vertex_indices\n", False),
    (_BINARY_VERTEX + "element face 200000000\nproperty list uchar int vertex_indices\nproperty uchar flags\n", False),
    # the faces' own table is read without plyfile, and an element after it is not read at all
    (_BINARY_VERTEX + "element face 1\nproperty list uchar int vertex_indices\n"
     "element junk 200000000\nproperty list uchar int j\n", True),
])
def test_a_binary_ply_announcing_more_faces_than_it_holds_allocates_nothing_for_them(elements, faces_read):
    """A 60-byte file announcing 2·10⁸ faces: refused from the header's counts and the file's size,
    before plyfile allocates a table for every announced row (1.6 to 4.3 GB and 5 to 18 s before)."""
    import tracemalloc

    tracemalloc.start()
    try:
        cloud = read_cloud(_binary_ply_header(elements) + _BINARY_TETRA, mesh="auto")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20e6, peak
    np.testing.assert_array_equal(cloud.points[:4], [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    if faces_read:
        np.testing.assert_array_equal(cloud.faces, [[0, 1, 2]])
    else:
        assert cloud.faces is None
        assert cloud.faces_unread.startswith("truncated binary PLY: the header announces 4 vertex, 200000000 face, "
                                             "at least "), cloud.faces_unread


def test_a_binary_ply_list_element_before_the_vertices_announcing_more_rows_than_it_holds_is_refused():
    import tracemalloc

    data = _binary_ply_header("element junk 200000000\nproperty list uchar int j\n" + _BINARY_VERTEX) + bytes(49)
    tracemalloc.start()
    try:
        with pytest.raises(ParseError) as info:
            read_cloud(data)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20e6, peak
    assert info.value.message == ("truncated binary PLY: the header announces 200000000 junk, 4 vertex, at least "
                                  "200000048 bytes, but only 49 bytes follow it") and info.value.where == "header"


def test_an_off_face_index_beyond_int64_is_named():
    data = b"OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n4 0 1 2 99999999999999999999999\n"
    cloud = read_cloud(data, "off")
    assert cloud.faces is None and cloud.n_points == 4
    assert cloud.faces_unread == ("face 1 refers to vertex 99999999999999999999999; the file has 4 vertices "
                                  "(0 … 3) (line 8)")


def test_a_short_off_face_list_is_read_as_far_as_it_goes(caplog):
    data = b"OFF\n4 3 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n"  # announces 3 faces, has 2
    with caplog.at_level(logging.WARNING, logger="volseg.io"):
        cloud = read_cloud(data, "off")
    assert cloud.triangles == 2 and cloud.surface_samples > 0 and cloud.faces_unread is None
    assert "announces 3 faces but has only 2 face lines" in caplog.text
    np.testing.assert_array_equal(cloud.points[:4], [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    assert np.all(cloud.points[4:].min(axis=1) == 0)  # on the two faces: z = 0 or y = 0


def test_a_ply_face_out_of_range_and_a_ply_point_cloud():
    points = _cloud(12)
    bad = _ply_bytes(_vertex_table(points), text=False, faces=np.array([[0, 1, 2], [3, 4, 12]]))
    cloud = read_cloud(bad)
    assert cloud.n_points == 12 and "face 1 refers to vertex 12" in cloud.faces_unread
    plain = read_cloud(_ply_bytes(_vertex_table(points), text=False))
    assert plain.triangles == 0 and plain.faces_unread is None and plain.surface_samples == 0


def test_samples_carry_their_nearest_vertexs_properties_at_their_own_coordinates():
    from scipy.spatial import cKDTree

    box = _cad_box()
    table = np.empty(8, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("quality", "f8")])
    for k, axis in enumerate("xyz"):
        table[axis] = box.vertices[:, k]
    table["red"], table["quality"] = np.arange(8) * 30, np.arange(8) / 8
    cloud = read_cloud(_ply_bytes(table, text=False, faces=box.faces))
    props, n = cloud.properties, 8
    assert props.dtype.names == ("x", "y", "z", "red", "quality", "sampled")
    np.testing.assert_array_equal(props["red"][:n], table["red"])
    _, nearest = cKDTree(box.vertices).query(cloud.points[n:])
    np.testing.assert_array_equal(props["red"][n:], table["red"][nearest])
    np.testing.assert_array_equal(props["quality"][n:], table["quality"][nearest])
    np.testing.assert_array_equal(props["x"][n:], cloud.points[n:, 0].astype(np.float32))
    # the labelled PLY writes them: plyfile reads the sampled flag and the properties back
    from volseg.output import labelled_ply_bytes

    back = plyfile.PlyData.read(io.BytesIO(labelled_ply_bytes(cloud.points, np.zeros(cloud.n_points, int),
                                                              props)))["vertex"].data
    np.testing.assert_array_equal(back["sampled"], props["sampled"])
    np.testing.assert_array_equal(back["quality"], props["quality"])  # (red is the label's colour there)


def test_the_limits_bound_the_samples():
    data = _export(_cad_box(), "stl")
    assert read_cloud(data, max_points=100).n_points <= 100
    assert read_cloud(data, max_surface_samples=0).n_points == 8
    assert read_cloud(data, max_surface_samples=50).surface_samples <= 50
    with pytest.raises(InputError, match="mesh must be one of auto, vertices"):
        read_cloud(data, mesh="faces")


def _reference_significant_lines(text: str) -> list[tuple[int, str]]:
    """The rule, line by line: '#' starts a comment, blank lines go, numbers are splitlines()'s."""
    out = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0]
        if line.strip():
            out.append((number, line))
    return out


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.sampled_from(["1 2 3", "4 5 6 # c", "# only a comment", "", "   ", "\u3000", "7\t8\t9",
                                 "x"]), max_size=60),
       st.lists(st.sampled_from(["\n", "\r\n", "\r", "\v", "\x1c", "\u2028"]), min_size=1, max_size=60),
       st.integers(1, 16))
def test_significant_lines_split_in_chunks_are_those_of_the_whole_text(monkeypatch, rows, ends, chunk):
    import volseg.io as vio

    text = "".join(row + ends[k % len(ends)] for k, row in enumerate(rows))
    monkeypatch.setattr(vio, "_LINES_CHUNK", chunk)
    lines = vio._significant_lines(text)
    assert list(lines) == _reference_significant_lines(text)
    assert [lines[k] for k in range(len(lines))] == list(lines) and list(lines[1:3]) == list(lines)[1:3]


def test_a_text_of_more_lines_than_the_limit_allows_is_refused_before_they_are_kept():
    """100 064 lines of data at most for a limit of 100 000 points; comments and blank lines do not count."""
    rows = "".join(f"{k} {k % 7} {k % 11}\n" for k in range(100_065))
    with pytest.raises(LimitExceeded) as info:
        read_cloud(rows.encode(), "xyz", max_points=100_000)
    assert info.value.message == ("the text has 100065 lines of data, more than the 100064 that the limit of "
                                  "100000 points allows")
    commented = "# a comment\n\n" * 200_000 + "".join(f"{k} {k % 7} {k % 11}\n" for k in range(1000))
    assert read_cloud(commented.encode(), "xyz", max_points=100_000).n_points == 1000
    # a mesh: eight lines a point (vertices, faces, texture coordinates, normals)
    off = b"OFF\n4 900000 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n" + b"3 0 1 2\n" * 900_000
    with pytest.raises(LimitExceeded) as info:
        read_cloud(off, "off", max_points=100_000)
    assert "the OFF file has 900006 lines of data, more than the 800064" in info.value.message
    assert read_cloud(off, "off", max_points=200_000).faces.shape == (900_000, 3)


@pytest.mark.parametrize("fmt", ["off", "obj", "ply", "xyz", "pts"])
def test_a_file_of_millions_of_short_lines_is_refused_in_a_fraction_of_its_memory(fmt):
    """4·10⁶ lines of two bytes (8 MB) against a limit of 10 000 points: refused, and what is kept
    for the lines while they are counted stays within a few times the file (it was about 190 bytes
    a line kept, 90 times the file)."""
    n = 4_000_000
    head = {"off": b"OFF\n4 %d 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n" % n,
            "obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n",
            "ply": b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                   b"element face %d\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n"
                   % n,
            "xyz": b"", "pts": b"%d\n" % n}[fmt]
    line = {"obj": b"f\n", "xyz": b"1\n", "pts": b"1\n"}.get(fmt, b"0\n")
    data = head + line * n
    tracemalloc.start()
    try:
        with pytest.raises(LimitExceeded) as info:
            read_cloud(data, fmt, max_points=10_000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "lines of data, more than the" in info.value.message, info.value.message
    assert peak < 6 * len(data), (peak, len(data))


def test_a_text_of_more_columns_than_are_read_is_refused_at_once():
    """One row of 10⁵ numbers (200 kB): a 400 naming the limit, in milliseconds (the property names were
    made unique against a list, 20 s for 8·10⁴ columns); 256 columns are read, their names unique."""
    started = time.perf_counter()
    with pytest.raises(ParseError) as info:
        read_cloud(b"0 " * 100_000 + b"\n", "xyz")
    assert time.perf_counter() - started < 5.0
    assert info.value.message == ("the data have 100000 columns; at most 256 are read (x y z and the points' "
                                  "properties)") and info.value.where == "line 1"
    header = "x y z " + " ".join(["a"] * 253)
    rows = "\n".join(" ".join(str(float(k + c)) for c in range(256)) for k in range(12))
    cloud = read_cloud((header + "\n" + rows + "\n").encode(), "xyz")
    names = cloud.properties.dtype.names
    assert len(names) == 256 and len(set(names)) == 256 and names[3:6] == ("a", "a_2", "a_3")
    np.testing.assert_array_equal(cloud.properties[names[-1]], np.arange(12) + 255.0)


@pytest.mark.parametrize("fmt", ["off", "obj"])
def test_a_face_of_more_corners_than_a_face_may_have_is_named_before_its_line_is_split(fmt):
    """A face line of 4·10⁶ corners (the limit is 65 536): the vertices stay, the faces are unread with the
    line named, and splitting the line costs no string a corner (about 30 times the file)."""
    n = 4_000_000
    if fmt == "off":
        data = b"OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n%d " % n + b"0 " * n + b"\n"
        line = 7
    else:
        data = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf " + b"1 " * n + b"\n"
        line = 5
    tracemalloc.start()
    try:
        cloud = read_cloud(data, fmt)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert cloud.faces is None and cloud.faces_unread == f"a face of more than 65536 corners (line {line})"
    np.testing.assert_array_equal(cloud.points[:3], [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert peak < 12 * len(data), (peak, len(data))


@pytest.mark.parametrize("text", [False, True])
@pytest.mark.parametrize("byte_order", ["<", ">"])
@pytest.mark.parametrize("sizes", [[3] * 40, [3, 4, 5] * 14 + [4] * 30])
@pytest.mark.parametrize("layout", [
    [("vertex_indices", "O"), ("red", "u1"), ("green", "u1"), ("blue", "u1")],  # MeshLab's face colours
    [("flags", "<i4"), ("vertex_indices", "O"), ("quality", "<f4")],  # scalars on both sides, a float
])
def test_ply_faces_with_scalar_properties_beside_the_list(text, byte_order, sizes, layout, monkeypatch):
    """Face rows with a colour or flags beside their corners are read without plyfile (but an ASCII
    float, which plyfile reads), and give the fan of their corners."""
    rng = np.random.default_rng(len(sizes))
    polygons = [rng.choice(60, size=k, replace=False) for k in sizes]
    face_table = np.empty(len(polygons), dtype=layout)
    face_table["vertex_indices"] = polygons
    for name, kind in layout:
        if kind != "O":
            face_table[name] = rng.integers(0, 200, len(polygons))
    buffer = io.BytesIO()
    plyfile.PlyData([plyfile.PlyElement.describe(_vertex_table(_cloud(60)), "vertex"),
                     plyfile.PlyElement.describe(face_table, "face", val_types={"vertex_indices": "i4"})],
                    text=text, byte_order=byte_order).write(buffer)
    if not (text and any(kind == "<f4" for _, kind in layout)):
        monkeypatch.setattr(plyfile.PlyData, "read", lambda *a, **k: pytest.fail("plyfile read the faces"))
    np.testing.assert_array_equal(read_cloud(buffer.getvalue()).faces, _hand_fan(polygons))
