"""Writing results: labelled PLY, label lists, and eigenfunction volumes (NRRD, NPY).

Every writer has a ``*_bytes`` twin returning the file content, which is what the web
service sends; the path writers just store those bytes.
"""

from __future__ import annotations

import io
import json
from os import PathLike, fspath
from pathlib import Path
from typing import BinaryIO

import nrrd
import numpy as np
import plyfile

from .errors import UnsupportedFormat


def _hex_colours(*codes: str) -> np.ndarray:
    return np.array([[int(c[i: i + 2], 16) for i in (1, 3, 5)] for c in codes], dtype=np.uint8)


#: Okabe–Ito (colour-blind safe) with grey for its black — the variant of the R Graphics Cookbook,
#: because black vanishes on the page's and the previews' dark background and the eighth label is
#: common (the benchmark's automatic partitions have 7.3 regions on average) — then Paul Tol's
#: "muted" scheme for more labels; labels beyond its length cycle through it.
LABEL_PALETTE = np.concatenate([
    _hex_colours("#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00", "#CC79A7", "#999999"),
    _hex_colours("#CC6677", "#332288", "#DDCC77", "#117733", "#88CCEE", "#882255", "#44AA99", "#999933",
                 "#AA4499"),
])
LABEL_PALETTE.setflags(write=False)

#: Colour of a negative label (unassigned point): Tol's "bad data" pale grey.
UNLABELLED_COLOUR = _hex_colours("#DDDDDD")[0]

LABEL_FORMATS = ("npy", "json", "csv")

# PLY knows only these scalar types; other numpy types are widened or narrowed to them.
_PLY_SCALAR_KINDS = {"i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"}
_REPLACED_PROPERTIES = ("label", "red", "green", "blue")


def label_colors(labels) -> np.ndarray:
    """Colour of every label from :data:`LABEL_PALETTE`, cycling; negatives are grey.

    Parameters
    ----------
    labels : (N,) int array_like

    Returns
    -------
    (N, 3) uint8
    """
    labels = _as_labels(labels)
    colours = LABEL_PALETTE[np.mod(labels, LABEL_PALETTE.shape[0])]
    colours[labels < 0] = UNLABELLED_COLOUR
    return colours


# --------------------------------------------------------------------------- labelled PLY


def write_labelled_ply(
    path_or_file: str | PathLike | BinaryIO,
    points,
    labels,
    properties: np.ndarray | None = None,
    *,
    binary: bool = True,
    faces=None,
) -> None:
    """Write the cloud as a PLY with per-vertex ``label`` and ``red green blue`` (and a mesh's faces).

    Parameters
    ----------
    path_or_file : path or binary file object
    points : (N, 3) array_like
        Coordinates, written as ``double`` x, y, z when ``properties`` is None.
    labels : (N,) int array_like
        Written as ``int`` (int32) ``label``; colours from :func:`label_colors`.
    properties : structured ndarray, optional
        All vertex properties of the input (``PointCloud.properties``), N rows; every
        one is written with its type, except ``label``, ``red``, ``green`` and
        ``blue``, which are replaced. Types PLY lacks (int64, bool, float16, ...) are
        converted to the nearest PLY type.
    binary : bool
        Binary little-endian (default) or ASCII.
    faces : (F, 3) int array_like, optional
        A mesh's triangles over the points (``PointCloud.faces``: the file's vertices are the
        first rows, points added on the faces come after them and no face uses them).  They are
        written as a ``face`` element — ``vertex_indices`` (a list of three ``int``), ``label``
        and ``red green blue`` — and each face has the label two or three of its corners share,
        else its first corner's (:func:`volseg.mesh.majority_face_labels`, the benchmark
        harness's rule), so that a mesh viewer shows the labelled mesh.
    """
    ply = _labelled_ply(points, labels, properties, binary, faces)
    if isinstance(path_or_file, (str, PathLike)):
        Path(fspath(path_or_file)).write_bytes(_ply_bytes(ply))
    else:
        path_or_file.write(_ply_bytes(ply))


def labelled_ply_bytes(points, labels, properties: np.ndarray | None = None, *, binary: bool = True,
                       faces=None) -> bytes:
    """The content :func:`write_labelled_ply` would write."""
    return _ply_bytes(_labelled_ply(points, labels, properties, binary, faces))


