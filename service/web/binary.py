"""The ``points.bin`` format: a cloud's positions with its labels or one eigenfunction.

Little-endian throughout; a 64-byte header, then the positions (optional), then one
value per point::

    offset  type         field
    0       char[8]      magic  b"VSPOINTS"
    8       uint32       version (1)
    12      uint32       n: number of points
    16      uint8        kind: 1 = labels, 2 = eigenfunction values
    17      uint8        bytes per value: 1 (uint8 labels), 2 (uint16 labels), 4 (float32 values)
    18      uint8        flags: bit 0 set = the positions block is present
    19      uint8        reserved (0)
    20      int32        mode: the eigenfunction's index; -1 for labels
    24      float64[3]   origin: the centre of the bounding box
    48      float32      lo: labels 0; values the least finite value (NaN if none)
    52      float32      hi: labels the largest label; values the greatest finite value
    56      float32      eigenvalue of the mode (NaN for labels)
    60      uint32       labels: number of regions (largest label + 1); values: number of NaN values
    64      float32[n,3] positions minus origin, x y z per point (only if flags bit 0)
    ...     uint8[n] | uint16[n] labels (an unlabelled point is 255 / 65535) | float32[n] values (NaN: undefined)

Points are in input order, like ``GET /v1/jobs/{id}/labels``.  Positions are stored
relative to the bounding-box centre so that float32 keeps their precision even for
georeferenced coordinates; add ``origin`` (float64) back for the true coordinates.
Labels take one byte when every label is below 255, else two.  The sizes add up to
``64 + 12·n·has_positions + n·bytes_per_value``.
"""

from __future__ import annotations

import struct

import numpy as np

MAGIC = b"VSPOINTS"
VERSION = 1
HEADER = struct.Struct("<8sIIBBBBi3dfffI")
KIND_LABELS = 1
KIND_VALUES = 2
FLAG_POSITIONS = 1
MEDIA_TYPE = "application/octet-stream"
assert HEADER.size == 64


def _origin(points: np.ndarray) -> np.ndarray:
    if points.shape[0] == 0:
        return np.zeros(3)
    return (points.min(axis=0) + points.max(axis=0)) / 2.0


def _positions(points: np.ndarray, origin: np.ndarray) -> bytes:
    return np.ascontiguousarray(points - origin, dtype="<f4").tobytes()


def encode_labels(points, labels, *, positions: bool = True) -> bytes:
    """``points.bin`` of a labelled cloud (kind 1)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lab = np.asarray(labels).astype(np.int64).reshape(-1)
    if lab.shape[0] != pts.shape[0]:
        raise ValueError(f"{lab.shape[0]} labels for {pts.shape[0]} points")
    top = int(lab.max()) if lab.size else -1
    if top < 255:
        dtype, nbytes, missing = "<u1", 1, 255
    else:
        dtype, nbytes, missing = "<u2", 2, 65535
    if top >= missing:
        raise ValueError(f"label {top} does not fit the format (at most {missing - 1})")
    coded = np.where(lab < 0, missing, lab).astype(dtype)
    origin = _origin(pts)
    header = HEADER.pack(
        MAGIC,
        VERSION,
        pts.shape[0],
        KIND_LABELS,
        nbytes,
        FLAG_POSITIONS if positions else 0,
        0,
        -1,
        *(float(v) for v in origin),
        0.0,
        float(max(top, 0)),
        float("nan"),
        top + 1 if top >= 0 else 0,
    )
    return header + (_positions(pts, origin) if positions else b"") + coded.tobytes()


def encode_values(points, values, mode: int, eigenvalue: float, *, positions: bool = True) -> bytes:
    """``points.bin`` of one eigenfunction at the points (kind 2)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    val = np.asarray(values, dtype=np.float64).reshape(-1)
    if val.shape[0] != pts.shape[0]:
        raise ValueError(f"{val.shape[0]} values for {pts.shape[0]} points")
    finite = np.isfinite(val)
    lo = float(val[finite].min()) if finite.any() else float("nan")
    hi = float(val[finite].max()) if finite.any() else float("nan")
    origin = _origin(pts)
    header = HEADER.pack(
        MAGIC,
        VERSION,
        pts.shape[0],
        KIND_VALUES,
        4,
        FLAG_POSITIONS if positions else 0,
        0,
        int(mode),
        *(float(v) for v in origin),
        lo,
        hi,
        float(eigenvalue),
        int((~finite).sum()),
    )
    body = np.where(finite, val, np.nan).astype("<f4").tobytes()
    return header + (_positions(pts, origin) if positions else b"") + body


def decode(data: bytes) -> dict:
    """Parse ``points.bin`` (the reference decoder; the page's is ``decodePoints`` in app.js)."""
    if len(data) < HEADER.size:
        raise ValueError("shorter than the 64-byte header")
    magic, version, n, kind, nbytes, flags, _r, mode, ox, oy, oz, lo, hi, lam, count = HEADER.unpack_from(data)
    if magic != MAGIC or version != VERSION:
        raise ValueError(f"not a version-{VERSION} points.bin (magic {magic!r}, version {version})")
    off = HEADER.size
    out = {
        "n": n,
        "kind": "labels" if kind == KIND_LABELS else "values",
        "mode": mode,
        "origin": np.array([ox, oy, oz]),
        "lo": lo,
        "hi": hi,
        "eigenvalue": lam,
        "count": count,
        "positions": None,
    }
    if flags & FLAG_POSITIONS:
        out["positions"] = np.frombuffer(data, "<f4", n * 3, off).reshape(n, 3)
        off += 12 * n
    dtype = {1: "<u1", 2: "<u2", 4: "<f4"}[nbytes]
    payload = np.frombuffer(data, dtype, n, off)
    if off + n * nbytes != len(data):
        raise ValueError(f"{len(data)} bytes, expected {off + n * nbytes}")
    if kind == KIND_LABELS:
        missing = 255 if nbytes == 1 else 65535
        lab = payload.astype(np.int64)
        lab[payload == missing] = -1
        out["labels"] = lab
    else:
        out["values"] = payload
    return out
