"""Reading point clouds: PLY, XYZ/TXT/CSV, OFF and NPY into one :class:`PointCloud`.

Every reader follows the same rules:

* counts announced by a header are checked against ``max_points`` and against the
  number of bytes or lines actually present *before* anything proportional to the
  announced count is allocated, so a hostile header cannot exhaust memory;
* a problem is reported as a :class:`~volseg.errors.VolsegError` subclass whose
  ``where`` says where it is ("header line 4", "line 17", "vertex 12", "row 3");
  no raw numpy or plyfile exception escapes :func:`read_cloud`;
* points come back in input order as a C-contiguous ``(N, 3)`` float64 array.

PLY is parsed with ``plyfile``; only the elements up to and including ``vertex`` are
read, so faces and other elements (Stanford's ``range_grid``) cost nothing and may
have any layout.
"""

from __future__ import annotations

import codecs
import hashlib
import io
import logging
import re
from dataclasses import dataclass
from os import PathLike, fspath
from pathlib import Path
from typing import Callable

import numpy as np
import plyfile

from .errors import DegenerateInput, InputError, LimitExceeded, ParseError, UnsupportedFormat, VolsegError

log = logging.getLogger(__name__)

SUPPORTED_FORMATS = ("ply", "xyz", "txt", "csv", "off", "npy")

_SUFFIX_FORMATS = {f".{fmt}": fmt for fmt in SUPPORTED_FORMATS}
# Suffixes we recognise but do not read: better a clear refusal than a sniffing guess.
_UNSUPPORTED_SUFFIXES = {
    ".gz": "compressed input", ".zip": "compressed input", ".bz2": "compressed input",
    ".xz": "compressed input", ".zst": "compressed input", ".7z": "compressed input",
    ".npz": "NPZ archives", ".pcd": "PCD", ".las": "LAS", ".laz": "LAZ", ".e57": "E57",
    ".obj": "OBJ", ".stl": "STL", ".vtk": "VTK", ".vtp": "VTK XML", ".ptx": "PTX",
    ".pts": "PTS", ".glb": "glTF", ".gltf": "glTF", ".xyzrgb": "XYZRGB",
    # volume meshes (libigl's tutorial data has .mesh): their text would otherwise be read as columns
    ".mesh": "MEDIT meshes", ".msh": "Gmsh meshes", ".wrl": "VRML", ".dae": "COLLADA", ".fbx": "FBX",
    ".3ds": "3DS",
}

