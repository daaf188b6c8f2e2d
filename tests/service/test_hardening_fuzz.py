"""Fuzzing (issue 7, "must have" 7): Hypothesis on the readers, schemathesis on the live API.

* **Readers**: valid files of every format (PLY ASCII / binary little and big endian / with
  faces and extra properties, XYZ, CSV with a header, OFF, NPY plain and structured) built from
  generated points, then damaged by generated mutations (truncation, flipped, inserted and
  deleted bytes, duplicated lines, numbers replaced by hostile tokens, header counts replaced
  by anything from -2 to 2⁶⁴), plus generated PLY headers and plain random bytes — each fed
  through the upload path of the API (``service.api.ingest_cloud``: reader, validation, store).
  Every input must give a cloud of finite float64 (N, 3) points or a ``VolsegError`` that maps
  to a 4xx; anything else would be a 500.  ``VOLSEG_FUZZ_EXAMPLES`` examples per strategy
  (default 300).
* **schemathesis** against a ``volseg serve`` of its own: the stateful phase (OpenAPI links from
  an upload to its cloud and a job, from a job to all its results), with hooks that make half the
  positive uploads valid clouds and waits for half the accepted jobs (tests/service/
  hardening_st_hooks.py); no server error, every response within the schema.
  ``VOLSEG_FUZZ_ST_EXAMPLES`` scenarios (default 25) of up to 10 steps.
* The long runs (``VOLSEG_LONG=1``, marked ``long``): every phase, both modes, hundreds of
  examples per operation.  Their numbers are in docs/hardening.md.

``VOLSEG_FUZZ_REPORT=FILE`` appends the counts of cases as JSON lines.
"""

from __future__ import annotations

import functools
import io
import json
import os
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)
from service.problems import status_of
from volseg.errors import VolsegError

EXAMPLES = int(os.environ.get("VOLSEG_FUZZ_EXAMPLES", "300"))
ST_EXAMPLES = int(os.environ.get("VOLSEG_FUZZ_ST_EXAMPLES", "25"))
LONG = os.environ.get("VOLSEG_LONG") == "1"
COUNTS: dict[str, dict] = {}


def _report(name: str, **numbers) -> None:
    COUNTS[name] = numbers
    path = os.environ.get("VOLSEG_FUZZ_REPORT")
    if path:
        with open(path, "a") as fh:
            fh.write(json.dumps({"test": name, **numbers}) + "\n")


# --------------------------------------------------------------------------- the upload path


@pytest.fixture(scope="module")
def ingest(tmp_path_factory, service):
    """``service.api.ingest_cloud`` on a store of its own, its uploads recorded in the session
    server's Redis (external, or its embedded one) under a prefix of its own."""
    import secrets

    from service.api import ingest_cloud
    from service.jobs import JobStore, redis_client
    from service.settings import Settings
    from service.store import ArtifactStore
    from worker.celery_app import broker_url

    prefix = f"volseg-fuzz-{secrets.token_hex(4)}"
    redis = redis_client(broker_url(Settings(redis_url=service.env.get("VOLSEG_REDIS_URL"),
                                             embedded_dir=service.env["VOLSEG_EMBEDDED_DIR"])))
    svc = types.SimpleNamespace(
        settings=Settings(max_points=50_000, store=tmp_path_factory.mktemp("fuzz-store")),
        store=None,
        jobs=JobStore(redis, prefix),
    )
    svc.store = ArtifactStore(svc.settings.store_path, fsync=False)
    stats = {"cases": 0, "accepted": 0, "refused": {}}

    def run(data: bytes, fmt: str | None, name: str | None) -> None:
        stats["cases"] += 1
        t0 = time.perf_counter()
        try:
            view = ingest_cloud(svc, data, fmt, name)
        except VolsegError as exc:
            status = status_of(exc)
            assert 400 <= status < 500 and exc.message, exc
            stats["refused"][f"{status} {exc.code}"] = stats["refused"].get(f"{status} {exc.code}", 0) + 1
        else:
            stats["accepted"] += 1
            art = svc.store.get("clouds", view["id"], ["points"])
            pts = art.arrays["points"]
            assert pts.dtype == np.float64 and pts.ndim == 2 and pts.shape[1] == 3 and pts.flags.c_contiguous
            assert np.isfinite(pts).all() and pts.shape[0] == view["points"] >= 10
        assert time.perf_counter() - t0 < 10, "a reader took more than 10 s"

    run.stats = stats
    yield run
    for key in redis.scan_iter(match=prefix + ":*"):
        redis.delete(key)


