"""How fast is a labelled mesh written?  ``labelled_ply_bytes`` with a mesh's faces, against plyfile's own writer.

    python benchmarks/bench_labelled_ply.py [--subdivisions 5 6 7 8] [--repeat 3] [--json out.json]

Each row is an icosphere of trimesh (``subdivisions`` s: 10 · 4^s + 2 vertices, twice as many
triangles less four) with random labels, written as ``GET /v1/jobs/{id}/labels.ply`` writes it:
the vertices with ``label`` and ``red green blue``, and a ``face`` element of ``vertex_indices``,
``label`` and ``red green blue``.  *binary* and *ASCII* are :func:`volseg.output.labelled_ply_bytes`
(each element in one array operation), *plyfile* the same ``PlyData`` written by plyfile itself (an
element with a list property row by row, every ASCII row with a ``savetxt`` call of its own), and
*points only* the binary vertices without the faces, for scale.  Every figure is the fastest of
``--repeat`` runs (one run of plyfile's ASCII above 400k triangles); both of ours are checked to be
plyfile's bytes.
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import time

import numpy as np

from volseg.output import _labelled_ply, labelled_ply_bytes

log = logging.getLogger("bench_labelled_ply")


def _fastest(repeat: int, fn) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _plyfile_bytes(points, labels, faces, binary: bool = True) -> bytes:
    buffer = io.BytesIO()
    _labelled_ply(points, labels, None, binary, faces).write(buffer)
    return buffer.getvalue()


def measure(subdivisions: int, repeat: int) -> dict:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    points, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    labels = np.random.default_rng(subdivisions).integers(0, 8, len(points))
    t_packed, packed = _fastest(repeat, lambda: labelled_ply_bytes(points, labels, faces=faces))
    t_plyfile, reference = _fastest(repeat, lambda: _plyfile_bytes(points, labels, faces))
    if packed != reference:
        raise AssertionError(f"subdivisions {subdivisions}: the packed bytes are not plyfile's")
    t_ascii, text = _fastest(repeat, lambda: labelled_ply_bytes(points, labels, faces=faces, binary=False))
    t_plyfile_ascii, text_reference = _fastest(1 if len(faces) > 400_000 else repeat,
                                               lambda: _plyfile_bytes(points, labels, faces, binary=False))
    if text != text_reference:
        raise AssertionError(f"subdivisions {subdivisions}: the ASCII bytes are not plyfile's")
    t_points, _ = _fastest(repeat, lambda: labelled_ply_bytes(points, labels))
    return {"vertices": len(points), "faces": len(faces), "mb": len(packed) / 1e6, "packed_s": t_packed,
            "plyfile_s": t_plyfile, "ascii_s": t_ascii, "plyfile_ascii_s": t_plyfile_ascii, "points_only_s": t_points}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subdivisions", type=int, nargs="+", default=[5, 6, 7, 8])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", help="also write the rows here")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    rows = [measure(s, a.repeat) for s in a.subdivisions]
    log.info("| vertices | triangles | MB | binary (s) | plyfile binary (s) | ASCII (s) | plyfile ASCII (s) "
             "| points only (s) |")
    log.info("|---|---|---|---|---|---|---|---|")
    for r in rows:
        log.info("| %s | %s | %.1f | %.3f | %.3f | %.2f | %.2f | %.3f |", f"{r['vertices']:,}", f"{r['faces']:,}",
                 r["mb"], r["packed_s"], r["plyfile_s"], r["ascii_s"], r["plyfile_ascii_s"], r["points_only_s"])
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