def face_labels(faces, labels) -> np.ndarray:
    """Label of every face: the one two or three corners share, else the first corner's.

    Parameters
    ----------
    faces : (F, 3) int array_like
        Triangles, indices of ``labels``' points.
    labels : (N,) int array_like
        Per-point labels.

    Returns
    -------
    (F,) int64
    """
    from .mesh import majority_face_labels

    return majority_face_labels(_as_faces(faces, len(labels)), _as_labels(labels))


def _ply_bytes(ply: plyfile.PlyData) -> bytes:
    """The file's bytes, as plyfile writes them, each element in one array operation.

    plyfile writes an element with a list property one row at a time (5 µs a face), and every row
    of an ASCII file with a ``savetxt`` call of its own (15 µs a face, 17 µs a point).  Here the
    only list property is the faces' ``vertex_indices`` of three corners, so a binary element is
    one packed array (a count byte 3, three int32, then the scalars) and an ASCII one is one
    ``savetxt`` of the rows as doubles in plyfile's ``%.18g`` — the same bytes (every PLY scalar
    is a double exactly).  Vertex list properties (kept from an input PLY) take plyfile's own way.
    """
    if _has_list(ply["vertex"]):
        buffer = io.BytesIO()
        ply.write(buffer)
        return buffer.getvalue()
    parts = [ply.header.encode("ascii") + b"\n"]
    for element in ply.elements:
        parts.append(_ascii_rows(element) if ply.text else _binary_rows(element))
    return b"".join(parts)


def _has_list(element: plyfile.PlyElement) -> bool:
    return any(isinstance(prop, plyfile.PlyListProperty) for prop in element.properties)


def _binary_rows(element: plyfile.PlyElement) -> bytes:
    """The element's rows packed as PLY stores them: a list property (a fixed-length field here) as its
    length, then its values, in the property's types."""
    data = element.data
    if not _has_list(element):
        return data.astype(element.dtype("<"), copy=False).tobytes()
    layout, lengths = [], {}
    for prop in element.properties:
        if isinstance(prop, plyfile.PlyListProperty):
            count_type, value_type = prop.list_dtype("<")
            lengths[prop.name] = data.dtype[prop.name].shape[0]
            layout += [(f"{prop.name} count", count_type), (prop.name, value_type, (lengths[prop.name],))]
        else:
            layout.append((prop.name, prop.dtype("<")))
    rows = np.empty(element.count, dtype=layout)
    for prop in element.properties:
        rows[prop.name] = data[prop.name]
        if prop.name in lengths:
            rows[f"{prop.name} count"] = lengths[prop.name]
    return rows.tobytes()


def _ascii_rows(element: plyfile.PlyElement) -> bytes:
    columns = []
    for prop in element.properties:
        column = element.data[prop.name]
        if isinstance(prop, plyfile.PlyListProperty):
            columns += [np.full(element.count, column.shape[1]), *column.T]
        else:
            columns.append(column)
    buffer = io.BytesIO()
    if element.count:
        np.savetxt(buffer, np.column_stack(columns).astype(np.float64), "%.18g", newline="\n")
    return buffer.getvalue()


def _labelled_ply(points, labels, properties, binary: bool, faces=None) -> plyfile.PlyData:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), not {points.shape}")
    n = points.shape[0]
    labels = _as_labels(labels)
    if labels.shape[0] != n:
        raise ValueError(f"{labels.shape[0]} labels for {n} points")
    if properties is not None and properties.shape[0] != n:
        raise ValueError(f"properties have {properties.shape[0]} rows for {n} points")
    vertex = _vertex_table(points, labels, properties)
    elements = [plyfile.PlyElement.describe(vertex, "vertex")]
    comment = "volseg labelled point cloud"
    if faces is not None:
        elements.append(plyfile.PlyElement.describe(_face_table(_as_faces(faces, n), labels), "face"))
        comment = "volseg labelled mesh"
    return plyfile.PlyData(elements, text=not binary, byte_order="<", comments=[comment])