FLOATS = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False, width=32)
HOSTILE = st.sampled_from(
    ["nan", "inf", "-inf", "1e308", "1e999", "-0", "0x10", "", "1,5", "١٢٣", "9" * 400, "-1", "4294967296",
     "1e-320", "+", ".", "e5", "NaN", "\x00", "\xff", "1_000", "∞"]
)


@st.composite
def clouds(draw):
    n = draw(st.integers(0, 60))
    pts = draw(hnp.arrays(np.float64, (n, 3), elements=FLOATS))
    if draw(st.booleans()):  # mostly well-spread, sometimes the raw draw (duplicates, flat, empty)
        pts = pts + np.random.default_rng(n).normal(size=pts.shape) * 10
    return pts


def _ply(pts, fmt: str, faces: bool, extra: bool) -> bytes:
    n = len(pts)
    props = ["property float x", "property float y", "property float z"]
    if extra:
        props += ["property uchar red", "property int label"]
    head = ["ply", f"format {fmt} 1.0", "comment fuzz", f"element vertex {n}", *props]
    if faces:
        head += ["element face 2", "property list uchar int vertex_indices"]
    head.append("end_header")
    out = ("\n".join(head) + "\n").encode()
    if fmt == "ascii":
        rows = [" ".join([repr(float(v)) for v in p] + (["7", "-3"] if extra else [])) for p in pts]
        body = "\n".join(rows) + ("\n3 0 1 2\n3 2 1 0\n" if faces else "\n")
        return out + body.encode()
    order = "<" if fmt == "binary_little_endian" else ">"
    fields = [("x", f"{order}f4"), ("y", f"{order}f4"), ("z", f"{order}f4")]
    if extra:
        fields += [("red", "u1"), ("label", f"{order}i4")]
    arr = np.zeros(n, dtype=fields)
    for i, c in enumerate("xyz"):
        arr[c] = pts[:, i]
    body = arr.tobytes()
    if faces:
        body += (b"\x03" + np.array([0, 1, 2], dtype=f"{order}i4").tobytes()) * 2
    return out + body


def _npy(pts, structured: bool) -> bytes:
    buf = io.BytesIO()
    if structured:
        arr = np.zeros(len(pts), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("w", "<f4")])
        for i, c in enumerate("xyz"):
            arr[c] = pts[:, i]
        np.save(buf, arr, allow_pickle=False)
    else:
        np.save(buf, pts, allow_pickle=False)
    return buf.getvalue()


