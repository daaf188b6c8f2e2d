"""Reading point clouds (PLY, XYZ/TXT/CSV, OFF, NPY, OBJ, STL, PCD, LAS/LAZ, E57, PTS/PTX) into a :class:`PointCloud`.

Every reader follows the same rules:

* counts announced by a header are checked against ``max_points`` and against the
  number of bytes or lines actually present *before* anything proportional to the
  announced count is allocated, so a hostile header cannot exhaust memory;
* a problem is reported as a :class:`~volseg.errors.VolsegError` subclass whose
  ``where`` says where it is ("header line 4", "line 17", "vertex 12", "row 3");
  no raw numpy or plyfile exception escapes :func:`read_cloud`;
* points come back in input order as a C-contiguous ``(N, 3)`` float64 array.

PLY is parsed with ``plyfile``; only the elements up to and including ``vertex`` are
read for the points, so other elements (Stanford's ``range_grid``) cost nothing and may
have any layout.  Of a mesh (PLY, OFF, OBJ, STL) the vertices are the points: OBJ's
``v`` lines in file order, STL's triangle corners merged into distinct vertices in the
order they first appear (an STL stores every corner once per triangle); with ``mesh='auto'``
its faces are read too, and where the vertices leave most of the surface unsampled (a CAD
export) points on the faces follow the vertices (:mod:`volseg.sampling`).  PCL's PCD
(ASCII, binary and binary_compressed) is decoded with ``pypcd4`` and LAS/LAZ with
``laspy`` (LAZ through its ``lazrs`` backend), each after the header's counts and the
data's size have been checked here; their scalar fields (PCD) and dimensions (LAS:
intensity, classification, colour, ...) become the properties.  ASTM E57 is read by ``pye57``
(libE57Format): every scan in the file's common frame, without the points marked invalid.
LAZ and E57 are decoded in a child process (:mod:`volseg._decoder_child`): their native
decoders can take a whole process down on a damaged file.  Leica's text formats are read
here: PTS (blocks of a count and rows ``x y z [intensity] [r g b]``) and PTX (scans of a
10-line header with the scan's 4×4 matrix, which is applied).
"""

from __future__ import annotations

import codecs
import hashlib
import io
import logging
import re
from array import array
from dataclasses import dataclass
from os import PathLike, fspath
from pathlib import Path
from typing import Callable

import numpy as np
import numpy.lib.recfunctions as rfn
import plyfile

from .errors import DegenerateInput, InputError, LimitExceeded, ParseError, UnsupportedFormat, VolsegError
from .sampling import (DEFAULT_MAX_SURFACE_SAMPLES, fan_polygons, fan_triangles, ragged_polygons, ranks_in_groups,
                       surface_gap_samples)

log = logging.getLogger(__name__)

SUPPORTED_FORMATS = ("ply", "xyz", "txt", "csv", "off", "npy", "obj", "stl", "pcd", "las", "laz", "e57", "pts", "ptx")

_SUFFIX_FORMATS = {f".{fmt}": fmt for fmt in SUPPORTED_FORMATS}
# Suffixes we recognise but do not read: better a clear refusal than a sniffing guess.
_UNSUPPORTED_SUFFIXES = {
    ".gz": "compressed input", ".zip": "compressed input", ".bz2": "compressed input",
    ".xz": "compressed input", ".zst": "compressed input", ".7z": "compressed input",
    ".npz": "NPZ archives", ".vtk": "VTK", ".vtp": "VTK XML", ".glb": "glTF", ".gltf": "glTF",
    ".xyzrgb": "XYZRGB",
    # volume meshes (libigl's tutorial data has .mesh): their text would otherwise be read as columns
    ".mesh": "MEDIT meshes", ".msh": "Gmsh meshes", ".wrl": "VRML", ".dae": "COLLADA", ".fbx": "FBX",
    ".3ds": "3DS",
}

_NUMPY_MAGIC = b"\x93NUMPY"
# Geomview's OFF keyword: [ST][C][N][4][n]OFF.
_OFF_KEYWORD = re.compile(r"^(ST)?(C)?(N)?(4)?(n)?OFF$")
# plyfile reads the header one character at a time; a PLY (or PCD) header longer than this
# is not a file we want, and the bound keeps a header-less blob from being scanned.
_MAX_HEADER_BYTES = 1 << 20
_SNIFF_BYTES = 4096
# Statements an OBJ file starts with (vertices, groups, materials, ...), which no column of numbers does.
_OBJ_KEYWORDS = frozenset({"v", "vn", "vt", "vp", "f", "l", "p", "o", "g", "s", "mtllib", "usemtl"})
# What follows a vertex index in an OBJ face corner: "/vt", "/vt/vn" or "//vn".
_OBJ_TEXTURE_AND_NORMAL = re.compile(r"/\S*")
# A PCD header: comment lines, then VERSION (or FIELDS, where a writer leaves VERSION out).
_PCD_HEADER = re.compile(rb"\A\s*(?:#[^\n]*\n\s*)*(?:VERSION|FIELDS)\s")

RowWhere = Callable[[int], str]


@dataclass
class PointCloud:
    """A point cloud as read from a file.

    Attributes
    ----------
    points : (N, 3) float64, C-contiguous
        Coordinates in input order.
    properties : numpy structured array or None
        For PLY input every vertex property (x, y, z included) with its original
        type in native byte order, N rows; for text and NPY input with more than
        three columns the columns as float fields ``x, y, z, <name>...``; for PCD its
        scalar fields, for LAS/LAZ x, y, z (scaled, float64) and every other
        dimension, for E57 x, y, z, the fields every scan has and ``scan``, for
        PTS/PTX the intensity and colours (and PTX's ``scan``); else None (OFF, OBJ, STL).
    format : str
        The format that was read (one of :data:`SUPPORTED_FORMATS`).
    source : str or None
        The path or filename the cloud came from, if known.
    triangles : int
        Of a mesh (:data:`MESH_FORMATS`) read with ``mesh='auto'``: its faces, as
        triangles (0 for a point cloud, or with ``mesh='vertices'``).
    surface_samples : int
        Points added on the faces where the vertices leave gaps
        (:func:`volseg.sampling.surface_gap_samples`): the last ``surface_samples``
        rows of ``points``, after the file's vertices, and ``properties`` then has a
        ``sampled`` field (1 for them, 0 for the vertices).
    sample_spacing : float or None
        The spacing the faces were sampled at (None without faces).
    surface_gap_share : float or None
        The share of the surface the vertices leave unsampled (None without faces);
        points are added only from a half up (:func:`volseg.sampling.surface_gap_samples`).
    faces_unread : str or None
        Why a mesh's faces could not be read (the cloud is then its vertices).
    faces : (F, 3) int32 or None
        Of a mesh read with ``mesh='auto'``: its faces as triangles (polygons fanned), indices
        of the file's vertices, the first rows of ``points`` (None for a point cloud, with
        ``mesh='vertices'`` or where the faces could not be read).  They are part of the
        cloud's :func:`cloud_id`, and the labelled PLY carries them with a label each.
    """

    points: np.ndarray
    properties: np.ndarray | None
    format: str
    source: str | None = None
    triangles: int = 0
    surface_samples: int = 0
    sample_spacing: float | None = None
    surface_gap_share: float | None = None
    faces_unread: str | None = None
    faces: np.ndarray | None = None

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])


def cloud_id(points: np.ndarray, faces: np.ndarray | None = None) -> str:
    """SHA-256 hex digest of the coordinates as little-endian float64, -0.0 counted as 0.0,
    and of a mesh's triangles.

    The same cloud read from another format (or another float width that converts
    to the same doubles) has the same id.  Adding 0.0 turns -0.0 into 0.0 and leaves
    every other double as it is: a text file's "-0" and a LAS file's scaled zero are
    the same coordinate, and the ids of clouds without a negative zero do not change.

    ``faces`` (``PointCloud.faces``, (F, 3)), when given and not empty, enter the hash after
    the coordinates as little-endian int64, behind a 15-byte separator (so that the bytes
    hashed are never a plain cloud's, whose length is a multiple of 24): a mesh read with
    its faces is another cloud than its vertices alone (its labelled PLY has the faces), and
    the same mesh from PLY, OFF, OBJ or STL with the same vertex order is one cloud.
    Without faces the id is that of the coordinates alone.
    """
    coordinates = np.ascontiguousarray(points, dtype="<f8") + 0.0
    digest = hashlib.sha256(coordinates.astype("<f8", copy=False).tobytes())
    if faces is not None and len(faces):
        digest.update(b"\0volseg-faces\0" + np.ascontiguousarray(faces, dtype="<i8").tobytes())
    return digest.hexdigest()


def read_cloud(
    source: str | PathLike | bytes | bytearray | memoryview,
    format: str | None = None,
    *,
    filename: str | None = None,
    max_points: int | None = None,
    mesh: str = "auto",
    max_surface_samples: int = DEFAULT_MAX_SURFACE_SAMPLES,
) -> PointCloud:
    """Read a point cloud from a path or from bytes.

    Parameters
    ----------
    source : path or bytes
        A file path (``str`` or ``os.PathLike``) or the file's content.
    format : str, optional
        One of :data:`SUPPORTED_FORMATS`: 'ply', 'xyz', 'txt', 'csv', 'off', 'npy', 'obj',
        'stl', 'pcd', 'las', 'laz', 'e57', 'pts', 'ptx'.
        Overrides detection. Without it the suffix of ``filename`` (or of the path)
        decides, and without a known suffix the content is sniffed: PLY, NumPy, LAS
        and E57 magic, a binary STL's size, a PCD header, the ``OFF``, ``solid`` (ASCII
        STL) or OBJ keywords, PTS's and PTX's count lines, else text columns.
    filename : str, optional
        Name of the upload when ``source`` is bytes; used for the suffix and as
        :attr:`PointCloud.source`.
    max_points : int, optional
        Refuse (``LimitExceeded``) a cloud with more points, before reading it.
    mesh : {'auto', 'vertices'}
        Of a mesh (PLY with faces, OFF, OBJ, STL) 'vertices' reads the vertices
        only; 'auto' (the default) also reads its faces and adds points on them where
        the vertices leave the surface unsampled (a CAD export's flat faces and long
        slivers, :func:`volseg.sampling.surface_gap_samples`).  An evenly meshed
        surface gets none, and its cloud is its vertices either way.  Faces that cannot
        be read leave the cloud its vertices (``faces_unread`` says why).
    max_surface_samples : int
        Most points added to one mesh (and never more than ``max_points`` allows).

    Returns
    -------
    PointCloud

    Raises
    ------
    ParseError
        Malformed, truncated or inconsistent file.
    UnsupportedFormat
        Unknown format, or content that matches no supported format.
    LimitExceeded
        More points than ``max_points``.
    InputError
        Non-finite coordinates (``where`` names the first bad point), unreadable path.
    DegenerateInput
        A well-formed file with no points.
    """
    if mesh not in MESH_MODES:
        raise InputError(f"mesh must be one of {', '.join(MESH_MODES)}, not {mesh!r}", where="mesh")
    if format is None:
        # Refuse e.g. a .las path before reading what may be a large file.
        _refuse_unsupported_suffix(filename or (fspath(source) if isinstance(source, (str, PathLike)) else None))
    data, name = _load_source(source, filename)
    if len(data) == 0:
        raise ParseError("the input is empty (0 bytes)", where="file")
    fmt = _choose_format(data, format, name)
    faces_of = None  # a mesh's faces, read from what its vertex reader parsed (when they are wanted)
    try:
        if fmt in _MESH_READERS:
            points, properties, row_where, faces_of = _MESH_READERS[fmt](data, max_points)
        else:
            points, properties, row_where = _READERS[fmt](data, max_points)
    except ParseError as exc:
        hinted = _with_sniff_hint(exc, data, fmt)
        if hinted is exc:
            raise
        raise hinted from exc
    except VolsegError:
        raise
    except MemoryError as exc:
        raise LimitExceeded(f"not enough memory to read this {fmt.upper()} input") from exc
    except Exception as exc:  # the promise is that no library exception escapes
        raise ParseError(f"could not read the input as {fmt.upper()}: {_library_text(exc)}") from exc
    if points.shape[0] == 0:
        raise DegenerateInput(f"the {fmt.upper()} input contains no points", where="file")
    _check_finite(points, row_where)
    log.debug("read %d points from %s (%s)", points.shape[0], name or "<bytes>", fmt)
    cloud = PointCloud(points=points, properties=properties, format=fmt, source=name)
    if mesh == "auto" and faces_of is not None:
        # The vertices were read: damaged faces cost the samples, not the upload.
        try:
            cloud = _with_surface_samples(cloud, faces_of, max_points, max_surface_samples)
        except VolsegError as exc:
            cloud.faces_unread = exc.message + (f" ({exc.where})" if exc.where else "")
        except MemoryError:
            cloud.faces_unread = "not enough memory to read the faces"
        except Exception as exc:  # no library exception escapes, and the vertices stand on their own
            cloud.faces_unread = f"could not read the faces: {_first_line(exc)}"
        if cloud.faces_unread:
            log.warning("the faces of %s were not read: %s", name or "<bytes>", cloud.faces_unread)
    return cloud


