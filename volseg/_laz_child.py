"""Decompressing LAZ in a child process, so that a damaged file cannot take the reader down.

The LAZ decoder (``lazrs``, Rust, driven by laspy) trusts the sizes in a file's laszip
record: a damaged chunk size makes it allocate gigabytes, and where the allocation fails
Rust aborts the whole process — no Python exception, the API server or the worker gone.
So the decoding runs here, in a fresh interpreter with an address-space limit and a time
limit; what comes back is the same cloud as uncompressed LAS, which :mod:`volseg.io` then
reads like any LAS (its counts checked against the file's size first).

Run as ``python -m volseg._laz_child MEMORY_BYTES``: LAZ on stdin, LAS on stdout, and on
failure a one-line reason on stderr and exit status 1.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

from .errors import LimitExceeded, ParseError

# What a fresh interpreter with numpy, laspy and lazrs loaded maps before reading anything
# (about 0.4 GB of address space here, most of it thread arenas and shared libraries).
_BASELINE_BYTES = 1 << 30


def decompress_laz(data: bytes, *, expected_bytes: int, timeout: float) -> bytes:
    """The LAZ file ``data`` as uncompressed LAS bytes, decoded in a child process.

    Parameters
    ----------
    data : bytes
        The LAZ file.
    expected_bytes : int
        Size of the uncompressed LAS the header announces (header, records and points);
        the child may map a small multiple of it on top of its baseline.
    timeout : float
        Seconds the child may take.

    Raises
    ------
    ParseError
        The decoder failed, ran out of its memory allowance or crashed.
    LimitExceeded
        The decoder took longer than ``timeout``.
    """
    memory = _BASELINE_BYTES + 4 * expected_bytes + 2 * len(data)
    # the child imports this package from where the parent found it, installed or not
    root = str(Path(__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}
    try:
        done = subprocess.run([sys.executable, "-m", __name__, str(memory)], input=data, capture_output=True,
                              timeout=timeout, check=False, env=env)
    except subprocess.TimeoutExpired as exc:
        raise LimitExceeded(f"decompressing the LAZ took longer than {timeout:.0f} s", where="file") from exc
    if done.returncode == 0:
        return done.stdout
    reason = _last_line(done.stderr) or f"the decoder exited with status {done.returncode}"
    raise ParseError(f"could not decompress the LAZ: {reason}", where="file")


def _last_line(stderr: bytes) -> str:
    """The decoder's own reason: our one line, or the line where Rust said why it stopped."""
    lines = [line.strip() for line in stderr.decode("utf-8", errors="replace").splitlines() if line.strip()]
    for line in lines:
        if line.startswith(("memory allocation of", "thread '", "volseg-laz:")):
            index = lines.index(line)
            # Rust prints "thread '...' panicked at file:line:" and the message on the next line
            text = lines[index + 1] if line.startswith("thread '") and index + 1 < len(lines) else line
            return text.removeprefix("volseg-laz: ")[:300]
    return lines[-1][:300] if lines else ""


def _main(argv: list[str]) -> int:
    memory = int(argv[0])
    resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
    import io

    import laspy

    data = sys.stdin.buffer.read()
    try:
        las = laspy.read(io.BytesIO(data), laz_backend=laspy.LazBackend.Lazrs)
        out = io.BytesIO()
        las.write(out, do_compress=False)
    except MemoryError:
        print("volseg-laz: out of memory decoding the points (a damaged laszip record?)", file=sys.stderr)
        return 1
    except Exception as exc:  # every reason goes back to the parent as text
        print(f"volseg-laz: {type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}",
              file=sys.stderr)
        return 1
    sys.stdout.buffer.write(out.getvalue())
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