def _obj(pts) -> bytes:
    return ("o fuzz\n" + "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in pts.tolist()) + "f 1 2 3\n").encode()


def _stl(pts, ascii: bool) -> bytes:
    corners = pts[: len(pts) // 3 * 3].reshape(-1, 3, 3)
    if ascii:
        facets = "".join("facet normal 0 0 0\nouter loop\n" + "".join(f"vertex {x!r} {y!r} {z!r}\n" for x, y, z in c)
                         + "endloop\nendfacet\n" for c in corners.tolist())
        return f"solid fuzz\n{facets}endsolid fuzz\n".encode()
    records = np.zeros(len(corners), dtype=[("n", "<f4", 3), ("c", "<f4", (3, 3)), ("a", "<u2")])
    records["c"] = corners
    return b"fuzz".ljust(80, b" ") + len(records).to_bytes(4, "little") + records.tobytes()


def _pcd(pts, encoding: str) -> bytes:
    import pypcd4

    cloud = pypcd4.PointCloud.from_xyz_points(np.asarray(pts, dtype=np.float32))
    buf = io.BytesIO()
    cloud.save(buf, encoding=pypcd4.Encoding(encoding))
    return buf.getvalue()


def _las(pts, compressed: bool) -> bytes:
    import laspy

    header = laspy.LasHeader(point_format=1, version="1.2")
    header.offsets = np.floor(pts.min(axis=0)) if len(pts) else np.zeros(3)
    header.scales = np.full(3, 1e-3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts.T
    buf = io.BytesIO()
    las.write(buf, do_compress=compressed)
    return buf.getvalue()


@functools.lru_cache(maxsize=512)
def _e57(raw: bytes) -> bytes:
    """One E57 per cloud (its points' bytes): pye57 writes a fresh GUID and time into every file, and
    Hypothesis needs the same bytes each time it replays an example."""
    return live.e57_of_points(np.frombuffer(raw, dtype=np.float64).reshape(-1, 3))


@st.composite
def valid_files(draw):
    pts = draw(clouds())
    kind = draw(st.sampled_from(["ply-ascii", "ply-le", "ply-be", "xyz", "csv", "off", "npy", "npy-structured",
                                 "obj", "stl", "stl-ascii", "pcd-ascii", "pcd-binary", "las", "laz", "e57", "pts",
                                 "ptx"]))
    if kind.startswith("ply"):
        fmt = {"ply-ascii": "ascii", "ply-le": "binary_little_endian", "ply-be": "binary_big_endian"}[kind]
        data, suffix = _ply(pts, fmt, draw(st.booleans()), draw(st.booleans())), ".ply"
    elif kind == "xyz":
        data, suffix = "\n".join(" ".join(repr(float(v)) for v in p) for p in pts).encode(), ".xyz"
    elif kind == "csv":
        data = ("x,y,z\n" + "\n".join(",".join(repr(float(v)) for v in p) for p in pts)).encode()
        suffix = ".csv"
    elif kind == "off":
        data = (f"OFF\n{len(pts)} 0 0\n" + "\n".join(" ".join(repr(float(v)) for v in p) for p in pts)).encode()
        suffix = ".off"
    elif kind == "obj":
        data, suffix = _obj(pts), ".obj"
    elif kind.startswith("stl"):
        data, suffix = _stl(pts, kind == "stl-ascii"), ".stl"
    elif kind.startswith("pcd"):
        data, suffix = _pcd(pts, kind[4:]), ".pcd"
    elif kind in ("las", "laz"):
        data, suffix = _las(pts, kind == "laz"), f".{kind}"
    elif kind == "e57":
        data, suffix = _e57(np.ascontiguousarray(pts, dtype=np.float64).tobytes()), ".e57"
    elif kind == "pts":
        data = (f"{len(pts)}\n" + "".join(f"{x!r} {y!r} {z!r} 0.5 1 2 3\n" for x, y, z in pts.tolist())).encode()
        suffix = ".pts"
    elif kind == "ptx":
        head = f"{len(pts)}\n1\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
        data = (head + "".join(f"{x!r} {y!r} {z!r} 0.5\n" for x, y, z in pts.tolist())).encode()
        suffix = ".ptx"
    else:
        data, suffix = _npy(pts, kind == "npy-structured"), ".npy"
    return data, suffix


@st.composite
def mutated(draw):
    data, suffix = draw(valid_files())
    buf = bytearray(data)
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "delete", "dup_line", "token", "count"]))
        if op == "truncate" and buf:
            del buf[draw(st.integers(0, len(buf) - 1)) :]
        elif op == "flip" and buf:
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] ^= draw(st.integers(1, 255))
        elif op == "insert":
            i = draw(st.integers(0, len(buf)))
            buf[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete" and buf:
            i = draw(st.integers(0, len(buf) - 1))
            del buf[i : i + draw(st.integers(1, 32))]
        elif op == "dup_line":
            lines = bytes(buf).split(b"\n")
            if lines:
                k = draw(st.integers(0, len(lines) - 1))
                lines.insert(k, lines[k])
                buf = bytearray(b"\n".join(lines))
        elif op == "token":
            lines = bytes(buf).split(b"\n")
            if lines:
                k = draw(st.integers(0, len(lines) - 1))
                words = lines[k].split(b" ")
                j = draw(st.integers(0, len(words) - 1))
                words[j] = draw(HOSTILE).encode("utf-8")
                lines[k] = b" ".join(words)
                buf = bytearray(b"\n".join(lines))
        elif op == "count":
            text = bytes(buf)
            new = str(draw(st.one_of(st.integers(-2, 100), st.integers(0, 2**64)))).encode()
            for marker in (b"element vertex ", b"OFF\n", b"'shape': ("):
                at = text.find(marker)
                if at >= 0:
                    start = at + len(marker)
                    end = start
                    while end < len(text) and text[end : end + 1].isdigit():
                        end += 1
                    buf = bytearray(text[:start] + new + text[end:])
                    break
    hint = draw(st.sampled_from(["suffix", "format", "sniff", "wrong-suffix"]))
    return bytes(buf), suffix, hint


def _hinted(data, suffix, hint):
    if hint == "suffix":
        return data, None, "fuzz" + suffix
    if hint == "format":
        return data, suffix[1:], None
    if hint == "wrong-suffix":
        return data, None, "fuzz" + {".ply": ".xyz", ".npy": ".ply", ".off": ".npy"}.get(suffix, ".off")
    return data, None, None


FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=not LONG,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)


