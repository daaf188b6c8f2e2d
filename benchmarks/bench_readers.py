"""How fast is each input format read?  ``read_cloud`` on one cloud written in every format.

    python benchmarks/bench_readers.py [--points 1000000] [--repeat 3] [--formats NAME ...] [--mesh auto|vertices]
                                       [--json out.json]

The cloud (N points, an ``intensity`` field where the format has one) is written by the
libraries that own the formats — plyfile, numpy, trimesh (OBJ, STL: N/3 triangles, so every
vertex once), pypcd4, laspy, pye57; PTS and PTX by numpy's savetxt — and read back with
:func:`volseg.io.read_cloud` as the upload path does; the table gives the file size and the
fastest of ``--repeat`` reads.  LAZ and E57 include starting their decoder's child process
(see ``volseg/_decoder_child.py``).  With ``--mesh auto`` (the default, as an upload) OBJ and STL
are read with their faces, which are checked for gaps in the sampling (none here: every vertex is
on the sphere, 10⁶ of them); ``--mesh vertices`` reads the vertices alone.  The three *quads* rows
are meshes of N/4 quads of distinct corners (plyfile's PLY, numpy's OFF and OBJ text), fanned into
triangles as they are read; the three *mixed* rows meshes of triangles, quads and pentagons in turn
(N/4 polygons, each vertex in one), which are not read as one array; a PLY of N/3 triangles with a
colour each (a face element of a list and scalars, as MeshLab writes it); and a PLY of the vertices
and 64 N polygons of no corners, rows that make no triangle.
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import time

import numpy as np

from volseg.io import read_cloud

log = logging.getLogger("bench_readers")


def _ply(points, intensity) -> bytes:
    import plyfile

    table = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<u2")])
    table["x"], table["y"], table["z"] = points.T
    table["intensity"] = intensity
    out = io.BytesIO()
    plyfile.PlyData([plyfile.PlyElement.describe(table, "vertex")]).write(out)
    return out.getvalue()


def _npy(points, intensity) -> bytes:
    out = io.BytesIO()
    np.save(out, points.astype(np.float32))
    return out.getvalue()


def _xyz(points, intensity) -> bytes:
    out = io.BytesIO()
    np.savetxt(out, np.c_[points, intensity], fmt="%.7g")
    return out.getvalue()


def _mesh(points):
    import trimesh

    n = len(points) // 3 * 3
    return trimesh.Trimesh(vertices=points[:n], faces=np.arange(n).reshape(-1, 3), process=False)


def _obj(points, intensity) -> bytes:
    return _mesh(points).export(file_type="obj", digits=8).encode()


def _stl(points, intensity) -> bytes:
    return _mesh(points).export(file_type="stl")


def _quads(points) -> np.ndarray:
    n = len(points) // 4 * 4
    return np.arange(n).reshape(-1, 4)


def _ply_mesh(points, face) -> bytes:
    """A binary PLY of float32 vertices and the ``face`` element given (plyfile's)."""
    import plyfile

    vertex = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    vertex["x"], vertex["y"], vertex["z"] = points.T
    out = io.BytesIO()
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"), face]).write(out)
    return out.getvalue()


def _ply_quads(points, intensity) -> bytes:
    import plyfile

    face = np.empty(len(_quads(points)), dtype=[("vertex_indices", "<i4", (4,))])
    face["vertex_indices"] = _quads(points)
    return _ply_mesh(points, plyfile.PlyElement.describe(face, "face"))


def _off_quads(points, intensity) -> bytes:
    quads = _quads(points)
    out = io.BytesIO()
    out.write(f"OFF\n{len(points)} {len(quads)} 0\n".encode())
    np.savetxt(out, points, fmt="%.4f")
    np.savetxt(out, np.c_[np.full(len(quads), 4), quads], fmt="%d")
    return out.getvalue()


def _obj_quads(points, intensity) -> bytes:
    out = io.BytesIO()
    np.savetxt(out, points, fmt="v %.4f %.4f %.4f")
    np.savetxt(out, _quads(points) + 1, fmt="f %d %d %d %d")
    return out.getvalue()


def _mixed(points) -> list[np.ndarray]:
    """Triangles, quads and pentagons in turn (as a Blender export mixes them), each vertex in one."""
    polygons, start, sizes = [], 0, (3, 4, 5)
    while start + sizes[len(polygons) % 3] <= len(points):
        size = sizes[len(polygons) % 3]
        polygons.append(np.arange(start, start + size))
        start += size
    return polygons


def _ply_coloured_faces(points, intensity) -> bytes:
    """N/3 triangles of distinct corners, each with a colour (red green blue), as MeshLab writes them."""
    import plyfile

    n = len(points) // 3
    face = np.empty(n, dtype=[("vertex_indices", "<i4", (3,)), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    face["vertex_indices"] = np.arange(3 * n).reshape(-1, 3)
    face["red"], face["green"], face["blue"] = 200, 120, 40
    return _ply_mesh(points, plyfile.PlyElement.describe(face, "face"))


def _ply_mixed(points, intensity) -> bytes:
    import plyfile

    polygons = _mixed(points)
    face = np.empty(len(polygons), dtype=[("vertex_indices", "O")])
    face["vertex_indices"] = polygons
    return _ply_mesh(points, plyfile.PlyElement.describe(face, "face", val_types={"vertex_indices": "i4"}))


def _ply_empty_faces(points, intensity) -> bytes:
    """The vertices and 64 N polygons of no corners (one byte each): a file of rows that make no triangle."""
    import plyfile

    face = plyfile.PlyElement("face", [plyfile.PlyListProperty("vertex_indices", "uchar", "int")], 64 * len(points))
    header = _ply_mesh(points, plyfile.PlyElement.describe(np.empty(0, dtype=[("vertex_indices", "O")]), "face"))
    head, body = header.split(b"end_header\n", 1)
    head = head.replace(b"element face 0", f"element face {face.count}".encode())
    return head + b"end_header\n" + body + bytes(face.count)


def _off_mixed(points, intensity) -> bytes:
    polygons = _mixed(points)
    out = io.BytesIO()
    out.write(f"OFF\n{len(points)} {len(polygons)} 0\n".encode())
    np.savetxt(out, points, fmt="%.4f")
    out.write("".join(f"{len(p)} {' '.join(map(str, p))}\n" for p in polygons).encode())
    return out.getvalue()


def _obj_mixed(points, intensity) -> bytes:
    out = io.BytesIO()
    np.savetxt(out, points, fmt="v %.4f %.4f %.4f")
    out.write("".join(f"f {' '.join(map(str, p + 1))}\n" for p in _mixed(points)).encode())
    return out.getvalue()


def _pcd(encoding):
    def write(points, intensity) -> bytes:
        import pypcd4

        cloud = pypcd4.PointCloud.from_points([points[:, 0], points[:, 1], points[:, 2], intensity],
                                              ("x", "y", "z", "intensity"),
                                              (np.float32, np.float32, np.float32, np.uint16))
        out = io.BytesIO()
        cloud.save(out, encoding=pypcd4.Encoding(encoding))
        return out.getvalue()
    return write


def _las(compressed: bool):
    def write(points, intensity) -> bytes:
        import laspy

        header = laspy.LasHeader(point_format=3, version="1.2")
        header.scales, header.offsets = np.full(3, 1e-4), np.floor(points.min(axis=0))
        las = laspy.LasData(header)
        las.x, las.y, las.z = points.T
        las.intensity = intensity
        out = io.BytesIO()
        las.write(out, do_compress=compressed)
        return out.getvalue()
    return write


def _e57(points, intensity) -> bytes:
    import tempfile
    from pathlib import Path

    import pye57

    with tempfile.TemporaryDirectory() as folder:
        writer = pye57.E57(f"{folder}/scan.e57", mode="w")
        writer.write_scan_raw({"cartesianX": points[:, 0], "cartesianY": points[:, 1], "cartesianZ": points[:, 2],
                               "intensity": intensity.astype(np.float32)})
        writer.close()
        return Path(f"{folder}/scan.e57").read_bytes()


def _pts(points, intensity) -> bytes:
    out = io.BytesIO()
    out.write(f"{len(points)}\n".encode())
    np.savetxt(out, np.c_[points, intensity.astype(np.int64) - 32768], fmt=["%.4f"] * 3 + ["%d"])
    return out.getvalue()


def _ptx(points, intensity) -> bytes:
    """One scan of N × 1 cells, identity pose (the matrix is applied all the same)."""
    out = io.BytesIO()
    out.write(f"{len(points)}\n1\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n".encode())
    np.savetxt(out, np.c_[points, intensity / 65535], fmt=["%.4f"] * 3 + ["%.5f"])
    return out.getvalue()


WRITERS = {
    "ply (binary)": (_ply, "ply"), "npy": (_npy, "npy"), "xyz (text)": (_xyz, "xyz"), "obj": (_obj, "obj"),
    "stl (binary)": (_stl, "stl"), "ply (binary, quads)": (_ply_quads, "ply"), "off (quads)": (_off_quads, "off"),
    "obj (quads)": (_obj_quads, "obj"), "ply (binary, mixed)": (_ply_mixed, "ply"), "off (mixed)": (_off_mixed, "off"),
    "obj (mixed)": (_obj_mixed, "obj"), "ply (binary, coloured faces)": (_ply_coloured_faces, "ply"),
    "ply (binary, 64 N empty faces)": (_ply_empty_faces, "ply"),
    "pcd (ascii)": (_pcd("ascii"), "pcd"), "pcd (binary)": (_pcd("binary"), "pcd"),
    "pcd (binary_compressed)": (_pcd("binary_compressed"), "pcd"), "las": (_las(False), "las"),
    "laz": (_las(True), "laz"), "e57": (_e57, "e57"), "pts": (_pts, "pts"), "ptx": (_ptx, "ptx"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--formats", nargs="+", choices=sorted(WRITERS), default=list(WRITERS))
    parser.add_argument("--mesh", choices=("auto", "vertices"), default="auto",
                        help="read_cloud's mesh: 'auto' (the upload path) also reads an OBJ's and an STL's faces")
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    rng = np.random.default_rng(0)
    # a sphere shell of radius 10 m, quantised to 0.1 mm so that LAS holds it exactly
    points = rng.normal(size=(args.points, 3))
    points = np.round(10 * points / np.linalg.norm(points, axis=1, keepdims=True), 4)
    intensity = rng.integers(0, 65535, args.points).astype(np.uint16)
    rows = []
    for name in args.formats:
        writer, fmt = WRITERS[name]
        data = writer(points, intensity)
        times = []
        for _ in range(args.repeat):
            started = time.perf_counter()
            cloud = read_cloud(data, fmt, mesh=args.mesh)
            times.append(time.perf_counter() - started)
        best = min(times)
        rows.append({"format": name, "points": cloud.n_points, "megabytes": len(data) / 1e6, "seconds": best,
                     "million_points_per_second": cloud.n_points / best / 1e6})
    log.info("| format | points | file MB | read s (best of %d) | M points/s |", args.repeat)
    log.info("| --- | ---: | ---: | ---: | ---: |")
    for row in rows:
        log.info("| %s | %s | %.1f | %.3f | %.1f |", row["format"], f"{row['points']:,}", row["megabytes"],
                 row["seconds"], row["million_points_per_second"])
    if args.json:
        with open(args.json, "w") as out:
            json.dump(rows, out, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