def _as_faces(faces, n_points: int) -> np.ndarray:
    array = np.asarray(faces)
    if array.ndim != 2 or array.shape[1] != 3 or (array.size and array.dtype.kind not in "iu"):
        raise ValueError(f"faces must be an (F, 3) integer array, not shape {array.shape} of {array.dtype}")
    if array.size and (array.min() < 0 or array.max() >= n_points):
        raise ValueError(f"faces refer to points outside 0 … {n_points - 1}")
    return array.astype(np.int32, copy=False)


def _face_table(faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Structured array: the corners (a fixed-length list property), the face's label and colours."""
    from .mesh import majority_face_labels

    table = np.empty(faces.shape[0], dtype=[("vertex_indices", np.dtype("<i4"), (3,))] + _LABEL_COLUMNS)
    table["vertex_indices"] = faces
    _set_label_columns(table, majority_face_labels(faces, labels))
    return table


def _vertex_table(points: np.ndarray, labels: np.ndarray, properties: np.ndarray | None) -> np.ndarray:
    """Structured array: kept input properties (or double x y z), then label and colours."""
    if properties is None or properties.dtype.names is None:
        kept = [("x", np.dtype("f8")), ("y", np.dtype("f8")), ("z", np.dtype("f8"))]
        source = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
    else:
        # the input's own label and colour are kept under other names: ours are what a viewer shows
        renamed = _renamed_inputs(properties.dtype.names)
        kept = [(renamed.get(name, name), _ply_dtype(properties.dtype[name])) for name in properties.dtype.names]
        source = {renamed.get(name, name): properties[name] for name in properties.dtype.names}
        for axis, column in zip("xyz", points.T):  # properties without coordinates get ours
            if axis not in source:
                kept.append((axis, np.dtype("f8")))
                source[axis] = column
    table = np.empty(points.shape[0], dtype=kept + _LABEL_COLUMNS)
    for name, _ in kept:
        table[name] = source[name]
    _set_label_columns(table, labels)
    return table


def _renamed_inputs(names) -> dict[str, str]:
    """New names for the input's properties that the labels' columns take (``red`` → ``input_red``,
    ``label`` → ``input_label``; another ``input_`` in front while the name is taken)."""
    taken = set(names) | set(_REPLACED_PROPERTIES)
    renamed = {}
    for name in names:
        if name in _REPLACED_PROPERTIES:
            new = f"input_{name}"
            while new in taken:
                new = f"input_{new}"
            renamed[name] = new
            taken.add(new)
    return renamed


#: The columns every labelled row ends with (a vertex's, a face's), filled by :func:`_set_label_columns`.
_LABEL_COLUMNS = [("label", np.dtype("<i4")), ("red", np.dtype("u1")), ("green", np.dtype("u1")),
                  ("blue", np.dtype("u1"))]


def _set_label_columns(table: np.ndarray, labels: np.ndarray) -> None:
    """``table``'s ``label`` and its ``red green blue`` colour (:func:`label_colors`)."""
    colours = label_colors(labels)
    table["label"] = labels
    table["red"], table["green"], table["blue"] = colours[:, 0], colours[:, 1], colours[:, 2]


def _ply_dtype(dtype: np.dtype) -> np.dtype:
    """The PLY-representable type closest to ``dtype`` (object = list property, kept)."""
    if dtype.kind == "O" or dtype.subdtype is not None:
        return dtype
    code = f"{dtype.kind}{dtype.itemsize}"
    if code in _PLY_SCALAR_KINDS:
        return dtype.newbyteorder("=")
    if dtype.kind == "b":
        return np.dtype("u1")
    if dtype.kind == "f":
        return np.dtype("f4") if dtype.itemsize < 4 else np.dtype("f8")
    if dtype.kind in "iu":
        # int64 and friends: double holds every integer up to 2**53 exactly.
        return np.dtype("f8")
    raise ValueError(f"cannot write a property of type {dtype} to PLY")


def _as_labels(labels) -> np.ndarray:
    array = np.asarray(labels)
    if array.ndim != 1:
        raise ValueError(f"labels must be one-dimensional, not shape {array.shape}")
    if array.size and array.dtype.kind not in "iu":
        if array.dtype.kind == "b" or not np.all(np.mod(array, 1) == 0):
            raise ValueError(f"labels must be integers, not {array.dtype}")
    return array.astype(np.int64, copy=False)


# --------------------------------------------------------------------------- label lists


def write_labels(path: str | PathLike, labels, fmt: str) -> None:
    """Write labels as 'npy' (int32), 'json' (``{"labels": [...]}``) or 'csv' (``index,label``)."""
    Path(fspath(path)).write_bytes(labels_bytes(labels, fmt))


def labels_bytes(labels, fmt: str) -> bytes:
    """The content :func:`write_labels` would write.

    Raises
    ------
    UnsupportedFormat
        ``fmt`` is not one of 'npy', 'json', 'csv'.
    """
    fmt = fmt.lower().lstrip(".")
    labels = _as_labels(labels).astype(np.int32)
    if fmt == "npy":
        buffer = io.BytesIO()
        np.save(buffer, labels, allow_pickle=False)
        return buffer.getvalue()
    if fmt == "json":
        return json.dumps({"labels": labels.tolist()}, separators=(",", ":")).encode("utf-8")
    if fmt == "csv":
        rows = "".join(f"{i},{label}\n" for i, label in enumerate(labels.tolist()))
        return ("index,label\n" + rows).encode("ascii")
    raise UnsupportedFormat(f"unsupported label format {fmt!r}; supported: {', '.join(LABEL_FORMATS)}",
                            where="format")


# --------------------------------------------------------------------------- volumes


def write_volume_nrrd(path: str | PathLike, volume, origin, spacing) -> None:
    """Write a grid volume as an attached, gzip-compressed NRRD file.

    See :func:`volume_nrrd_bytes` for the layout.
    """
    Path(fspath(path)).write_bytes(volume_nrrd_bytes(volume, origin, spacing))


def volume_nrrd_bytes(volume, origin, spacing) -> bytes:
    """NRRD content of a volume whose node ``(i, j, k)`` sits at ``origin + spacing * (i, j, k)``.

    Layout: NRRD axis 0 is numpy axis 0 (x), so the file's fastest axis is x, as
    readers expect. pynrrd's ``index_order='F'`` does exactly that for an array
    indexed ``[i, j, k]`` (``'C'`` would declare the axes reversed, k as x).
    ``space directions`` = spacing·I and ``space origin`` = origin place it in 3D
    Slicer and ParaView. The space is declared ``left-posterior-superior`` because
    Slicer also reads PLY models as LPS by default, so volume and cloud overlay with
    the same numbers. NaN (outside the shape) is kept as is.

    Parameters
    ----------
    volume : (nx, ny, nz) array_like
    origin : (3,) array_like
    spacing : float or (3,) array_like
        Positive node spacing, one for all axes or one per axis.
    """
    volume, origin, spacing = _check_volume(volume, origin, spacing)
    header = {
        "space": "left-posterior-superior",
        "space directions": np.diag(spacing),
        "space origin": origin,
        "kinds": ["domain", "domain", "domain"],
        "encoding": "gzip",
    }
    buffer = io.BytesIO()
    nrrd.write(buffer, volume, header, index_order="F")
    return buffer.getvalue()


def write_volume_npy(path: str | PathLike, volume) -> None:
    """Write a volume as NPY (C order, indexed ``[i, j, k]``, float64 unless integer)."""
    Path(fspath(path)).write_bytes(volume_npy_bytes(volume))


def volume_npy_bytes(volume) -> bytes:
    """The content :func:`write_volume_npy` would write."""
    array = np.asarray(volume)
    if array.ndim != 3:
        raise ValueError(f"a volume must be three-dimensional, not shape {array.shape}")
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def _check_volume(volume, origin, spacing) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    volume = np.asarray(volume)
    if volume.ndim != 3:
        raise ValueError(f"a volume must be three-dimensional, not shape {volume.shape}")
    if volume.dtype.kind not in "fiu":
        raise ValueError(f"a volume must be numeric, not {volume.dtype}")
    origin = np.asarray(origin, dtype=np.float64).reshape(-1)
    if origin.shape != (3,) or not np.isfinite(origin).all():
        raise ValueError(f"origin must be three finite numbers, not {origin}")
    spacing = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (3,)).copy()
    if not (np.isfinite(spacing).all() and (spacing > 0).all()):
        raise ValueError(f"spacing must be positive and finite, not {spacing}")
    return volume, origin, spacing