@FUZZ
@given(case=mutated())
def test_damaged_files_are_refused_with_a_4xx(ingest, case):
    ingest(*_hinted(*case))


@FUZZ
@given(case=valid_files(), hint=st.sampled_from(["suffix", "format", "sniff"]))
def test_undamaged_files_are_read_or_refused_for_their_content(ingest, case, hint):
    ingest(*_hinted(case[0], case[1], hint))


PLY_TYPES = ["char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8", "uint8", "int16",
             "uint16", "int32", "uint32", "float32", "float64", "float128", "bool", "string", ""]


@st.composite
def ply_headers(draw):
    lines = [b"ply", draw(st.sampled_from([b"format ascii 1.0", b"format binary_little_endian 1.0",
                                          b"format binary_big_endian 1.0", b"format foo 2.0", b""]))]
    for _ in range(draw(st.integers(0, 3))):
        name = draw(st.sampled_from([b"vertex", b"face", b"range_grid", b"vertex", b""]))
        count = draw(st.one_of(st.integers(-1, 50), st.integers(0, 10**13)))
        lines.append(b"element " + name + b" " + str(count).encode())
        for _ in range(draw(st.integers(0, 5))):
            if draw(st.booleans()):
                t = draw(st.sampled_from(PLY_TYPES)).encode()
                lines.append(b"property " + t + b" " + draw(st.sampled_from([b"x", b"y", b"z", b"nx", b"red", b""])))
            else:
                a, b = draw(st.sampled_from(PLY_TYPES)).encode(), draw(st.sampled_from(PLY_TYPES)).encode()
                lines.append(b"property list " + a + b" " + b + b" " + draw(st.sampled_from([b"x", b"vertex_indices"])))
    if draw(st.booleans()):
        lines.append(b"end_header")
    body = draw(st.binary(max_size=400))
    return b"\n".join(lines) + b"\n" + body


@FUZZ
@given(data=ply_headers(), hint=st.sampled_from(["suffix", "sniff"]))
def test_generated_ply_headers(ingest, data, hint):
    ingest(*_hinted(data, ".ply", hint))


@FUZZ
@given(data=st.one_of(st.binary(max_size=2000),
                      st.tuples(st.sampled_from([b"ply\n", b"OFF\n", b"\x93NUMPY", b"\x93NUMPY\x01\x00", b"x,y,z\n",
                                                 b"\xef\xbb\xbf", b"\x1f\x8b\x08", b"LASF", b"solid ", b"v 0 0 0\n",
                                                 b"VERSION .7\nFIELDS x y z\n", b"ASTM-E57"]),
                                st.binary(max_size=600))
                      .map(lambda t: t[0] + t[1])),
       hint=st.sampled_from(["suffix", "format", "sniff"]), suffix=st.sampled_from([".ply", ".xyz", ".off", ".npy",
                                                                                   ".csv", ".txt", ".obj", ".stl",
                                                                                   ".pcd", ".las", ".laz", ".e57",
                                                                                   ".pts", ".ptx"]))
def test_random_bytes(ingest, data, hint, suffix):
    ingest(*_hinted(data, suffix, hint))


def test_reader_fuzz_counts(ingest):
    """Runs after the four above (file order): reports what they tried."""
    s = ingest.stats
    assert s["cases"] >= 4 * min(EXAMPLES, 50), s
    _report("readers", cases=s["cases"], accepted=s["accepted"], refused=s["refused"], server_errors=0)
    print(json.dumps(ingest.stats, indent=1))


# --------------------------------------------------------------------------- schemathesis, stateful


CHECKS = ",".join(
    [
        "not_a_server_error",
        "status_code_conformance",
        "content_type_conformance",
        "response_headers_conformance",
        "response_schema_conformance",
        "ensure_resource_availability",
    ]
)
# Not "use_after_free": DELETE on a queued or running job *cancels* it (200, the cancelled job stays
# readable, docs/service.md); only DELETE on a finished job removes it (204).


@pytest.fixture(scope="module")
def fuzz_service(tmp_path_factory):
    svc = live.LiveService(
        tmp_path_factory.mktemp("fuzz"),
        redis_url=live.external_redis_url(),
        **live.SERVICE_LIMITS,
        VOLSEG_MAX_OMEGA_NODES="20000",
        VOLSEG_WORKER_MEMORY_MB="2048",
        VOLSEG_EIGENSOLVE_SOFT_TIME_LIMIT="30",
        VOLSEG_EIGENSOLVE_TIME_LIMIT="40",
        VOLSEG_MAX_ACTIVE_JOBS_PER_CLIENT="0",
    ).start()
    yield svc
    assert svc.stop() == 0, svc.log_tail()