_NUMPY_MAGIC = b"\x93NUMPY"
# Geomview's OFF keyword: [ST][C][N][4][n]OFF.
_OFF_KEYWORD = re.compile(r"^(ST)?(C)?(N)?(4)?(n)?OFF$")
# plyfile reads the header one character at a time; a PLY header longer than this is
# not a PLY file we want, and the bound keeps a header-less blob from being scanned.
_MAX_PLY_HEADER_BYTES = 1 << 20
_SNIFF_BYTES = 4096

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
        three columns the columns as float fields ``x, y, z, <name>...``; else None.
    format : str
        The format that was read ('ply', 'xyz', 'txt', 'csv', 'off' or 'npy').
    source : str or None
        The path or filename the cloud came from, if known.
    """

    points: np.ndarray
    properties: np.ndarray | None
    format: str
    source: str | None = None

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])


def cloud_id(points: np.ndarray) -> str:
    """SHA-256 hex digest of the coordinates as little-endian float64.

    The same cloud read from another format (or another float width that converts
    to the same doubles) has the same id.
    """
    return hashlib.sha256(np.ascontiguousarray(points, dtype="<f8").tobytes()).hexdigest()


def read_cloud(
    source: str | PathLike | bytes | bytearray | memoryview,
    format: str | None = None,
    *,
    filename: str | None = None,
    max_points: int | None = None,
) -> PointCloud:
    """Read a point cloud from a path or from bytes.

    Parameters
    ----------
    source : path or bytes
        A file path (``str`` or ``os.PathLike``) or the file's content.
    format : {'ply', 'xyz', 'txt', 'csv', 'off', 'npy'}, optional
        Overrides detection. Without it the suffix of ``filename`` (or of the path)
        decides, and without a known suffix the content is sniffed: PLY magic,
        ``OFF`` keyword, NumPy magic, else text columns.
    filename : str, optional
        Name of the upload when ``source`` is bytes; used for the suffix and as
        :attr:`PointCloud.source`.
    max_points : int, optional
        Refuse (``LimitExceeded``) a cloud with more points, before reading it.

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
    if format is None:
        # Refuse e.g. a .las path before reading what may be a large file.
        _refuse_unsupported_suffix(filename or (fspath(source) if isinstance(source, (str, PathLike)) else None))
    data, name = _load_source(source, filename)
    if len(data) == 0:
        raise ParseError("the input is empty (0 bytes)", where="file")
    fmt = _choose_format(data, format, name)
    reader = _READERS[fmt]
    try:
        points, properties, row_where = reader(data, max_points)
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
        raise ParseError(f"could not read the input as {fmt.upper()}: {exc}") from exc
    if points.shape[0] == 0:
        raise DegenerateInput(f"the {fmt.upper()} input contains no points", where="file")
    _check_finite(points, row_where)
    log.debug("read %d points from %s (%s)", points.shape[0], name or "<bytes>", fmt)
    return PointCloud(points=points, properties=properties, format=fmt, source=name)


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
            "unrecognised content: not PLY, OFF or NPY, and not text columns of numbers", where="file"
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
    head = data[:_SNIFF_BYTES]
    if b"\x00" in head:
        return None
    try:
        text = codecs.getincrementaldecoder("utf-8")().decode(head, final=False)
    except UnicodeDecodeError:
        return None
    for line in text.splitlines():
        content = line.split("#", 1)[0].split()
        if content:
            return "off" if _OFF_KEYWORD.match(content[0]) else "xyz"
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


def _significant_lines(text: str) -> list[tuple[int, str]]:
    """(1-based line number, content) of the lines left after '#' comments and blanks."""
    out = []
    for number, line in enumerate(text.splitlines(), start=1):
        if "#" in line:
            line = line.split("#", 1)[0]
        if line.strip():
            out.append((number, line))
    return out


def _as_points(columns: np.ndarray) -> np.ndarray:
    # a damaged file's values may not fit float64 (NaN or overflow); read_cloud refuses them next
    # (_check_finite) with the row, so numpy's warning says nothing the error does not
    with np.errstate(invalid="ignore", over="ignore"):
        return np.ascontiguousarray(columns, dtype=np.float64)


# --------------------------------------------------------------------------- PLY


def _read_ply(data: bytes, max_points: int | None):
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
        table = _read_ply_ascii_vertices(header, vi, data, body_offset)
    else:
        table = _read_ply_binary_vertices(header, vi, data, body_offset)
    table = _native(table)
    if not header.text:
        _check_byte_order(table, header.byte_order)
    points = _as_points(np.stack([table["x"], table["y"], table["z"]], axis=1))
    return points, table, lambda i: f"vertex {i}"


def _parse_ply_header(data: bytes) -> tuple[plyfile.PlyData, int]:
    """The header as an (empty) PlyData and the offset of the first data byte."""
    if data[:4] not in (b"ply\n", b"ply\r"):
        raise ParseError(f"not a PLY file: it starts with {data[:8]!r}, not 'ply' and a newline",
                         where="header line 1")
    end = data.find(b"end_header", 0, _MAX_PLY_HEADER_BYTES)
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