# --------------------------------------------------------------------------- source & format


def _load_source(source, filename: str | None) -> tuple[bytes, str | None]:
    """The bytes to parse and the name to report for them."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        return bytes(source), filename
    if isinstance(source, (str, PathLike)):
        path = Path(fspath(source))
        try:
            return path.read_bytes(), filename or str(path)
        except OSError as exc:
            raise InputError(f"cannot read {path}: {exc.strerror or exc}", where=str(path)) from exc
    if hasattr(source, "read"):
        content = source.read()
        if isinstance(content, str):
            content = content.encode("utf-8")
        return bytes(content), filename or getattr(source, "name", None)
    raise InputError(f"cannot read a point cloud from a {type(source).__name__}; give a path or bytes")


def _choose_format(data: bytes, format: str | None, name: str | None) -> str:
    """Explicit format, else the name's suffix, else the content's look."""
    if format is not None:
        fmt = format.lower().lstrip(".")
        if fmt not in SUPPORTED_FORMATS:
            raise UnsupportedFormat(
                f"unsupported format {format!r}; supported: {', '.join(SUPPORTED_FORMATS)}", where="format"
            )
        return fmt
    if name:
        suffix = Path(name).suffix.lower()
        if suffix in _SUFFIX_FORMATS:
            return _SUFFIX_FORMATS[suffix]
        _refuse_unsupported_suffix(name)
    sniffed = _sniff_format(data)
    if sniffed is None:
        raise UnsupportedFormat(
            "unrecognised content: not PLY, OFF, NPY, OBJ, STL, PCD, LAS or E57, and not text columns of numbers",
            where="file",
        )
    return sniffed


def _refuse_unsupported_suffix(name: str | None) -> None:
    suffix = Path(name).suffix.lower() if name else ""
    if suffix in _UNSUPPORTED_SUFFIXES:
        raise UnsupportedFormat(
            f"{_UNSUPPORTED_SUFFIXES[suffix]} ({suffix}) is not supported; supported: {', '.join(SUPPORTED_FORMATS)}",
            where="filename",
        )


def _sniff_format(data: bytes) -> str | None:
    """Guess the format from the first bytes; None for binary content we do not know."""
    if data.startswith(_NUMPY_MAGIC):
        return "npy"
    if data[:4] in (b"ply\n", b"ply\r"):
        return "ply"
    if data.startswith(b"LASF"):
        return "laz" if _las_is_compressed(data) else "las"
    if data.startswith(_E57_SIGNATURE):
        return "e57"
    # Before the text test: a binary STL's header may say "solid" (SolidWorks writes that).
    if _is_binary_stl(data):
        return "stl"
    head = data[:_SNIFF_BYTES]
    # A binary PCD has a text header and NUL bytes after it.
    if _PCD_HEADER.match(head):
        return "pcd"
    if b"\x00" in head:
        return None
    try:
        text = codecs.getincrementaldecoder("utf-8")().decode(head, final=False)
    except UnicodeDecodeError:
        return None
    contents = (line.split("#", 1)[0].split() for line in text.splitlines())
    first, second = next((c for c in contents if c), None), next((c for c in contents if c), None)
    if first is None:
        return "xyz"
    if _OFF_KEYWORD.match(first[0]):
        return "off"
    if first[0] == "solid":
        return "stl"
    if first[0] in _OBJ_KEYWORDS:
        return "obj"
    # Leica's text formats start with counts: a PTS its points, a PTX a scan's columns and rows
    if len(first) == 1 and first[0].isdigit() and second is not None:
        if len(second) == 1 and second[0].isdigit():
            return "ptx"
        if len(second) >= 3:
            return "pts"
    return "xyz"


def _with_sniff_hint(exc: ParseError, data: bytes, fmt: str) -> ParseError:
    """Add 'the content looks like X' when a declared format disagrees with the content."""
    sniffed = _sniff_format(data)
    # Text columns are the fallback guess, so they carry no information worth a hint.
    if sniffed in (None, "xyz", fmt):
        return exc
    return type(exc)(
        f"{exc.message} (the content looks like {sniffed.upper()}; check the format or file suffix)",
        where=exc.where,
    )


def _check_count(count: int, max_points: int | None, where: str) -> None:
    if count < 0:
        raise ParseError(f"negative point count {count}", where=where)
    if max_points is not None and count > max_points:
        raise LimitExceeded(
            f"the input announces {count} points, more than the limit of {max_points}", where=where
        )


def _check_finite(points: np.ndarray, row_where: RowWhere) -> None:
    """InputError naming the first point with a NaN or infinite coordinate."""
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(
            f"point {i} has a non-finite coordinate {tuple(float(v) for v in points[i])}; "
            f"{int(bad.sum())} point(s) are affected",
            where=row_where(i),
        )


def _decode_text(data: bytes) -> str:
    nul = data.find(b"\x00")
    if nul >= 0:
        raise ParseError(f"binary content (NUL byte at offset {nul}) in a text format", where=f"byte {nul}")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ParseError(f"not a text file: byte {exc.start} is not valid UTF-8", where=f"byte {exc.start}") from exc


class _Lines:
    """The significant lines of a text, as :func:`_significant_lines` gives them: ``lines[k]`` is
    (1-based line number, content), a slice is a ``_Lines`` again, iteration gives the pairs.

    The numbers are kept in one array and the contents in one list, not as a pair object per line:
    a line of "0 0 0" costs about 60 bytes instead of 190."""

    __slots__ = ("numbers", "contents")

    def __init__(self, numbers: array, contents: list[str]):
        self.numbers, self.contents = numbers, contents

    def __len__(self) -> int:
        return len(self.contents)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return _Lines(self.numbers[k], self.contents[k])
        return self.numbers[k], self.contents[k]

    def __iter__(self):
        return zip(self.numbers, self.contents)

    def extend(self, other: "_Lines") -> None:
        self.numbers.extend(other.numbers)
        self.contents.extend(other.contents)


#: Characters of text that :func:`_significant_lines` splits at a time (after a newline).
_LINES_CHUNK = 1 << 20


def _significant_lines(text: str, max_lines: int | None = None, limit: Callable[[int], str] | None = None
                       ) -> _Lines:
    """(1-based line number, content) of the lines left after '#' comments and blanks.

    With ``max_lines``, a text of more significant lines is refused (:class:`LimitExceeded`, with
    ``limit(n)`` as the message, n the text's count of them) while they are counted, before they
    are all kept: a file of millions of short lines would otherwise cost far more memory than the
    largest file the limits let through.  The text is split a chunk at a time, cut after a newline,
    so the line numbers are those of ``text.splitlines()``."""
    numbers, contents = array("q"), []
    base, counted = 0, 0
    for chunk, lines in _line_chunks(text):
        if "#" not in chunk and all(map(str.strip, lines)):  # every line a line of data: taken at once
            kept = len(lines)
            if max_lines is None or counted + kept <= max_lines:
                numbers.extend(range(base + 1, base + 1 + kept))
                contents.extend(lines)
        else:
            kept = 0
            for number, line in enumerate(lines, start=base + 1):
                if "#" in line:
                    line = line.split("#", 1)[0]
                if line.strip():
                    kept += 1
                    if max_lines is None or counted + kept <= max_lines:
                        numbers.append(number)
                        contents.append(line)
        counted += kept
        if max_lines is not None and counted > max_lines:
            contents.clear()  # from here on the lines are only counted
        base += len(lines)
    if max_lines is not None and counted > max_lines:
        raise LimitExceeded(limit(counted) if limit else f"the input has {counted} lines of data, more than "
                            f"the limit of {max_lines}", where="file")
    return _Lines(numbers, contents)


def _line_chunks(text):
    """(chunk, ``chunk.splitlines()``) of a text (str or bytes) about :data:`_LINES_CHUNK` long, each cut
    after a newline, so that the lines of the chunks are those of the whole and at most one chunk's are
    held at a time."""
    newline = "\n" if isinstance(text, str) else b"\n"
    start = 0
    while start < len(text):
        end = text.find(newline, start + _LINES_CHUNK)
        end = len(text) if end < 0 else end + 1
        chunk = text[start:end]
        yield chunk, chunk.splitlines()
        start = end


#: Most columns a text of columns may have: x y z and the points' properties (scanner exports have a
#: dozen at most; each column is a field of every point, of the store's table and of the labelled PLY).
MAX_TEXT_COLUMNS = 256

#: Most corners a face of a text mesh may have: a line of more is no face (and would cost a string a
#: corner to split); binary PLY faces take no memory per corner and have no such limit.
MAX_FACE_CORNERS = 1 << 16

#: Lines of data a text mesh (OFF, OBJ, ASCII PLY) may have per point of the limit: its vertices, and
#: faces, texture coordinates and normals (a closed triangle mesh has two faces per vertex).
MESH_LINES_PER_POINT = 8


def _line_limit(max_points: int | None, per_point: int, what: str) -> dict:
    """:func:`_significant_lines`' ``max_lines`` and ``limit`` for a text of ``per_point`` lines a point."""
    if max_points is None:
        return {}
    max_lines = per_point * max_points + 64  # (and a few lines of header)
    return {"max_lines": max_lines,
            "limit": lambda n: (f"{what} has {n} lines of data, more than the {max_lines} that the limit of "
                                f"{max_points} points allows")}


def _as_points(columns: np.ndarray) -> np.ndarray:
    # a damaged file's values may not fit float64 (NaN or overflow); read_cloud refuses them next
    # (_check_finite) with the row, so numpy's warning says nothing the error does not
    with np.errstate(invalid="ignore", over="ignore"):
        return np.ascontiguousarray(columns, dtype=np.float64)


# --------------------------------------------------------------------------- PLY


def _read_ply(data: bytes, max_points: int | None):
    """The ``vertex`` element, and (deferred) the ``face`` element's triangles."""
    header, body_offset = _parse_ply_header(data)
    names = [e.name for e in header.elements]
    if "vertex" not in names:
        raise ParseError(f"the PLY has no 'vertex' element (elements: {', '.join(names) or 'none'})",
                         where="header")
    vi = names.index("vertex")
    vertex = header.elements[vi]
    _check_ply_vertex_properties(vertex)
    _check_count(vertex.count, max_points, where="header")
    if header.text:
        table = _read_ply_ascii_vertices(header, vi, data, body_offset, max_points)
    else:
        table = _read_ply_binary_vertices(header, vi, data, body_offset)
    table = _native(table)
    if not header.text:
        _check_byte_order(table, header.byte_order)
    points = _as_points(np.stack([table["x"], table["y"], table["z"]], axis=1))
    return points, table, lambda i: f"vertex {i}", lambda: _ply_faces(header, data, body_offset, points.shape[0])


def _parse_ply_header(data: bytes) -> tuple[plyfile.PlyData, int]:
    """The header as an (empty) PlyData and the offset of the first data byte."""
    if data[:4] not in (b"ply\n", b"ply\r"):
        raise ParseError(f"not a PLY file: it starts with {data[:8]!r}, not 'ply' and a newline",
                         where="header line 1")
    end = data.find(b"end_header", 0, _MAX_HEADER_BYTES)
    if end < 0:
        raise ParseError("the PLY header has no 'end_header' line (truncated or not a PLY header)",
                         where="header")
    stream = io.BytesIO(data[: end + len(b"end_header") + 2])
    try:
        # plyfile has no public header-only reader; _parse_header is what PlyData.read
        # itself uses, and we need the counts before reading (and allocating) anything.
        header = plyfile.PlyData._parse_header(stream)
    except plyfile.PlyHeaderParseError as exc:
        raise ParseError(_ply_header_message(exc.message), where=f"header line {exc.line}") from exc
    except UnicodeDecodeError as exc:
        raise ParseError("the PLY header is not ASCII text", where="header") from exc
    return header, stream.tell()


def _ply_header_message(message: str) -> str:
    unknown_type = re.match(r"field type '([^']*)' not in", message)
    if unknown_type:
        return (f"unknown PLY property type '{unknown_type.group(1)}' (known: char uchar short ushort "
                "int uint float double and int8 ... float64)")
    return f"invalid PLY header: {message}"


def _check_ply_vertex_properties(vertex: plyfile.PlyElement) -> None:
    props = {p.name: p for p in vertex.properties}
    missing = [c for c in "xyz" if c not in props]
    if missing:
        raise ParseError(f"the PLY vertex element has no {'/'.join(missing)} property "
                         f"(properties: {', '.join(props) or 'none'})", where="header")
    for c in "xyz":
        if isinstance(props[c], plyfile.PlyListProperty):
            raise ParseError(f"the PLY vertex property {c} is a list, not a number", where="header")


def _has_list(element: plyfile.PlyElement) -> bool:
    return any(isinstance(p, plyfile.PlyListProperty) for p in element.properties)


def _check_binary_rows_fit(header: plyfile.PlyData, elements: list, data: bytes, body_offset: int) -> None:
    """Refuse counts the file cannot hold before plyfile reads ``elements`` of a binary PLY: it allocates
    every element's table from the header's count first (a 157-byte file announcing 2·10⁸ faces made it
    allocate 1.6 GB), and a row takes at least its scalars and its lists' counts."""
    order = header.byte_order
    need = 0
    for element in elements:
        row = sum(np.dtype(p.list_dtype(order)[0]).itemsize if isinstance(p, plyfile.PlyListProperty)
                  else np.dtype(order + p.val_dtype).itemsize for p in element.properties)
        need += element.count * row
    available = max(0, len(data) - body_offset)
    if need > available:
        counts = ", ".join(f"{e.count} {e.name}" for e in elements)
        raise ParseError(f"truncated binary PLY: the header announces {counts}, at least {need} bytes, but only "
                         f"{available} bytes follow it", where="header")


def _read_ply_ascii_vertices(header: plyfile.PlyData, vi: int, data: bytes, body_offset: int,
                             max_points: int | None = None) -> np.ndarray:
    """Vertex rows of an ASCII PLY: one line per element row, in element order."""
    vertex = header.elements[vi]
    body = data[body_offset:]
    first_row = sum(e.count for e in header.elements[:vi])
    total_rows = sum(e.count for e in header.elements)
    # Cheap upper bound on the number of lines, so an absurd count fails before splitting.
    max_lines = body.count(b"\n") + body.count(b"\r") + 1
    if first_row + vertex.count > max_lines:
        raise ParseError(
            f"truncated PLY: the header announces {vertex.count} vertices but the file has at most "
            f"{max(0, max_lines - first_row)} vertex lines", where="header")
    # every line is kept below, so a file of more lines than a mesh within the limit takes is refused first
    limit = _line_limit(max_points, MESH_LINES_PER_POINT, "the PLY")
    if limit and max_lines > limit["max_lines"]:
        lines_of_data = max(total_rows, _count_nonblank_lines(body))
        if lines_of_data > limit["max_lines"]:
            raise LimitExceeded(limit["limit"](lines_of_data), where="file")
    header_lines = data[:body_offset].count(b"\n")
    lines = body.splitlines()
    rows = [i for i, line in enumerate(lines) if line and not line.isspace()]
    if len(rows) != total_rows:
        raise ParseError(_ascii_count_message(header, vi, len(rows)), where="header")
    vertex_rows = rows[first_row: first_row + vertex.count]
    vertex_lines = [lines[i] for i in vertex_rows]
    if not vertex_lines:
        return np.empty(0, dtype=vertex.dtype())
    line_of = lambda k: header_lines + vertex_rows[k] + 1  # noqa: E731 - tiny closure
    if _has_list(vertex):
        return _read_ply_ascii_with_plyfile(vertex, vertex_lines, line_of)
    try:
        return np.loadtxt(vertex_lines, dtype=vertex.dtype(), comments=None, ndmin=1)
    except ValueError as exc:
        raise _locate_ascii_vertex_error(vertex, vertex_lines, line_of, exc) from exc


def _count_nonblank_lines(body: bytes) -> int:
    """The lines of ``body`` that are not blank, counted a chunk at a time (nothing is kept)."""
    count = 0
    for _, lines in _line_chunks(body):
        count += len(lines) if all(map(bytes.strip, lines)) else sum(1 for line in lines if line.strip())
    return count


def _ascii_count_message(header: plyfile.PlyData, vi: int, n_lines: int) -> str:
    vertex = header.elements[vi]
    counts = ", ".join(f"{e.count} {e.name}" for e in header.elements)
    total = sum(e.count for e in header.elements)
    if n_lines < total:
        if n_lines < sum(e.count for e in header.elements[: vi + 1]):
            return (f"truncated PLY: the header announces {vertex.count} vertices ({counts}: {total} data "
                    f"lines) but the file has only {n_lines} data lines")
        return f"truncated PLY: the header announces {total} data lines ({counts}) but the file has {n_lines}"
    return (f"the PLY has more data than its header announces: {n_lines} data lines for {counts} "
            f"({total} lines); is the vertex count too small?")


def _locate_ascii_vertex_error(vertex, vertex_lines, line_of, exc: Exception) -> ParseError:
    """Find the first bad vertex line by hand (only on the error path) for a precise message."""
    props = vertex.properties
    names = " ".join(p.name for p in props)
    for k, line in enumerate(vertex_lines):
        fields = line.split()
        if len(fields) != len(props):
            return ParseError(f"vertex {k}: expected {len(props)} values ({names}), found {len(fields)}",
                              where=f"line {line_of(k)}")
        for prop, field in zip(props, fields):
            kind = np.dtype(prop.val_dtype).kind
            try:
                float(field) if kind == "f" else int(field)
            except ValueError:
                return ParseError(f"vertex {k}: cannot read {field.decode(errors='replace')!r} as "
                                  f"{prop.val_dtype} for property {prop.name}", where=f"line {line_of(k)}")
    return ParseError(f"malformed PLY vertex data: {_library_text(exc)}", where="vertex data")


def _read_ply_ascii_with_plyfile(vertex, vertex_lines, line_of) -> np.ndarray:
    """Vertex element with list properties: let plyfile parse just those lines."""
    mini = plyfile.PlyData([plyfile.PlyElement(vertex.name, vertex.properties, vertex.count)], text=True)
    blob = (mini.header + "\n").encode("ascii") + b"\n".join(vertex_lines) + b"\n"
    try:
        return plyfile.PlyData.read(io.BytesIO(blob))["vertex"].data
    except plyfile.PlyElementParseError as exc:
        where = f"line {line_of(exc.row)}" if exc.row is not None and exc.row < len(vertex_lines) else "vertex data"
        raise ParseError(f"vertex {exc.row}: {exc.message}", where=where) from exc


def _read_ply_binary_vertices(header: plyfile.PlyData, vi: int, data: bytes, body_offset: int) -> np.ndarray:
    vertex = header.elements[vi]
    order = header.byte_order
    if _has_list(vertex) or any(_has_list(e) for e in header.elements[:vi]):
        return _read_ply_binary_with_plyfile(header, vi, data, body_offset)
    offset = body_offset + sum(e.count * e.dtype(order).itemsize for e in header.elements[:vi])
    dtype = vertex.dtype(order)
    needed = vertex.count * dtype.itemsize
    available = max(0, len(data) - offset)
    if available < needed:
        raise ParseError(
            f"truncated binary PLY: the header announces {vertex.count} vertices ({needed} bytes) but only "
            f"{available} bytes follow (room for {available // dtype.itemsize} vertices)",
            where=f"vertex {available // dtype.itemsize}")
    trailing = available - needed
    if vi == len(header.elements) - 1 and trailing >= dtype.itemsize:
        raise ParseError(
            f"the binary PLY has {trailing} bytes after its last vertex: the header announces "
            f"{vertex.count} vertices but the data hold about {available // dtype.itemsize}",
            where="header")
    return np.frombuffer(data, dtype=dtype, count=vertex.count, offset=offset)


def _read_ply_binary_with_plyfile(header: plyfile.PlyData, vi: int, data: bytes, body_offset: int) -> np.ndarray:
    """Rare layouts (lists before or in the vertex element): plyfile reads row by row."""
    _check_binary_rows_fit(header, header.elements[: vi + 1], data, body_offset)
    prefix = plyfile.PlyData(
        [plyfile.PlyElement(e.name, e.properties, e.count) for e in header.elements[: vi + 1]],
        text=False, byte_order=header.byte_order)
    blob = (prefix.header + "\n").encode("ascii") + data[body_offset:]
    try:
        return plyfile.PlyData.read(io.BytesIO(blob))["vertex"].data
    except plyfile.PlyElementParseError as exc:
        raise ParseError(f"truncated or malformed binary PLY in element {exc.element.name if exc.element else '?'}: "
                         f"{exc.message}", where=f"{exc.element.name if exc.element else 'element'} {exc.row}") from exc


def _native(table: np.ndarray) -> np.ndarray:
    """An owned copy in native byte order, types unchanged."""
    return table.astype(table.dtype.newbyteorder("="), copy=True)


def _magnitude_is_plausible(values: np.ndarray) -> bool:
    """Coordinates of one cloud: finite, of sane size, within a few decades of each other.

    Floats read in the wrong byte order take their exponent from a mantissa byte, so
    their magnitudes scatter over dozens of decades or collapse to denormals.
    """
    if not np.isfinite(values).all():
        return False
    mags = np.abs(values[values != 0]).astype(np.float64)
    if mags.size == 0:
        return True
    logs = np.log10(mags)
    q25, q50, q75 = np.percentile(logs, [25, 50, 75])
    return (q75 - q25) < 6 and -20 < q50 < 20


def _check_byte_order(table: np.ndarray, byte_order: str) -> None:
    """ParseError when float vertex data only make sense in the other byte order."""
    # A sample is enough to tell garbage from coordinates.
    xyz = [np.ascontiguousarray(table[c][:10000]) for c in "xyz"]
    if any(col.dtype.kind != "f" for col in xyz) or xyz[0].size == 0:
        return
    declared = np.concatenate(xyz)
    # byteswap() reinterprets the same bytes in the other order: what the file would
    # mean had the header stated the opposite endianness.
    swapped = np.concatenate([col.byteswap() for col in xyz])
    with np.errstate(all="ignore"):
        declared_ok = _magnitude_is_plausible(declared)
        swapped_ok = _magnitude_is_plausible(swapped)
    if not declared_ok and swapped_ok:
        stated = {"<": "binary_little_endian", ">": "binary_big_endian"}.get(byte_order, byte_order)
        raise ParseError(
            f"the vertex data look byte-swapped: the header says {stated} but the coordinates make sense "
            "only in the opposite byte order (wrong 'format' line?)", where="header")


# --------------------------------------------------------------------------- text columns


def _read_text_columns(data: bytes, max_points: int | None):
    lines = _significant_lines(_decode_text(data), **_line_limit(max_points, 1, "the text"))
    if not lines:
        raise ParseError("no data lines (the text is empty or only comments)", where="file")
    first_delimiter = _detect_delimiter(lines[0][1])
    _check_columns(*lines[0], first_delimiter)
    first_fields = _split_fields(lines[0][1], first_delimiter)
    names, header_line = None, None
    if not all(_is_number(f) for f in first_fields[:3]):
        header_line, header_content = lines[0]
        lines = lines[1:]
        if not lines:
            raise ParseError("only a header line, no data rows", where=f"line {header_line}")
    # The data decide the separator; a header may use the same one or its own.
    delimiter = _detect_delimiter(lines[0][1])
    if header_line is not None:  # (else lines[0] is the line checked above)
        _check_columns(*lines[0], delimiter)
        if not all(_is_number(f) for f in _split_fields(lines[0][1], delimiter)[:3]):  # two lines of words
            raise ParseError(f"neither line {header_line} nor line {lines[0][0]} starts with three numbers: "
                             "the text is no table of x y z columns", where=f"line {lines[0][0]}")
        names = _split_fields(header_content, delimiter)
        if len(names) == 1:
            names = first_fields
    n_columns = len(_split_fields(lines[0][1], delimiter))
    if n_columns < 3:
        raise ParseError(f"need at least 3 numeric columns (x y z), found {n_columns}", where=f"line {lines[0][0]}")
    if names is not None and len(names) != n_columns:
        raise ParseError(f"the header line has {len(names)} name{'' if len(names) == 1 else 's'} but the data "
                         f"have {n_columns} columns",
                         where=f"line {header_line}")
    _check_count(len(lines), max_points, where="file")
    contents = [_strip_trailing_delimiter(c, delimiter) for _, c in lines]
    try:
        table = np.loadtxt(contents, dtype=np.float64, delimiter=delimiter, comments=None, ndmin=2)
    except ValueError as exc:
        raise _locate_text_error(lines, contents, delimiter, n_columns, exc) from exc
    if table.shape[1] != n_columns:  # pragma: no cover - loadtxt enforces equal columns
        raise ParseError(f"inconsistent column count {table.shape[1]} vs {n_columns}", where="file")
    line_numbers = np.array([n for n, _ in lines])
    points = _as_points(table[:, :3])
    properties = _columns_as_properties(table, names) if n_columns > 3 else None
    return points, properties, lambda i: f"line {line_numbers[i]}"


def _detect_delimiter(line: str) -> str | None:
    """';' or ',' when the line has them, else None (any whitespace, tabs included)."""
    for delimiter in (";", ","):
        if delimiter in line:
            return delimiter
    return None


def _strip_trailing_delimiter(content: str, delimiter: str | None) -> str:
    # Some exporters end every row with the separator; that is not an empty column.
    return content.rstrip().rstrip(delimiter) if delimiter else content


def _check_columns(number: int, content: str, delimiter: str | None) -> None:
    """Refuse a line of more than :data:`MAX_TEXT_COLUMNS` fields before it is split (a field a string:
    a line of 10⁷ numbers would cost half a gigabyte to split), naming how many it has."""
    if delimiter:
        n_columns = _strip_trailing_delimiter(content, delimiter).count(delimiter) + 1
    elif len(content.split(None, MAX_TEXT_COLUMNS)) <= MAX_TEXT_COLUMNS:  # at most MAX + 1 strings
        return
    else:
        n_columns = sum(1 for _ in re.finditer(r"\S+", content))  # counted, not kept
    # each column is a property of every point (and a field of the labelled PLY)
    if n_columns > MAX_TEXT_COLUMNS:
        raise ParseError(f"the data have {n_columns} columns; at most {MAX_TEXT_COLUMNS} are read (x y z and "
                         "the points' properties)", where=f"line {number}")


def _split_fields(content: str, delimiter: str | None) -> list[str]:
    content = _strip_trailing_delimiter(content, delimiter)
    return [f.strip() for f in content.split(delimiter)] if delimiter else content.split()


def _is_number(field: str) -> bool:
    try:
        float(field)
    except ValueError:
        return False
    return True


def _locate_text_error(lines, contents, delimiter, n_columns, exc: Exception) -> ParseError:
    for (number, _), content in zip(lines, contents):
        fields = _split_fields(content, delimiter)
        if len(fields) != n_columns:
            return ParseError(f"expected {n_columns} columns like the first data row, found {len(fields)}",
                              where=f"line {number}")
        for column, field in enumerate(fields):
            if not _is_number(field):
                return ParseError(f"cannot read {field!r} as a number (column {column + 1})", where=f"line {number}")
    return ParseError(f"malformed numeric columns: {_library_text(exc)}", where="file")


def _property_names(names: list[str] | None, n_columns: int) -> list[str]:
    """x, y, z, then header names made PLY-safe and unique (or col3, col4, ...)."""
    out = ["x", "y", "z"]
    taken = set(out)
    for column in range(3, n_columns):
        raw = names[column] if names else ""
        name = re.sub(r"[^A-Za-z0-9_]", "_", raw.strip()) or f"col{column}"
        base, suffix = name, 1
        while name in taken:
            suffix += 1
            name = f"{base}_{suffix}"
        out.append(name)
        taken.add(name)
    return out


def _structured(columns: dict[str, np.ndarray], rows: int) -> np.ndarray:
    """One structured array of ``rows`` rows from named columns, each field of its column's dtype."""
    out = np.empty(rows, dtype=[(name, values.dtype) for name, values in columns.items()])
    for name, values in columns.items():
        out[name] = values
    return out


def _columns_as_properties(table: np.ndarray, names: list[str] | None) -> np.ndarray:
    fields = _property_names(names, table.shape[1])
    return _structured({name: table[:, column] for column, name in enumerate(fields)}, table.shape[0])


def _free_name(name: str, taken) -> str:
    """``name``, with ``_`` appended until it is none of ``taken``."""
    while name in taken:
        name += "_"
    return name


# --------------------------------------------------------------------------- OFF


def _read_off(data: bytes, max_points: int | None):
    """The vertex lines, and (deferred) the face lines' triangles."""
    counts_line, n_vertices, n_faces, rest = _off_layout(data, max_points)
    _check_count(n_vertices, max_points, where=f"line {counts_line}")
    if len(rest) < n_vertices:
        raise ParseError(f"truncated OFF: the header announces {n_vertices} vertices but only {len(rest)} "
                         "vertex lines follow", where=f"line {counts_line}")
    vertex_lines = rest[:n_vertices]
    contents = [c for _, c in vertex_lines]
    if not contents:  # "0 0 0": nothing for loadtxt to read (it would only warn); refused below as no points
        return _as_points(np.empty((0, 3))), None, lambda i: f"line {counts_line}", None
    try:
        table = np.loadtxt(contents, dtype=np.float64, usecols=(0, 1, 2), comments=None, ndmin=2)
    except ValueError as exc:
        raise _locate_vertex_error(vertex_lines, exc, "OFF") from exc
    line_numbers = np.array([n for n, _ in vertex_lines])
    return (_as_points(table), None, lambda i: f"line {line_numbers[i]}",
            lambda: _off_faces(rest[n_vertices:], n_vertices, n_faces))


def _off_layout(data: bytes, max_points: int | None = None) -> tuple[int, int, int, _Lines]:
    """(line of the counts, nV, nF, the significant lines after the counts) of an OFF file."""
    lines = _significant_lines(_decode_text(data), **_line_limit(max_points, MESH_LINES_PER_POINT, "the OFF file"))
    if not lines:
        raise ParseError("no data lines in the OFF file", where="file")
    number, content = lines[0]
    tokens = content.split()
    keyword = _OFF_KEYWORD.match(tokens[0])
    if not keyword:
        raise ParseError(f"expected the keyword OFF (or COFF, NOFF, ...), found {tokens[0][:20]!r}",
                         where=f"line {number}")
    if keyword.group(4) or keyword.group(5):
        raise UnsupportedFormat(f"{tokens[0]} (4-D or n-D OFF) is not supported", where=f"line {number}")
    # Counts usually have their own line, but "OFF 8 6 12" on one line is seen too.
    rest = lines[1:]
    if len(tokens) > 1:
        counts_tokens, counts_line = tokens[1:], number
    elif rest:
        counts_line, counts_content = rest[0]
        counts_tokens, rest = counts_content.split(), rest[1:]
    else:
        raise ParseError("the OFF file ends after its keyword (no counts line)", where=f"line {number}")
    n_vertices, n_faces = _off_counts(counts_tokens, counts_line)
    return counts_line, n_vertices, n_faces, rest


def _off_counts(tokens: list[str], line: int) -> tuple[int, int]:
    """nV and nF; a third number (edges, often 3·nF/2 rather than 0) is ignored."""
    if len(tokens) < 2:
        raise ParseError(f"expected 'nV nF [nE]' counts, found {' '.join(tokens)!r}", where=f"line {line}")
    try:
        n_vertices, n_faces = int(tokens[0]), int(tokens[1])
    except ValueError as exc:
        raise ParseError(f"expected integer counts 'nV nF [nE]', found {' '.join(tokens[:3])!r}",
                         where=f"line {line}") from exc
    if n_vertices < 0 or n_faces < 0:
        raise ParseError(f"negative counts {n_vertices} {n_faces}", where=f"line {line}")
    return n_vertices, n_faces


def _locate_vertex_error(vertex_lines, exc: Exception, fmt: str, form: str = "x y z") -> ParseError:
    """The first vertex line (number, content after any keyword) of a mesh file that fails to parse."""
    for k, (number, content) in enumerate(vertex_lines):
        fields = content.split()
        if len(fields) < 3:
            return ParseError(f"vertex {k}: expected {form}, found {len(fields)} values", where=f"line {number}")
        for field in fields[:3]:
            if not _is_number(field):
                return ParseError(f"vertex {k}: cannot read {field!r} as a number", where=f"line {number}")
    return ParseError(f"malformed {fmt} vertex data: {_library_text(exc)}", where="file")


# --------------------------------------------------------------------------- NPY


def _read_npy(data: bytes, max_points: int | None):
    stream = io.BytesIO(data)
    shape, dtype, header_end = _npy_header(stream)
    if dtype.hasobject:
        raise UnsupportedFormat("NPY object arrays are not supported (they need pickle)", where="header")
    structured = dtype.names is not None
    if structured:
        if len(shape) != 1 or not {"x", "y", "z"} <= set(dtype.names):
            raise ParseError(f"a structured NPY array must be 1-D with fields x, y, z; got shape {shape} "
                             f"and fields {dtype.names}", where="header")
    elif len(shape) != 2 or shape[1] < 3:
        raise ParseError(f"the NPY array must have shape (N, 3) or (N, >=3), not {shape}", where="header")
    elif dtype.kind not in "fiu":
        raise ParseError(f"the NPY array must hold floats or integers, not {dtype}", where="header")
    _check_count(int(shape[0]), max_points, where="header")
    needed = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if len(data) - header_end < needed:
        raise ParseError(f"truncated NPY: shape {shape} needs {needed} bytes, only {len(data) - header_end} follow",
                         where="data")
    stream.seek(0)
    array = np.load(stream, allow_pickle=False)
    if structured:
        points = _as_points(np.stack([array[c] for c in "xyz"], axis=1))
        return points, _native(array), lambda i: f"row {i}"
    points = _as_points(array[:, :3])
    properties = _columns_as_properties(array, None) if array.shape[1] > 3 else None
    return points, properties, lambda i: f"row {i}"


def _npy_header(stream: io.BytesIO) -> tuple[tuple[int, ...], np.dtype, int]:
    """Shape, dtype and data offset from the NPY header, without reading the data."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(stream)
        if version == (1, 0):
            shape, _, dtype = fmt.read_array_header_1_0(stream)
        elif version == (2, 0):
            shape, _, dtype = fmt.read_array_header_2_0(stream)
        else:
            raise UnsupportedFormat(f"NPY format version {version} is not supported", where="header")
    except VolsegError:
        raise
    except Exception as exc:
        raise ParseError(f"invalid NPY header: {_library_text(exc)}", where="header") from exc
    return tuple(int(v) for v in shape), dtype, stream.tell()


# --------------------------------------------------------------------------- OBJ


def _read_obj(data: bytes, max_points: int | None):
    """The ``v x y z [w | r g b]`` lines of a Wavefront OBJ, in file order; the rest is ignored."""
    lines = _significant_lines(_decode_text(data), **_line_limit(max_points, MESH_LINES_PER_POINT, "the OBJ"))
    # counted before they are kept: a file of more vertices is refused before it costs their memory
    _check_count(sum(1 for content in lines.contents if content.split(None, 1)[0] == "v"), max_points, where="file")
    # (line number, what follows the "v") of every vertex statement
    vertex_lines = [(number, words[1] if len(words) > 1 else "")
                    for number, content in lines for words in [content.split(None, 1)] if words[0] == "v"]
    if not vertex_lines:  # refused by read_cloud as no points
        return _as_points(np.empty((0, 3))), None, lambda i: "file", None
    try:
        if any(not rest.strip() for _, rest in vertex_lines):
            # a bare "v": loadtxt would skip it as a blank row, and every later row's line number be one off
            raise ValueError("a vertex line without coordinates")
        table = np.loadtxt([rest for _, rest in vertex_lines], dtype=np.float64, usecols=(0, 1, 2), comments=None,
                           ndmin=2)
    except ValueError as exc:
        raise _locate_vertex_error(vertex_lines, exc, "OBJ", "'v x y z'") from exc
    line_numbers = np.array([number for number, _ in vertex_lines])
    return _as_points(table), None, lambda i: f"line {line_numbers[i]}", lambda: _obj_faces(lines, len(vertex_lines))


# --------------------------------------------------------------------------- STL

# One triangle of a binary STL: normal, three corners, attribute byte count (50 bytes).
_STL_TRIANGLE = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attribute", "<u2")])
_STL_HEADER_BYTES = 84


def _stl_triangle_count(data: bytes) -> int | None:
    """The uint32 after a binary STL's 80-byte header, or None for a file shorter than that."""
    if len(data) < _STL_HEADER_BYTES:
        return None
    return int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])