def run_schemathesis(service, tmp_path: Path, phases: str, mode: str, examples: int, checks: str = CHECKS,
                     timeout: float = 900, steps: int = 10, hooks: bool = True, seed: int = 20250101) -> dict:
    exe = Path(sys.executable).with_name("schemathesis")
    report = tmp_path / f"st-{phases.replace(',', '-')}-{mode}-{seed}.json"
    config = tmp_path / f"st-{phases.replace(',', '-')}-{mode}-{seed}.toml"
    # the stateful phase takes its number of scenarios and their length from the config file
    config.write_text(f"[phases.stateful]\nmax-steps = {steps}\n\n[phases.stateful.generation]\nmax-examples = {examples}\n")
    cmd = [
        str(exe), "--config-file", str(config), "--no-color", "run", f"{service.url}/openapi.json", "--checks", checks, "--phases", phases,
        "--mode", mode, "--max-examples", str(examples), "--workers", "1", "--seed", str(seed),
        "--request-timeout", "60", "--generation-database", "none", "--suppress-health-check", "all",
        "--report", "json", "--report-json-path", str(report),
    ]
    env = dict(os.environ, VOLSEG_ST_BASE_URL=service.url,
               PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), str(live.REPO), os.environ.get("PYTHONPATH", "")]))
    if hooks:  # the stateful helpers (hardening_st_hooks.py); the plain phases run on generated data alone
        env["SCHEMATHESIS_HOOKS"] = "hardening_st_hooks"
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=tmp_path, env=env)
    out = proc.stdout + proc.stderr
    (tmp_path / f"st-output-{seed}.txt").write_text(out)
    assert proc.returncode == 0, f"schemathesis {phases}/{mode} failed (rc={proc.returncode}):\n{out[-12000:]}"
    rep = json.loads(report.read_text())
    assert rep["test_cases"]["with_failures"] == 0 and not rep["failures"] and not rep["errors"], rep
    summary = out[out.rfind("SUMMARY"):] if "SUMMARY" in out else out[-3000:]
    print(summary)
    return rep


def _statuses(service) -> dict:
    """Counts of response statuses in the service's access log would need uvicorn's access log; use /readyz."""
    return {"ready": service.client().get("/readyz").status_code}


def test_schemathesis_stateful_links_no_server_errors(fuzz_service, tmp_path):
    rep = run_schemathesis(fuzz_service, tmp_path, "stateful", "positive", ST_EXAMPLES)
    tested = rep["operations"]["tested"]
    assert tested >= 10, f"the state machine reached only {tested} operations: {rep['operations']}"
    assert _statuses(fuzz_service)["ready"] == 200
    _report("schemathesis-stateful", cases=rep["test_cases"]["generated"], operations_tested=tested,
            failures=rep["test_cases"]["with_failures"], examples=ST_EXAMPLES)


@pytest.mark.long
@pytest.mark.timeout(0)  # hours by design (docs/hardening.md)
@pytest.mark.skipif(not LONG, reason="long run: VOLSEG_LONG=1")
def test_schemathesis_every_phase_both_modes_long(fuzz_service, tmp_path):
    n = int(os.environ.get("VOLSEG_FUZZ_LONG_EXAMPLES", "300"))
    checks = CHECKS + ",negative_data_rejection,unsupported_method,allow_header_conformance"
    rep = run_schemathesis(fuzz_service, tmp_path, "examples,coverage,fuzzing", "all", n, checks, timeout=7200,
                           hooks=False)
    _report("schemathesis-all-phases", cases=rep["test_cases"]["generated"], failures=0, examples=n,
            operations_tested=rep["operations"]["tested"])
    cases, tested = 0, 0
    seeds = int(os.environ.get("VOLSEG_FUZZ_LONG_SEEDS", "8"))
    for seed in range(seeds):  # the state machine ends a run once its links are covered: run it again
        rep = run_schemathesis(fuzz_service, tmp_path, "stateful", "positive", n, timeout=7200, steps=20, seed=seed)
        cases += rep["test_cases"]["generated"]
        tested = max(tested, rep["operations"]["tested"])
    _report("schemathesis-stateful-long", cases=cases, failures=0, examples=n, seeds=seeds, operations_tested=tested)
    assert fuzz_service.client().get("/readyz").status_code == 200