def _read_ply_ascii_vertices(header: plyfile.PlyData, vi: int, data: bytes, body_offset: int) -> np.ndarray:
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
    return ParseError(f"malformed PLY vertex data: {exc}", where="vertex data")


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
    lines = _significant_lines(_decode_text(data))
    if not lines:
        raise ParseError("no data lines (the text is empty or only comments)", where="file")
    first_fields = _split_fields(lines[0][1], _detect_delimiter(lines[0][1]))
    names, header_line = None, None
    if not all(_is_number(f) for f in first_fields[:3]):
        header_line, header_content = lines[0]
        lines = lines[1:]
        if not lines:
            raise ParseError("only a header line, no data rows", where=f"line {header_line}")
    # The data decide the separator; a header may use the same one or its own.
    delimiter = _detect_delimiter(lines[0][1])
    if header_line is not None:
        names = _split_fields(header_content, delimiter)
        if len(names) == 1:
            names = first_fields
    n_columns = len(_split_fields(lines[0][1], delimiter))
    if n_columns < 3:
        raise ParseError(f"need at least 3 numeric columns (x y z), found {n_columns}", where=f"line {lines[0][0]}")
    if names is not None and len(names) != n_columns:
        raise ParseError(f"the header line has {len(names)} names but the data have {n_columns} columns",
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
    return ParseError(f"malformed numeric columns: {exc}", where="file")


def _property_names(names: list[str] | None, n_columns: int) -> list[str]:
    """x, y, z, then header names made PLY-safe and unique (or col3, col4, ...)."""
    out = ["x", "y", "z"]
    for column in range(3, n_columns):
        raw = names[column] if names else ""
        name = re.sub(r"[^A-Za-z0-9_]", "_", raw.strip()) or f"col{column}"
        base, suffix = name, 1
        while name in out:
            suffix += 1
            name = f"{base}_{suffix}"
        out.append(name)
    return out


def _columns_as_properties(table: np.ndarray, names: list[str] | None) -> np.ndarray:
    fields = _property_names(names, table.shape[1])
    properties = np.empty(table.shape[0], dtype=[(name, table.dtype) for name in fields])
    for column, name in enumerate(fields):
        properties[name] = table[:, column]
    return properties


# --------------------------------------------------------------------------- OFF


def _read_off(data: bytes, max_points: int | None):
    lines = _significant_lines(_decode_text(data))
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
    _check_count(n_vertices, max_points, where=f"line {counts_line}")
    if len(rest) < n_vertices:
        raise ParseError(f"truncated OFF: the header announces {n_vertices} vertices but only {len(rest)} "
                         "vertex lines follow", where=f"line {counts_line}")
    vertex_lines = rest[:n_vertices]
    if len(rest) - n_vertices < n_faces:
        # Faces are not used; a short face list is worth a warning, not a refusal.
        log.warning("OFF announces %d faces but has only %d face lines; faces are ignored anyway",
                    n_faces, len(rest) - n_vertices)
    contents = [c for _, c in vertex_lines]
    if not contents:  # "0 0 0": nothing for loadtxt to read (it would only warn); refused below as no points
        return _as_points(np.empty((0, 3))), None, lambda i: f"line {counts_line}"
    try:
        table = np.loadtxt(contents, dtype=np.float64, usecols=(0, 1, 2), comments=None, ndmin=2)
    except ValueError as exc:
        raise _locate_off_error(vertex_lines, exc) from exc
    line_numbers = np.array([n for n, _ in vertex_lines])
    return _as_points(table), None, lambda i: f"line {line_numbers[i]}"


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


def _locate_off_error(vertex_lines, exc: Exception) -> ParseError:
    for k, (number, content) in enumerate(vertex_lines):
        fields = content.split()
        if len(fields) < 3:
            return ParseError(f"vertex {k}: expected x y z, found {len(fields)} values", where=f"line {number}")
        for field in fields[:3]:
            if not _is_number(field):
                return ParseError(f"vertex {k}: cannot read {field!r} as a number", where=f"line {number}")
    return ParseError(f"malformed OFF vertex data: {exc}", where="file")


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
        raise ParseError(f"invalid NPY header: {exc}", where="header") from exc
    return tuple(int(v) for v in shape), dtype, stream.tell()


_READERS = {
    "ply": _read_ply,
    "xyz": _read_text_columns,
    "txt": _read_text_columns,
    "csv": _read_text_columns,
    "off": _read_off,
    "npy": _read_npy,
}