def _is_binary_stl(data: bytes) -> bool:
    """80-byte header, uint32 triangle count, 50 bytes per triangle: the size says it all."""
    count = _stl_triangle_count(data)
    return count is not None and len(data) == _STL_HEADER_BYTES + count * _STL_TRIANGLE.itemsize


def _read_stl(data: bytes, max_points: int | None):
    """The distinct corners of an STL's triangles, in the order they first appear, and
    (deferred) the triangles as indices of them."""
    corners, corner_where = _stl_corners(data)
    first, position = _first_appearances(corners)
    _check_count(first.size, max_points, where="file")
    points = _as_points(corners[first])
    return (points, None, lambda i: corner_where(int(first[i])),
            lambda: position.reshape(-1, 3) if position.size else None)


def _stl_corners(data: bytes) -> tuple[np.ndarray, RowWhere]:
    """Every triangle's three corners, (3 F, 3), and where corner k is in the file."""
    if _is_binary_stl(data):
        triangles = np.frombuffer(data, dtype=_STL_TRIANGLE, count=_stl_triangle_count(data),
                                  offset=_STL_HEADER_BYTES)
        return triangles["corners"].reshape(-1, 3), lambda k: f"triangle {k // 3}"
    if data.lstrip()[:5].lower() == b"solid" and b"\x00" not in data[:_SNIFF_BYTES]:
        corners, corner_lines = _stl_ascii_corners(data)
        return corners, lambda k: f"line {corner_lines[k]}"
    size, announced = len(data), _stl_triangle_count(data)
    detail = (f"its header announces {announced} triangles "
              f"({_STL_HEADER_BYTES + _STL_TRIANGLE.itemsize * announced} bytes) but the file has {size} bytes"
              if announced is not None else f"the file has only {size} bytes")
    raise ParseError(f"not an STL: an ASCII STL starts with 'solid', and as a binary STL {detail} "
                     "(truncated?)", where="header")


