"""Decoding LAZ and E57 in a child process, so that a damaged file cannot take the reader down.

Both formats are decoded by native libraries that trust the sizes in the file: the LAZ decoder
(``lazrs``, Rust, driven by laspy) allocates a damaged chunk size's worth of gigabytes, and where
the allocation fails Rust aborts the whole process — no Python exception, the API server or the
worker gone; libE57Format (C++, driven by pye57) allocates a buffer of every scan's announced
point count before it reads one.  So the decoding runs here, in a fresh interpreter with an
address-space limit and a time limit.  What comes back is plain bytes the parent checks like any
upload: for LAZ the same cloud as uncompressed LAS, for E57 an NPY structured array.

Run as ``python -m volseg._decoder_child KIND MEMORY_BYTES MAX_POINTS`` (KIND ``laz`` or
``e57``, MAX_POINTS 0 for no limit): the file on stdin, the result on stdout; on failure a reason
on stderr and exit status 1, or 3 when the file has more than MAX_POINTS points.
"""

from __future__ import annotations

import io
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from .errors import LimitExceeded, ParseError

# What a fresh interpreter with numpy and the decoder loaded maps before reading anything
# (about 0.4 GB of address space here, most of it thread arenas and shared libraries).
_BASELINE_BYTES = 1 << 30
_EXIT_FAILED = 1
_EXIT_TOO_MANY_POINTS = 3
_REASON_PREFIX = "volseg-decoder: "


def decode_in_child(kind: str, data: bytes, *, memory_bytes: int, timeout: float,
                    max_points: int | None = None) -> bytes:
    """Decode ``data`` (a LAZ or E57 file) in a child process; its output bytes.

    Parameters
    ----------
    kind : {'laz', 'e57'}
        The decoder: LAZ gives uncompressed LAS bytes, E57 the bytes of an NPY structured
        array (x, y, z in the file's common frame and the points' other fields).
    data : bytes
        The file.
    memory_bytes : int
        Address space the child may map on top of its baseline.
    timeout : float
        Seconds the child may take.
    max_points : int, optional
        For E57, checked against the scans' counts before any is read.

    Raises
    ------
    ParseError
        The decoder failed, ran out of its memory allowance or crashed.
    LimitExceeded
        More points than ``max_points``, or longer than ``timeout``.
    """
    memory = _BASELINE_BYTES + memory_bytes
    # the child imports this package from where the parent found it, installed or not
    root = str(Path(__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}
    command = [sys.executable, "-m", __name__, kind, str(memory), str(max_points or 0)]
    try:
        done = subprocess.run(command, input=data, capture_output=True, timeout=timeout, check=False, env=env)
    except subprocess.TimeoutExpired as exc:
        raise LimitExceeded(f"decoding the {kind.upper()} took longer than {timeout:.0f} s", where="file") from exc
    if done.returncode == 0:
        return done.stdout
    reason = _reason(done.stderr) or f"the decoder exited with status {done.returncode}"
    if done.returncode == _EXIT_TOO_MANY_POINTS:
        raise LimitExceeded(reason, where="header")
    raise ParseError(f"could not decode the {kind.upper()}: {reason}", where="file")


def _reason(stderr: bytes) -> str:
    """The decoder's own reason: our one line, or the line where Rust or C++ said why it stopped."""
    lines = [line.strip() for line in stderr.decode("utf-8", errors="replace").splitlines() if line.strip()]
    for index, line in enumerate(lines):
        if line.startswith(("memory allocation of", "thread '", "terminate called", _REASON_PREFIX)):
            # Rust prints "thread '...' panicked at file:line:" and the message on the next line
            text = lines[index + 1] if line.startswith("thread '") and index + 1 < len(lines) else line
            return text.removeprefix(_REASON_PREFIX)[:300]
    return lines[-1][:300] if lines else ""


# --------------------------------------------------------------------------- in the child


def _decode_laz(data: bytes, max_points: int) -> bytes:
    import laspy

    las = laspy.read(io.BytesIO(data), laz_backend=laspy.LazBackend.Lazrs)
    out = io.BytesIO()
    las.write(out, do_compress=False)
    return out.getvalue()


class _TooManyPoints(Exception):
    pass


def _decode_e57(data: bytes, max_points: int) -> bytes:
    """Every scan's valid points in the file's common frame, scan after scan, as NPY."""
    import pye57

    # libE57Format reads only from a path
    with tempfile.NamedTemporaryFile(suffix=".e57") as handle:
        handle.write(data)
        handle.flush()
        e57 = pye57.E57(handle.name)
        try:
            counts = [int(e57.get_header(i).point_count) for i in range(e57.scan_count)]
            if max_points and sum(counts) > max_points:
                raise _TooManyPoints(f"the E57 announces {sum(counts)} points in {len(counts)} scans, more than "
                                     f"the limit of {max_points}")
            scans = [e57.read_scan(i, intensity=True, colors=True, ignore_missing_fields=True, transform=True)
                     for i in range(e57.scan_count)]
        finally:
            e57.close()
    return _e57_table(scans)


def _e57_table(scans: list[dict]) -> bytes:
    """One structured array of the scans: x, y, z, the fields all scans have, and the scan index."""
    renamed = {"cartesianX": "x", "cartesianY": "y", "cartesianZ": "z", "colorRed": "red",
               "colorGreen": "green", "colorBlue": "blue"}
    shared = [name for name in renamed if all(name in scan for scan in scans)]
    shared += [name for name in ("intensity", "rowIndex", "columnIndex") if scans and all(name in s for s in scans)]
    fields = [(renamed.get(name, name), scans[0][name].dtype if scans else np.float64) for name in shared]
    sizes = [len(scan["cartesianX"]) for scan in scans]
    table = np.empty(sum(sizes), dtype=fields + [("scan", np.uint16)])
    start = 0
    for index, (scan, size) in enumerate(zip(scans, sizes)):
        for name in shared:
            table[renamed.get(name, name)][start:start + size] = scan[name]
        table["scan"][start:start + size] = index
        start += size
    out = io.BytesIO()
    np.save(out, table, allow_pickle=False)
    return out.getvalue()


_DECODERS = {"laz": _decode_laz, "e57": _decode_e57}


def _main(argv: list[str]) -> int:
    kind, memory, max_points = argv[0], int(argv[1]), int(argv[2])
    resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
    data = sys.stdin.buffer.read()
    try:
        result = _DECODERS[kind](data, max_points)
    except _TooManyPoints as exc:
        print(_REASON_PREFIX + str(exc), file=sys.stderr)
        return _EXIT_TOO_MANY_POINTS
    except MemoryError:
        print(_REASON_PREFIX + "out of memory decoding the points (a damaged size in the file?)", file=sys.stderr)
        return _EXIT_FAILED
    except Exception as exc:  # every reason goes back to the parent as text
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        print(f"{_REASON_PREFIX}{type(exc).__name__}: {text}", file=sys.stderr)
        return _EXIT_FAILED
    sys.stdout.buffer.write(result)
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