def _stl_ascii_corners(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Corners of an ASCII STL (its ``vertex x y z`` lines) and their line numbers."""
    lines = _decode_text(data).splitlines()
    corner_lines = [(number, line) for number, line in enumerate(lines, start=1)
                    if line.lstrip()[:6].lower() == "vertex"]
    if len(corner_lines) % 3:
        raise ParseError(f"the ASCII STL has {len(corner_lines)} vertex lines, not three per facet",
                         where=f"line {corner_lines[-1][0]}")
    contents = [(line.split(None, 1) + [""])[1] for _, line in corner_lines]  # what follows "vertex"
    if not contents:
        return np.empty((0, 3)), np.empty(0, dtype=int)
    try:
        corners = np.loadtxt(contents, dtype=np.float64, comments=None, ndmin=2)
    except ValueError as exc:
        for number, content in zip((n for n, _ in corner_lines), contents):
            fields = content.split()
            if len(fields) != 3 or not all(_is_number(f) for f in fields):
                raise ParseError(f"expected 'vertex x y z', found {content.strip()[:60]!r}",
                                 where=f"line {number}") from exc
        raise ParseError(f"malformed ASCII STL vertex data: {_library_text(exc)}", where="file") from exc
    if corners.shape[1] != 3:
        raise ParseError(f"expected 'vertex x y z', found {corners.shape[1]} values",
                         where=f"line {corner_lines[0][0]}")
    return corners, np.array([number for number, _ in corner_lines])


def _first_appearances(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the first corner of every distinct position, in the order of those indices,
    and for every corner the position of its point among them."""
    if corners.shape[0] == 0:
        return np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
    # -0.0 and 0.0 are one position; the bytes of the rows tell the rest apart exactly.
    rows = np.ascontiguousarray(corners + 0.0)
    keys = rows.view(np.dtype((np.void, rows.dtype.itemsize * 3))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return first[order], rank[inverse.ravel()]


# --------------------------------------------------------------------------- PCD


def _read_pcd(data: bytes, max_points: int | None):
    """PCL's PCD: the header and the sizes checked here, the data decoded by pypcd4."""
    import pypcd4  # imported here: only PCD input needs it
    from pydantic import ValidationError

    header_lines, body_offset = _pcd_header(data)
    try:
        metadata = pypcd4.MetaData.parse_header(header_lines)
    except (ValidationError, ValueError, TypeError) as exc:
        raise ParseError(f"invalid PCD header: {_first_line(exc)}", where="header") from exc
    fields = list(metadata.fields)
    lengths = {key: len(getattr(metadata, key)) for key in ("size", "type", "count")}
    if any(length != len(fields) for length in lengths.values()):
        raise ParseError(f"invalid PCD header: {len(fields)} FIELDS but "
                         + ", ".join(f"{n} {key.upper()}" for key, n in lengths.items()), where="header")
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise ParseError(f"the PCD has no {'/'.join(missing)} field (fields: {' '.join(fields)})", where="header")
    _check_count(metadata.points, max_points, where="header")
    dtype = metadata.build_dtype()
    needed = metadata.points * dtype.itemsize
    body = data[body_offset:]
    encoding = str(getattr(metadata.data, "value", metadata.data))
    if encoding == "binary" and len(body) < needed:
        raise ParseError(
            f"truncated binary PCD: the header announces {metadata.points} points ({needed} bytes) but only "
            f"{len(body)} bytes follow (room for {len(body) // dtype.itemsize} points)",
            where=f"point {len(body) // dtype.itemsize}")
    if encoding == "binary_compressed":
        _check_pcd_compressed_sizes(body, needed, metadata.points)
    try:
        table = pypcd4.PointCloud.from_fileobj(io.BytesIO(data)).pc_data
    except ValueError as exc:
        if encoding == "ascii":
            raise _locate_pcd_ascii_error(data, body_offset, dtype, exc) from exc
        raise
    if table.shape[0] != metadata.points:
        raise ParseError(f"the PCD header announces {metadata.points} points but the data hold {table.shape[0]}",
                         where="header")
    table = _native(np.asarray(table))
    points = _as_points(np.stack([table["x"], table["y"], table["z"]], axis=1))
    return points, _scalar_fields(table), lambda i: f"point {i}"


def _pcd_header(data: bytes) -> tuple[list[str], int]:
    """The header lines (comments dropped) up to and including DATA, and the offset after them."""
    lines, offset = [], 0
    while offset < min(len(data), _MAX_HEADER_BYTES):
        end = data.find(b"\n", offset)
        end = len(data) if end < 0 else end + 1
        try:
            line = data[offset:end].decode("ascii").strip()
        except UnicodeDecodeError as exc:
            raise ParseError("the PCD header is not ASCII text", where=f"header line {len(lines) + 1}") from exc
        offset = end
        if not line or line.startswith("#"):
            continue
        lines.append(line)
        if line.split()[0] == "DATA":
            return lines, offset
    raise ParseError("the PCD header has no DATA line (truncated or not a PCD header)", where="header")


def _check_pcd_compressed_sizes(body: bytes, needed: int, points: int) -> None:
    """binary_compressed: the sizes in front of the LZF block must fit, before decompressing."""
    if len(body) < 8:
        raise ParseError("truncated compressed PCD: no block sizes after the header", where="data")
    compressed, uncompressed = (int(v) for v in np.frombuffer(body, dtype="<u4", count=2))
    if uncompressed != needed:
        raise ParseError(f"the compressed PCD block unpacks to {uncompressed} bytes, but {points} points of its "
                         f"fields need {needed}", where="data")
    if compressed > len(body) - 8:
        raise ParseError(f"truncated compressed PCD: the block has {compressed} bytes, only {len(body) - 8} follow",
                         where="data")


def _locate_pcd_ascii_error(data: bytes, body_offset: int, dtype: np.dtype, exc: Exception) -> ParseError:
    header_lines = data[:body_offset].count(b"\n")
    values = sum(int(np.prod(dtype[name].shape, dtype=np.int64)) for name in dtype.names)
    for number, line in enumerate(data[body_offset:].decode("ascii", errors="replace").splitlines(),
                                  start=header_lines + 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != values:
            return ParseError(f"expected {values} values per point, found {len(fields)}", where=f"line {number}")
        for field in fields:
            if not _is_number(field):
                return ParseError(f"cannot read {field!r} as a number", where=f"line {number}")
    return ParseError(f"malformed PCD ASCII data: {_library_text(exc)}", where="data")


def _scalar_fields(table: np.ndarray) -> np.ndarray:
    """The fields of one value each (PCD's padding '_' fields and histograms left out)."""
    return _structured({n: table[n] for n in table.dtype.names
                        if table.dtype[n].shape == () and re.fullmatch(r"[A-Za-z_]\w*", n)}, table.shape[0])


def _library_text(exc: Exception) -> str:
    """A library exception's text for a message, without the memory addresses some put in it
    (numpy's literal_eval errors: ``<ast.Dict object at 0x7f…>``), so that the same input gets
    the same message every time."""
    return _OBJECT_ADDRESS.sub(" object", str(exc))


_OBJECT_ADDRESS = re.compile(r" object at 0x[0-9a-fA-F]+")


def _first_line(exc: Exception) -> str:
    text = _library_text(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


# --------------------------------------------------------------------------- LAS / LAZ

# The public header's point data format byte; its two high bits mark LAZ-compressed points.
_LAS_POINT_FORMAT_OFFSET = 104


def _las_is_compressed(data: bytes) -> bool:
    return len(data) > _LAS_POINT_FORMAT_OFFSET and bool(data[_LAS_POINT_FORMAT_OFFSET] & 0xC0)


# Fixed sizes of the LAS specification (1.0 to 1.4): the smallest public header, a VLR's header
# and an extended VLR's header, all in bytes.
_LAS_MIN_HEADER_BYTES = 227
_LAS_VLR_HEADER_BYTES = 54
_LAS_EVLR_HEADER_BYTES = 60


def _check_las_layout(data: bytes) -> None:
    """The header's sizes and record counts must fit in the file before laspy loops over them.

    laspy reads as many (extended) variable-length records as the header claims, each one an
    object even when the stream is exhausted; a damaged count of 4 billion would take minutes and
    all the memory, so the counts are bounded here by the bytes that could hold them.
    """
    if len(data) < _LAS_MIN_HEADER_BYTES:
        raise ParseError(f"truncated LAS: {len(data)} bytes, less than the {_LAS_MIN_HEADER_BYTES}-byte header",
                         where="header")
    header_size, point_offset, vlr_count = (int(v) for v in (
        np.frombuffer(data, "<u2", 1, 94)[0], np.frombuffer(data, "<u4", 1, 96)[0],
        np.frombuffer(data, "<u4", 1, 100)[0]))
    if not _LAS_MIN_HEADER_BYTES <= header_size <= min(point_offset, len(data)):
        raise ParseError(f"invalid LAS header: header size {header_size}, point data at byte {point_offset}, "
                         f"file of {len(data)} bytes", where="header")
    room = point_offset - header_size
    if vlr_count * _LAS_VLR_HEADER_BYTES > room:
        raise ParseError(f"invalid LAS header: {vlr_count} variable-length records cannot fit in the {room} bytes "
                         "before the point data", where="header")
    minor = data[25]
    if minor >= 4 and len(data) >= 255:
        evlr_start = int(np.frombuffer(data, "<u8", 1, 243)[0])
        evlr_count = int(np.frombuffer(data, "<u4", 1, 251)[0])
        if evlr_count and evlr_count * _LAS_EVLR_HEADER_BYTES > max(0, len(data) - evlr_start):
            raise ParseError(f"invalid LAS header: {evlr_count} extended variable-length records cannot fit after "
                             f"byte {evlr_start} of a file of {len(data)} bytes", where="header")


def _read_las(data: bytes, max_points: int | None):
    """ASPRS LAS and LAZ by laspy: the header's count and the data size checked first.

    LAZ is decompressed in a child process (:mod:`volseg._decoder_child`), then read as LAS.
    """
    import laspy  # imported here: only LAS/LAZ input needs it

    from ._decoder_child import decode_in_child

    header = _las_header(laspy, data)
    count = int(header.point_count)
    _check_count(count, max_points, where="header")
    if header.are_points_compressed:
        data = decode_in_child("laz", data, memory_bytes=4 * _las_bytes_needed(header, count) + 2 * len(data),
                               timeout=_CHILD_TIMEOUT_S + count * _CHILD_S_PER_POINT)
        header = _las_header(laspy, data)
        if header.are_points_compressed or int(header.point_count) != count:
            raise ParseError("the decompressed LAZ does not match its header", where="file")
    needed = _las_bytes_needed(header, count)
    if len(data) < needed:
        room = max(0, len(data) - int(header.offset_to_point_data)) // int(header.point_format.size)
        raise ParseError(f"truncated LAS: the header announces {count} points ({needed} bytes in all) "
                         f"but the file has {len(data)} bytes (room for {room} points)", where=f"point {room}")
    try:
        with laspy.open(io.BytesIO(data)) as reader:
            las = reader.read()
    except laspy.errors.LaspyException as exc:
        raise ParseError(f"could not read the input as LAS: {_first_line(exc)}", where="file") from exc
    points = _as_points(np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1))
    return points, _las_dimensions(las, points), lambda i: f"point {i}"


# Time a decoder child may take: a fixed allowance for starting Python, and the decoders' pace
# (LAZ about 1.5 M points/s, E57 faster) with room to spare.
_CHILD_TIMEOUT_S = 60.0
_CHILD_S_PER_POINT = 2e-5


def _las_bytes_needed(header, count: int) -> int:
    """Size of an uncompressed LAS file of ``count`` points: up to the point data, then the records."""
    return int(header.offset_to_point_data) + count * int(header.point_format.size)


def _las_header(laspy, data: bytes):
    """The public header and VLRs of a LAS/LAZ file, read by laspy once their sizes are known to fit."""
    _check_las_layout(data)
    try:
        return laspy.LasHeader.read_from(io.BytesIO(data))
    except laspy.errors.LaspyException as exc:
        raise ParseError(f"invalid LAS header: {_first_line(exc)}", where="header") from exc


def _las_dimensions(las, points: np.ndarray) -> np.ndarray:
    """x, y, z as read (scaled), then every other dimension under a PLY-safe name."""
    columns = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
    for name in las.point_format.dimension_names:
        if name in ("X", "Y", "Z"):
            continue
        values = np.asarray(las[name])
        if values.ndim != 1:
            continue  # an extra-bytes array dimension
        safe = _free_name(re.sub(r"\W", "_", name) or "dimension", columns)
        columns[safe] = values.astype(np.uint8) if values.dtype == bool else values
    return _structured(columns, points.shape[0])


# --------------------------------------------------------------------------- PTS / PTX (Leica)

# The columns of a Leica PTS or PTX row after x y z, by how many there are.
_LEICA_COLUMNS = {3: (), 4: ("intensity",), 6: ("red", "green", "blue"), 7: ("intensity", "red", "green", "blue")}


def _count_line(content: str, number: int, what: str) -> int:
    """The one non-negative integer of a count line, or a ParseError naming the line."""
    fields = content.split()
    if len(fields) != 1 or not fields[0].isdigit():
        raise ParseError(f"expected {what} (one whole number), found {content.strip()[:60]!r}", where=f"line {number}")
    return int(fields[0])


def _leica_table(rows: _Lines, fmt: str) -> np.ndarray:
    """The rows' numbers, one row per line, all with the same 3, 4, 6 or 7 columns."""
    if not rows:
        return np.empty((0, 3))
    try:
        table = np.loadtxt(rows.contents, dtype=np.float64, comments=None, ndmin=2)
    except ValueError as exc:
        raise _locate_vertex_error(rows, exc, fmt, "x y z [intensity] [r g b]") from exc
    if table.shape[1] not in _LEICA_COLUMNS:
        raise ParseError(f"a {fmt} row has x y z, then an intensity and/or r g b: 3, 4, 6 or 7 values, "
                         f"found {table.shape[1]}", where=f"line {rows[0][0]}")
    return table


def _leica_properties(table: np.ndarray, scan: np.ndarray | None = None) -> np.ndarray | None:
    """x, y, z, the row's intensity (float32) and colours (bytes where they are, as usual, whole
    numbers 0–255; floats otherwise, as some writers give 0–1), and the scan index of a PTX."""
    names = _LEICA_COLUMNS[table.shape[1]]
    if not names and scan is None:
        return None
    columns = {"x": table[:, 0], "y": table[:, 1], "z": table[:, 2]}
    for column, name in enumerate(names, start=3):
        values = table[:, column]
        is_byte = name != "intensity" and bool(np.all((values >= 0) & (values <= 255) & (values == np.round(values))))
        columns[name] = values.astype(np.uint8 if is_byte else np.float32)
    if scan is not None:
        columns["scan"] = scan.astype(np.uint16)
    return _structured(columns, table.shape[0])


def _read_pts(data: bytes, max_points: int | None):
    """Leica PTS: blocks of a point count line and that many ``x y z [intensity] [r g b]`` rows.

    A file without the count line (some tools write the rows alone) is read as columns.
    """
    lines = _significant_lines(_decode_text(data), **_line_limit(max_points, 2, "the PTS"))  # a count line a point at most
    if lines and len(lines[0][1].split()) != 1:
        return _read_text_columns(data, max_points)
    rows, k, total = _Lines(array("q"), []), 0, 0
    while k < len(lines):
        number, content = lines[k]
        count = _count_line(content, number, "a PTS block's point count")
        total += count
        _check_count(total, max_points, where=f"line {number}")
        block = lines[k + 1:k + 1 + count]
        if len(block) < count:
            raise ParseError(f"truncated PTS: the block at line {number} announces {count} points but "
                             f"{len(block)} rows follow", where=f"line {number}")
        rows.extend(block)
        k += 1 + count
    table = _leica_table(rows, "PTS")
    line_numbers = np.asarray(rows.numbers)
    return _as_points(table[:, :3]), _leica_properties(table), lambda i: f"line {line_numbers[i]}"


# A PTX scan's header: columns, rows, the scanner's position and axes (4 lines of 3 numbers),
# and the 4×4 matrix that takes the scan into the common frame (4 lines of 4).
_PTX_HEADER_LINES = 10


def _read_ptx(data: bytes, max_points: int | None):
    """Leica PTX: scans of a 10-line header and columns × rows ``x y z intensity [r g b]`` rows.

    Each scan's points are taken into the common frame by its matrix (row vectors, the
    translation in the last row: p' = p R + t); the grid's missing points, written as
    ``0 0 0``, are left out.
    """
    lines = _significant_lines(_decode_text(data), **_line_limit(max_points, 1 + _PTX_HEADER_LINES, "the PTX"))
    rows, transforms, sizes, k, total = _Lines(array("q"), []), [], [], 0, 0
    while k < len(lines):
        header = lines[k:k + _PTX_HEADER_LINES]
        if len(header) < _PTX_HEADER_LINES:
            raise ParseError(f"truncated PTX: a scan header has {_PTX_HEADER_LINES} lines, {len(header)} follow",
                             where=f"line {header[0][0]}")
        columns = _count_line(header[0][1], header[0][0], "a PTX scan's number of columns")
        grid_rows = _count_line(header[1][1], header[1][0], "a PTX scan's number of rows")
        count = columns * grid_rows
        total += count
        _check_count(total, max_points, where=f"line {header[0][0]}")
        matrix = _ptx_matrix(header[6:10])
        block = lines[k + _PTX_HEADER_LINES:k + _PTX_HEADER_LINES + count]
        if len(block) < count:
            raise ParseError(f"truncated PTX: the scan at line {header[0][0]} has {columns} × {grid_rows} = {count} "
                             f"points but {len(block)} rows follow", where=f"line {header[0][0]}")
        rows.extend(block)
        transforms.append(matrix)
        sizes.append(count)
        k += _PTX_HEADER_LINES + count
    table = _leica_table(rows, "PTX")
    scan = np.repeat(np.arange(len(sizes), dtype=np.uint16), sizes)
    # the scan's own frame, then the common one; 0 0 0 marks a grid cell the scanner did not see
    present = np.any(table[:, :3] != 0, axis=1)
    ends = np.cumsum(sizes)
    with np.errstate(invalid="ignore", over="ignore"):
        for matrix, start, end in zip(transforms, ends - sizes, ends):
            table[start:end, :3] = table[start:end, :3] @ matrix[:3, :3] + matrix[3, :3]
    table, scan = table[present], scan[present]
    line_numbers = np.asarray(rows.numbers)[present]
    return _as_points(table[:, :3]), _leica_properties(table, scan), lambda i: f"line {line_numbers[i]}"


def _ptx_matrix(lines: _Lines) -> np.ndarray:
    matrix = []
    for number, content in lines:
        fields = content.split()
        if len(fields) != 4 or not all(_is_number(f) for f in fields):
            raise ParseError(f"expected a row of the PTX scan's 4×4 matrix (4 numbers), found "
                             f"{content.strip()[:60]!r}", where=f"line {number}")
        matrix.append([float(f) for f in fields])
    return np.array(matrix)


# --------------------------------------------------------------------------- E57

# ASTM E2807's file signature, the first 8 bytes of every E57 file.
_E57_SIGNATURE = b"ASTM-E57"
# The E57 child's allowance per point announced: its buffers (x, y, z, intensity, colours, row and
# column, state: 40 bytes), the combined table (about as much again) and the NPY copy, with room.
_E57_BYTES_PER_POINT = 160


def _read_e57(data: bytes, max_points: int | None):
    """ASTM E57 by pye57 (libE57Format) in a child process: every scan, in the file's common frame.

    Each scan's pose (rotation and translation) is applied, points the scanner marked invalid are
    left out, and spherical scans are converted; the points come scan after scan, with the fields
    every scan has (``intensity``, ``red green blue``, ``rowIndex columnIndex``) and ``scan``.
    """
    from ._decoder_child import decode_in_child

    if not data.startswith(_E57_SIGNATURE):
        raise ParseError("not an E57 file: it does not start with the signature 'ASTM-E57'", where="header")
    budget = max_points if max_points else max(len(data) // 4, 1)  # no limit: room for a point per 4 bytes
    table_bytes = decode_in_child("e57", data, memory_bytes=_E57_BYTES_PER_POINT * budget + 2 * len(data),
                                  timeout=_CHILD_TIMEOUT_S + budget * _CHILD_S_PER_POINT, max_points=max_points)
    table = np.load(io.BytesIO(table_bytes), allow_pickle=False)
    points = _as_points(np.stack([table["x"], table["y"], table["z"]], axis=1))
    return points, table, lambda i: f"point {i}"


# --------------------------------------------------------------------------- mesh faces


def _ply_faces(header: plyfile.PlyData, data: bytes, body_offset: int, n_vertices: int) -> np.ndarray | None:
    """Triangles of a PLY's ``face`` element (its first list property), or None without one."""
    face = next((e for e in header.elements if e.name == "face"), None)
    if face is None or face.count == 0:
        return None
    lists = [p.name for p in face.properties if isinstance(p, plyfile.PlyListProperty)]
    if not lists:
        raise ParseError("the PLY's face element has no list of vertex indices", where="header")
    name = "vertex_indices" if "vertex_indices" in lists else "vertex_index" if "vertex_index" in lists else lists[0]
    polygons = _ply_polygons(header, data, body_offset, header.elements.index(face))
    if polygons is not None:
        return _checked_faces(polygons, n_vertices, lambda k: f"face {k}")
    if not header.text:  # (an ASCII file's lines were counted against every element's rows already)
        _check_binary_rows_fit(header, header.elements, data, body_offset)
    try:
        ply = plyfile.PlyData.read(io.BytesIO(data))
        polygons = ply["face"].data[name]
    except Exception as exc:  # plyfile's own errors, numpy's on short data
        raise ParseError(f"cannot read the PLY's faces: {_first_line(exc)}", where="face element") from exc
    return _checked_faces([np.asarray(p, dtype=np.int64) for p in polygons], n_vertices,
                          lambda k: f"face {k}")


def _ply_polygons(header: plyfile.PlyData, data: bytes, body_offset: int, fi: int
                  ) -> np.ndarray | tuple[np.ndarray, ...] | None:
    """The fast paths of :func:`_ply_faces`, for a face element of one list property and any scalar
    properties before or after it (a face colour, as MeshLab writes it; plyfile reads lists row by
    row: 1 s for the horse's 97k faces).  Rows that all have the first row's number k ≥ 3 of corners
    (triangles, or quads) are read as one (F, k) array; rows of mixed sizes as (flat indices, sizes),
    in a binary file with the rows they come from (:func:`_ply_binary_mixed`).  None for any other
    layout, or a damaged table: plyfile's path then says what is wrong."""
    face = header.elements[fi]
    lists = [k for k, p in enumerate(face.properties) if isinstance(p, plyfile.PlyListProperty)]
    if len(lists) != 1 or any(_has_list(e) for e in header.elements[:fi]):
        return None
    order = header.byte_order
    before, after = ([np.dtype(order + p.val_dtype) for p in part]
                     for part in (face.properties[:lists[0]], face.properties[lists[0] + 1:]))
    if header.text:
        if any(t.kind == "f" for t in before + after):  # (integer columns only: loadtxt reads them as int64)
            return None
        lines = [line for line in data[body_offset:].splitlines() if line and not line.isspace()]
        first = sum(e.count for e in header.elements[:fi])
        rows = lines[first:first + face.count]
        if len(rows) != face.count:
            return None
        uniform = _ply_ascii_uniform(rows, len(before), len(after))
        return uniform if uniform is not None else _ply_ascii_mixed(rows, len(before), len(after))
    offset = body_offset + sum(e.count * e.dtype(order).itemsize for e in header.elements[:fi])
    count_type, index_type = (np.dtype(t) for t in face.properties[lists[0]].list_dtype(order))
    uniform = _ply_binary_uniform(data, offset, face.count, count_type, index_type, before, after)
    if uniform is not None:
        return uniform
    return _ply_binary_mixed(data, offset, face.count, count_type, index_type,
                             sum(t.itemsize for t in before), sum(t.itemsize for t in after))


def _ply_ascii_uniform(rows: list[bytes], before: int, after: int) -> np.ndarray | None:
    """Rows ``[before scalars] k i1 … ik [after scalars]`` of one k, read at once."""
    try:  # rows of unequal length raise; so do rows that are no integers
        table = np.loadtxt(rows, dtype=np.int64, comments=None, ndmin=2)
    except ValueError:
        return None
    k = table.shape[1] - 1 - before - after
    return table[:, before + 1:before + 1 + k] if k >= 3 and np.all(table[:, before] == k) else None


def _ply_ascii_mixed(rows: list[bytes], before: int, after: int) -> tuple[np.ndarray, np.ndarray] | None:
    indices = array("q")
    sizes = array("q")
    try:
        for row in rows:
            fields = row.split(None, before + MAX_FACE_CORNERS + 1 + after)
            size = int(fields[before])
            if size < 0 or size > MAX_FACE_CORNERS or len(fields) != before + size + 1 + after:
                return None
            indices.extend(map(int, fields[before + 1:before + 1 + size]))
            sizes.append(size)
        return np.array(indices, dtype=np.int64), np.array(sizes, dtype=np.int64)
    except (ValueError, IndexError, OverflowError):
        return None


def _ply_binary_uniform(data: bytes, offset: int, count: int, count_type: np.dtype, index_type: np.dtype,
                        before: list[np.dtype] = (), after: list[np.dtype] = ()) -> np.ndarray | None:
    """Rows of one size k read as one structured array (the scalars beside the list included)."""
    skip = sum(t.itemsize for t in before)
    if len(data) - offset < skip + count_type.itemsize:
        return None
    k = int(np.frombuffer(data, dtype=count_type, count=1, offset=offset + skip)[0])
    if k < 3:
        return None
    dtype = np.dtype([(f"b{j}", t) for j, t in enumerate(before)] + [("n", count_type), ("i", index_type, (k,))]
                     + [(f"a{j}", t) for j, t in enumerate(after)])
    if len(data) - offset < count * dtype.itemsize:
        return None
    table = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    # a polygon of another size puts the rows out of step, and some count is then not k
    return table["i"].astype(np.int64) if np.all(table["n"] == k) else None


def _ply_binary_mixed(data: bytes, offset: int, count: int, count_type: np.dtype, index_type: np.dtype,
                      before: int = 0, after: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Rows of mixed sizes: one step per row to find where the next begins, the indices gathered at once.

    A row's size says where the next row starts, so the rows are found one after the other; where
    :data:`_RUN` rows in a row have one size, the rows after them are checked for it in one array
    operation per probe (doubling), so long runs — a mesh of quads with a few triangles, or a file of
    millions of empty polygons — cost a few operations rather than a step each.  Rows of fewer than
    three corners give no triangle and are not kept, so what is kept is bounded by the bytes the
    rows of three corners take, whatever the count: (flat indices, sizes, row numbers) of the others.
    ``before`` and ``after`` are the bytes of the scalar properties before and after the list in a row."""
    count_size, index_size = count_type.itemsize, index_type.itemsize
    fixed = before + count_size + after  # a row's bytes besides its indices
    if count * fixed > len(data) - offset:  # a count the file cannot hold: nothing to allocate for it
        return None
    byteorder = "big" if count_type.byteorder == ">" else "little"
    signed = count_type.kind == "i"
    capacity = min(count, (len(data) - offset) // (fixed + 3 * index_size))
    starts = np.empty(capacity, dtype=np.int64)
    sizes = np.empty(capacity, dtype=np.int64)
    rows = np.empty(capacity, dtype=np.int64)
    at, end, row, kept, run, previous = offset, len(data), 0, 0, 0, -1
    while row < count:
        if at + before + count_size > end:
            return None
        size = data[at + before] if count_size == 1 and not signed else int.from_bytes(
            data[at + before:at + before + count_size], byteorder, signed=signed)
        if size < 0:
            return None
        step = fixed + size * index_size
        run = run + 1 if size == previous else 1
        previous = size
        if size >= 3:
            if kept == capacity:  # a row beyond the data: damaged
                return None
            starts[kept], sizes[kept], rows[kept] = at + before + count_size, size, row
            kept += 1
        at += step
        row += 1
        probe = 64
        while run >= _RUN and row < count:  # the rows from `at` on, `step` bytes apart, while they keep `size`
            n = min(probe, count - row, (end - at - before - count_size) // step + 1)
            if n <= 0:
                break
            counts = np.ndarray((n,), dtype=count_type, buffer=data, offset=at + before, strides=(step,))
            other = np.flatnonzero(counts != size)
            same = int(other[0]) if other.size else n
            if size >= 3:
                if kept + same > capacity:
                    return None
                starts[kept:kept + same] = at + before + count_size + step * np.arange(same)
                sizes[kept:kept + same] = size
                rows[kept:kept + same] = row + np.arange(same)
                kept += same
            at += same * step
            row += same
            if same < n:
                break
            probe *= 2
    if at > end:
        return None
    starts, sizes, rows = starts[:kept], sizes[:kept], rows[:kept]
    # every index's first byte, then its bytes side by side, read as the index type
    first_byte = np.repeat(starts, sizes) + index_size * ranks_in_groups(sizes)
    raw = np.frombuffer(data, dtype=np.uint8)[first_byte[:, None] + np.arange(index_size)]
    return np.ascontiguousarray(raw).view(index_type).reshape(-1).astype(np.int64), sizes, rows


#: Rows of one size in a row after which :func:`_ply_binary_mixed` checks the following ones at once.
_RUN = 8


def _off_faces(after_vertices: _Lines, n_vertices: int, n_faces: int) -> np.ndarray | None:
    """Triangles of an OFF's face lines ``n i1 … in [colour]`` (the significant lines after the
    vertex lines); a short face list is read as far as it goes."""
    face_lines = after_vertices[:n_faces]
    if len(face_lines) < n_faces:
        log.warning("OFF announces %d faces but has only %d face lines; the ones there are used",
                    n_faces, len(face_lines))
    if not face_lines:
        return None
    lines = face_lines.numbers
    try:  # the fast path: every face "k i1 … ik" with the first one's k ≥ 3 (any colour after it left out)
        corners = int(face_lines[0][1].split(None, 1)[0])
        if 3 <= corners <= MAX_FACE_CORNERS and not _a_line_too_long_for_a_face(face_lines.contents):
            table = np.loadtxt(face_lines.contents, dtype=np.int64, usecols=range(corners + 1),
                               comments=None, ndmin=2)
            if np.all(table[:, 0] == corners):
                return _checked_faces(table[:, 1:], n_vertices, lambda k: f"line {lines[k]}")
    except ValueError:
        pass
    # faces of mixed sizes: their indices gathered in one flat array, checked and fanned at once
    indices = array("q")
    sizes = array("q")
    for number, content in face_lines:
        fields = content.split(None, MAX_FACE_CORNERS + 1)  # (a colour after the corners may stay unsplit)
        try:
            corners = int(fields[0])
            if corners < 0 or len(fields) < corners + 1:
                raise ValueError
            indices.extend(map(int, fields[1:corners + 1]))
        except OverflowError:  # an index beyond int64: no vertex of any file
            huge = next(int(f) for f in fields[1:corners + 1] if not -2**63 <= int(f) < 2**63)
            _raise_bad_face(len(sizes), huge, n_vertices, lambda k: f"line {number}")
        except (ValueError, IndexError):
            if len(fields) > MAX_FACE_CORNERS + 1:
                raise _too_many_corners(number) from None
            raise ParseError(f"expected a face 'n i1 ... in', found {content.strip()[:60]!r}",
                             where=f"line {number}") from None
        sizes.append(corners)
    if not sizes:
        return None
    return _checked_faces((np.array(indices, dtype=np.int64), np.array(sizes, dtype=np.int64)), n_vertices,
                          lambda k: f"line {lines[k]}")


def _obj_faces(lines_of_file: _Lines, n_vertices: int) -> np.ndarray | None:
    """Triangles of an OBJ's ``f`` lines (``v``, ``v/vt``, ``v//vn``, ``v/vt/vn``; negative = relative)."""
    fanned = _obj_uniform_polygons(lines_of_file, n_vertices)
    if fanned is not None:
        return fanned if fanned.size else None
    resolved = array("q")
    sizes = array("q")
    seen = 0
    for number, content in lines_of_file:
        words = content.split(None, MAX_FACE_CORNERS + 1)
        if words[0] == "v":
            seen += 1
        elif words[0] == "f":
            if len(words) > MAX_FACE_CORNERS + 1:
                raise _too_many_corners(number)
            try:
                indices = [int(word.split("/", 1)[0]) for word in words[1:]]
            except ValueError:
                raise ParseError(f"expected 'f v1 v2 v3 ...', found {content.strip()[:60]!r}",
                                 where=f"line {number}") from None
            if 0 in indices:
                raise ParseError("OBJ vertex indices start at 1 (or count back from -1); found 0",
                                 where=f"line {number}")
            # 1-based; -1 is the last vertex read so far
            face = [i - 1 if i > 0 else seen + i for i in indices]
            for original, index in zip(indices, face):
                if not 0 <= index < n_vertices:
                    raise ParseError(f"face {len(sizes)} refers to vertex {original} of {n_vertices} "
                                     "(OBJ counts from 1, or back from -1 before the face)", where=f"line {number}")
            resolved.extend(face)
            sizes.append(len(face))
    # (every index checked above, in the file's numbering)
    return fan_polygons(np.array(resolved, dtype=np.int64), np.array(sizes, dtype=np.int64)) if sizes else None


def _obj_uniform_polygons(lines: _Lines, n_vertices: int) -> np.ndarray | None:
    """The fast path of :func:`_obj_faces`: every face ``f i j k …`` of as many positive indices as
    the others (each perhaps with its ``/vt/vn``: triangles, or quads), read at once and fanned; None
    when faces have different numbers of corners or relative indices (the general path)."""
    faces = [content[1:] for _, content in lines if content[:2] in ("f ", "f\t")]
    if not faces:
        return np.empty((0, 3), dtype=np.int64)
    if any("-" in f for f in faces):
        return None
    if _a_line_too_long_for_a_face(faces):
        return None  # the general path names it
    if any("/" in f for f in faces):
        faces = _OBJ_TEXTURE_AND_NORMAL.sub("", "\n".join(faces)).split("\n")
    try:
        table = np.loadtxt(faces, dtype=np.int64, comments=None, ndmin=2)
    except ValueError:
        return None
    if table.shape[1] < 3 or table.min() < 1 or table.max() > n_vertices:
        return None  # the general path says which face is wrong
    return fan_triangles(table - 1)


def _a_line_too_long_for_a_face(contents: list[str]) -> bool:
    """Whether a line has more fields than a face may have corners: loadtxt would split all of it (a
    number a field) before it found the rows unequal."""
    return any(len(c) > 2 * MAX_FACE_CORNERS and len(c.split(None, MAX_FACE_CORNERS + 1)) > MAX_FACE_CORNERS + 1
               for c in contents)


def _too_many_corners(number: int) -> ParseError:
    return ParseError(f"a face of more than {MAX_FACE_CORNERS} corners", where=f"line {number}")


def _checked_faces(polygons: list[np.ndarray] | np.ndarray | tuple[np.ndarray, ...], n_vertices: int,
                   where: RowWhere) -> np.ndarray:
    """Polygons fan-triangulated, after every index is checked to name a vertex of the file.

    ``polygons`` is an (F, k) array of polygons of one size, a list of index arrays, or the pair (flat
    indices, sizes) of :func:`volseg.sampling.fan_polygons` for polygons of mixed sizes, perhaps with
    a third array, the file's row of each polygon (where rows without triangles were left out)."""
    if isinstance(polygons, np.ndarray):
        rows = np.flatnonzero(np.any((polygons < 0) | (polygons >= n_vertices), axis=1))
        if rows.size:
            polygon = polygons[rows[0]]
            _raise_bad_face(int(rows[0]), int(polygon[(polygon < 0) | (polygon >= n_vertices)][0]), n_vertices, where)
        return fan_triangles(polygons)
    indices, sizes, *rows = polygons if isinstance(polygons, tuple) else ragged_polygons(polygons)
    bad = np.flatnonzero((indices < 0) | (indices >= n_vertices))
    if bad.size:  # the polygon that holds the first bad index, by its row in the file
        polygon = int(np.searchsorted(np.cumsum(sizes), bad[0], side="right"))
        _raise_bad_face(int(rows[0][polygon]) if rows else polygon, int(indices[bad[0]]), n_vertices, where)
    return fan_polygons(indices, sizes)


def _raise_bad_face(face: int, index: int, n_vertices: int, where: RowWhere) -> None:
    raise ParseError(f"face {face} refers to vertex {index}; the file has {n_vertices} vertices "
                     f"(0 … {n_vertices - 1})", where=where(face))


#: ``read_cloud``'s ``mesh``: 'auto' adds points on the faces where the vertices leave gaps, 'vertices' does not.
MESH_MODES = ("auto", "vertices")


def _with_surface_samples(cloud: PointCloud, faces_of: Callable[[], np.ndarray | None], max_points: int | None,
                          max_samples: int) -> PointCloud:
    """The cloud with points added on its mesh's faces where its vertices leave gaps."""
    n = cloud.n_points
    faces = faces_of()
    if faces is None or faces.shape[0] == 0:
        return cloud
    budget = max_samples if max_points is None else min(max_samples, max_points - n)
    samples = surface_gap_samples(cloud.points, faces, max_samples=budget)
    added = samples.points.shape[0]
    if added:
        properties = _sample_properties(cloud.properties, n, samples.points, samples.nearest_vertex)
        cloud.points = _as_points(np.concatenate([cloud.points, samples.points]))
        cloud.properties = properties
    cloud.triangles, cloud.surface_samples = int(faces.shape[0]), int(added)
    cloud.sample_spacing, cloud.surface_gap_share = samples.spacing, samples.gap_share
    cloud.faces = np.ascontiguousarray(faces, dtype=np.int32)
    if not added:
        return cloud
    log.info("added %d surface samples to the %d vertices of %s (spacing %.4g, %d triangles)",
             cloud.surface_samples, n, cloud.source or "<bytes>", samples.spacing, cloud.triangles)
    return cloud


def _sample_properties(properties: np.ndarray | None, n_vertices: int, points: np.ndarray,
                       nearest: np.ndarray) -> np.ndarray:
    """The vertices' properties and the samples' (the nearest corner's of their triangle, at their own x, y, z),
    with a ``sampled`` field: 0 for the file's vertices, 1 for the added points."""
    flag = np.concatenate([np.zeros(n_vertices, dtype=np.uint8), np.ones(points.shape[0], dtype=np.uint8)])
    if properties is None or properties.dtype.names is None:
        return _structured({"sampled": flag}, flag.size)
    added = properties[nearest].copy()
    for axis, column in zip("xyz", points.T):
        if axis in properties.dtype.names:
            added[axis] = column
    table = np.concatenate([properties, added])
    return rfn.append_fields(table, _free_name("sampled", table.dtype.names), flag, usemask=False)


#: The readers of point clouds: (data, max_points) -> (points, properties, where).
_READERS = {
    "xyz": _read_text_columns,
    "txt": _read_text_columns,
    "csv": _read_text_columns,
    "npy": _read_npy,
    "pcd": _read_pcd,
    "las": _read_las,
    "laz": _read_las,
    "e57": _read_e57,
    "pts": _read_pts,
    "ptx": _read_ptx,
}
#: The readers of meshes: (data, max_points) -> (points, properties, where, faces), ``faces()`` the
#: triangles (F, 3) over the vertices, or None without faces, read from what the vertices' reading
#: parsed (so a mesh is decoded once) and only when they are wanted.
_MESH_READERS = {"ply": _read_ply, "off": _read_off, "obj": _read_obj, "stl": _read_stl}
#: Formats that may hold a mesh's faces.
MESH_FORMATS = tuple(_MESH_READERS)
